"""Tables from result rows (CSV, Markdown, JSON), and ``docs/RESULTS.md`` beside the paper's numbers."""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from .common import ResultStore

__all__ = ["PAPER", "write_tables", "write_report", "aggregate"]

SAMPLER_ORDER = ("cfu", "c-uniform", "mppi", "log-mppi")
SAMPLER_LABEL = {"cfu": "CFU", "c-uniform": "C-Uniform", "mppi": "MPPI", "log-mppi": "Log-MPPI"}
CONTROLLER_ORDER = ("cfu-mppi", "cfu-logmppi", "cu-mppi", "cu-logmppi", "mppi", "log-mppi")
CONTROLLER_LABEL = {"cfu-mppi": "CFU-MPPI", "cfu-logmppi": "CFU-LogMPPI", "cu-mppi": "CU-MPPI", "cu-logmppi": "CU-LogMPPI", "mppi": "MPPI", "log-mppi": "Log-MPPI"}
SCALING_ORDER = ("scale_v", "scale_dt", "scale_v_dt", "scale_v_dt_T")
SCALING_LABEL = {"scale_v": "Scale V (1.25 m/s)", "scale_dt": "Scale dt (0.1 s)", "scale_v_dt": "2-params (V, dt)", "scale_v_dt_T": "3-params (V, dt, T = 2.4 s)"}

# The paper's numbers (its own data sets: compare orderings and margins, not values).
PAPER = {
    "uniformity": {"cfu": (4.72, 47.35, 90.73), "c-uniform": (8.67, 11.81, 90.63), "mppi": (11.74, 5.62, 37.66), "log-mppi": (9.03, 8.27, 88.52)},
    "scaling": {
        "cfu": (2.52, 4.92, 2.57, 7.33),
        "c-uniform": (6.94, 9.14, 6.34, 9.90),
        "mppi": (8.91, 11.87, 8.17, 11.81),
        "log-mppi": (6.99, 9.36, 6.48, 10.12),
    },
    "single-frame": {
        "cfu": (43.8, 49.7, 56.4, 62.8, 69.2, 74.8),
        "c-uniform": (17.8, 23.5, 31.4, 37.8, 44.4, 50.8),
        "mppi": (4.9, 5.7, 6.4, 7.3, 8.1, 9.0),
        "log-mppi": (17.3, 22.0, 28.4, 33.3, 38.1, 43.1),
    },
    "navigation_lidar": {
        "cfu-mppi": (48.3, 51.4, 53.9, 54.5, 55.7, 57.4),
        "cfu-logmppi": (52.8, 54.0, 55.6, 54.7, 56.1, 56.4),
        "cu-mppi": (40.6, 43.9, 47.0, 49.5, 50.8, 52.6),
        "cu-logmppi": (43.3, 45.8, 48.9, 49.8, 51.6, 52.1),
        "mppi": (29.3, 30.4, 30.1, 30.7, 32.2, 33.0),
        "log-mppi": (43.1, 43.4, 44.3, 45.4, 45.5, 46.7),
    },
    "navigation_oracle": {
        "cfu-mppi": (49.2, 50.3, 55.4, 57.9, 57.8, 59.2),
        "cfu-logmppi": (53.6, 55.2, 57.3, 58.0, 57.6, 57.2),
        "cu-mppi": (42.8, 46.7, 49.8, 53.3, 54.1, 56.2),
        "cu-logmppi": (48.1, 48.8, 50.5, 53.4, 55.0, 55.2),
        "mppi": (30.7, 31.8, 31.9, 32.9, 34.3, 34.7),
        "log-mppi": (44.1, 44.7, 45.2, 46.1, 46.3, 48.4),
    },
}
PAPER_BUDGETS = (128, 256, 512, 1024, 2048, 4096)


def _fmt(v: float, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def aggregate(out: Path, name: str) -> dict:
    rows = [r for r in ResultStore(out / name / "rows.jsonl") if "rejected" not in r]
    if name == "uniformity" or name == "scaling":
        agg: dict = defaultdict(lambda: defaultdict(list))
        for r in rows:
            agg[r["config"]][r["sampler"]].append(r)
        table = {}
        for config, per in agg.items():
            table[config] = {
                s: {
                    "kl": float(np.nanmean([r["kl"] for r in rs])),
                    "collision_free_pct": 100 * float(np.mean([r["collision_free"] for r in rs])),
                    "entropy_pct": 100 * float(np.nanmean([r["entropy_ratio"] for r in rs])),
                    "kl_per_level": np.nanmean(np.array([r["kl_per_level"] for r in rs if len(r["kl_per_level"]) == len(rs[0]["kl_per_level"])]), axis=0).round(4).tolist(),
                    "scenes": len(rs),
                }
                for s, rs in per.items()
            }
        return table
    if name == "single-frame":
        per = defaultdict(list)
        for r in rows:
            per[r["sampler"]].append(r["single_frame"])
        return {s: {b: 100 * float(np.mean([t[b] for t in trials])) for b in trials[0]} | {"scenes": len(trials)} for s, trials in per.items()}
    if name == "navigation":
        per = defaultdict(list)
        for r in rows:
            per[(r["perception"], r["controller"], r["budget"])].append(r)
        out_t: dict = defaultdict(dict)
        for (perc, ctrl, budget), rs in per.items():
            outcomes = [r["outcome"] for r in rs]
            succ = [r["path_length_m"] for r in rs if r["outcome"] == "success"]
            out_t[perc].setdefault(ctrl, {})[str(budget)] = {
                "success_pct": 100 * outcomes.count("success") / len(rs),
                "collision_pct": 100 * outcomes.count("collision") / len(rs),
                "timeout_pct": 100 * outcomes.count("timeout") / len(rs),
                "path_length_m": float(np.mean(succ)) if succ else math.nan,
                "episodes": len(rs),
            }
        return dict(out_t)
    raise ValueError(name)


def _markdown(name: str, table: dict) -> str:
    lines = []
    if name == "uniformity":
        t = table.get("nominal", {})
        lines += ["| Sampler | Avg. KL (ours) | Collision-free % (ours) | Entropy % (ours) | paper KL / CF % / H % | scenes |", "|---|---|---|---|---|---|"]
        for s in SAMPLER_ORDER:
            if s in t:
                p = PAPER["uniformity"][s]
                v = t[s]
                lines.append(f"| {SAMPLER_LABEL[s]} | {_fmt(v['kl'])} | {_fmt(v['collision_free_pct'])} | {_fmt(v['entropy_pct'])} | {p[0]} / {p[1]} / {p[2]} | {v['scenes']} |")
    elif name == "scaling":
        cols = [c for c in SCALING_ORDER if c in table]
        lines += ["| Sampler | " + " | ".join(SCALING_LABEL[c] for c in cols) + " |", "|---|" + "---|" * len(cols)]
        for s in SAMPLER_ORDER:
            cells = []
            for c in cols:
                if s in table[c]:
                    cells.append(f"{_fmt(table[c][s]['kl'])} (paper {PAPER['scaling'][s][SCALING_ORDER.index(c)]})")
                else:
                    cells.append("-")
            if any(c != "-" for c in cells):
                lines.append(f"| {SAMPLER_LABEL[s]} | " + " | ".join(cells) + " |")
    elif name == "single-frame":
        budgets = sorted({int(b) for v in table.values() for b in v if b != "scenes"})
        present = [s for s in SAMPLER_ORDER if s in table]
        lines += ["| Budget | " + " | ".join(f"{SAMPLER_LABEL[s]} (ours / paper)" for s in present) + " |", "|---|" + "---|" * len(present)]
        for b in budgets:
            cells = []
            for s in present:
                paper = PAPER["single-frame"][s][PAPER_BUDGETS.index(b)] if b in PAPER_BUDGETS else "-"
                cells.append(f"{_fmt(table[s].get(str(b)), 1)} / {paper}")
            lines.append(f"| {b} | " + " | ".join(cells) + " |")
    elif name == "navigation":
        for perc, per in sorted(table.items()):
            present = [c for c in CONTROLLER_ORDER if c in per]
            budgets = sorted({int(b) for v in per.values() for b in v})
            lines += [f"**{perc} perception** - success % (ours / paper); collision % and timeout % of ours in brackets", ""]
            lines += ["| Budget | " + " | ".join(CONTROLLER_LABEL[c] for c in present) + " |", "|---|" + "---|" * len(present)]
            for b in budgets:
                cells = []
                for c in present:
                    v = per[c].get(str(b))
                    paper = PAPER[f"navigation_{perc}"][c][PAPER_BUDGETS.index(b)] if b in PAPER_BUDGETS else "-"
                    cells.append("-" if v is None else f"{_fmt(v['success_pct'], 1)} / {paper} ({_fmt(v['collision_pct'], 0)}, {_fmt(v['timeout_pct'], 0)})")
                lines.append(f"| {b} | " + " | ".join(cells) + " |")
            n = {c: sum(v["episodes"] for v in per[c].values()) for c in present}
            lines += ["", f"Episodes per controller: {n}. Mean path length of successful runs (m): "
                      + ", ".join(f"{CONTROLLER_LABEL[c]} {_fmt(np.nanmean([v['path_length_m'] for v in per[c].values()]))}" for c in present), ""]
    return "\n".join(lines) + "\n"


def _csv(path: Path, name: str, table: dict) -> None:
    rows = []
    if name in ("uniformity", "scaling"):
        for config, per in table.items():
            for s, v in per.items():
                rows.append({"config": config, "sampler": s, **{k: v[k] for k in ("kl", "collision_free_pct", "entropy_pct", "scenes")}})
    elif name == "single-frame":
        for s, per in table.items():
            for b, v in per.items():
                if b != "scenes":
                    rows.append({"sampler": s, "budget": b, "success_pct": v, "scenes": per["scenes"]})
    else:
        for perc, per in table.items():
            for c, byb in per.items():
                for b, v in byb.items():
                    rows.append({"perception": perc, "controller": c, "budget": b, **v})
    if rows:
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)


def write_tables(out: Path, name: str, meta: dict) -> dict:
    table = aggregate(out, name)
    d = out / name
    (d / "summary.json").write_text(json.dumps({"meta": meta, "table": table}, indent=1, default=str))
    (d / "table.md").write_text(_markdown(name, table))
    _csv(d / "table.csv", name, table)
    return table


def _machine() -> str:
    from ..machine import describe

    m = describe()
    return f"{m['cpu']}, {m['cores']} cores, Python {m['python']}"


def _command(name: str, meta: dict) -> str:
    parts = ["cfu eval", name, "--full" if meta.get("mode") == "full" else "--quick"]
    for key, value in meta.get("overrides", {}).items():
        parts += [f"--{key}", value]
    return " ".join(parts)


def write_report(out: Path, docs: Path) -> None:
    """Regenerate ``docs/RESULTS.md`` from the result folders that exist; the figures it shows are
    copied next to it (``docs/figures``) so that the page works from a checkout."""
    import shutil
    import time

    sections = {
        "uniformity": "Table I - C-Free uniformity (nominal dynamics: 2.5 m/s, 0.2 s, 6 steps)",
        "scaling": "Table II - operational scaling: KL divergence (lower is better)",
        "single-frame": "Table III - single-frame planning success rate (%)",
        "navigation": "Tables IV and V - end-to-end navigation in polygon environments",
    }
    fig_dir = docs.parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)

    def figure(path: Path) -> str:
        shutil.copy(path, fig_dir / path.name)
        return f"![{path.stem}](figures/{path.name})"

    parts = [
        "# Results",
        "",
        "Regenerated by `cfu eval report` from the result files under `results/` (do not edit by hand).",
        f"Machine: {_machine()}; written {time.strftime('%Y-%m-%d')}.",
        "",
        "Our environments are generated here (BARN-style training maps, VisDiff-like polygons for",
        "evaluation), so the numbers are not the paper's data sets: compare orderings and margins.",
        "The `--quick` runs are small (tens of scenes, tens of episodes per cell): differences of a",
        "few points are within their noise.",
        "",
    ]
    figures = out / "figures"
    for name, title in sections.items():
        summary = out / name / "summary.json"
        if not summary.exists():
            continue
        meta = json.loads(summary.read_text())["meta"]
        parts += [f"## {title}", "", f"Command: `{_command(name, meta)}`; settings: `{json.dumps(meta)}`", ""]
        parts.append((out / name / "table.md").read_text())
        for fig in sorted(figures.glob(f"{name.replace('-', '_')}*.png")) if figures.exists() else []:
            parts += [figure(fig), ""]
    figs = sorted(figures.glob("fig1*.png")) if figures.exists() else []
    if figs:
        parts += ["## Figure 1 analogue", "", "512 samples per sampler on one cluttered local map: collision-free (blue) and colliding (grey)",
                  "trajectories, the goal (star) and the cheapest trajectory under the paper's cost (dashed orange).", ""]
        parts += [figure(f) for f in figs] + [""]
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text("\n".join(parts) + "\n")
