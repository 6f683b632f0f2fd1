"""Tables from result rows (JSON, CSV, Markdown) and ``docs/RESULTS.md`` beside the paper's numbers.

Conventions of the columns (``docs/method.md`` section 8):

* KL, entropy and "collision-free %" of the sampler experiments follow the authors' evaluation
  script: per level, the domain is the open-space level set, ``P*`` is ``1/|S_t|`` on the safe
  cells and ``1e-9`` elsewhere in the domain (then normalised), a trajectory collides when a
  point (10 per segment) is off the local map or its nearest cell's SDF is below -0.051 m.
  "collision-free % (strict)" counts a collision at bilinear SDF <= 0 instead.
* Navigation success: the goal reached (within 0.15 m) without any footprint point in an
  occupied cell, within the time limit. Rates of two controllers are compared on the same
  episodes; p is the exact two-sided sign test over the discordant pairs (:mod:`.paired`).
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ..navigator import NavigatorConfig
from .common import ResultStore, nan_to_none
from .labels import (
    CONTROLLER_LABEL,
    CONTROLLER_ORDER,
    LIDAR_LABEL,
    PAIRS_OF_INTEREST,
    ROUTE_LABEL,
    SAMPLER_LABEL,
    SAMPLER_ORDER,
)
from .paired import navigation_summary

__all__ = ["PAPER", "ACCEPTANCE", "write_tables", "write_report", "aggregate", "model_vs_targets"]

SCALING_ORDER = ("scale_v", "scale_dt", "scale_v_dt", "scale_v_dt_T")
SCALING_LABEL = {"scale_v": "Scale V (1.25 m/s)", "scale_dt": "Scale dt (0.1 s)", "scale_v_dt": "2-params (V, dt)", "scale_v_dt_T": "3-params (V, dt, T = 2.4 s)"}
NAVIGATION_EXPERIMENTS = ("navigation", "navigation-maps")

# The paper's numbers (its own data sets: compare orderings and margins, not values).
PAPER: dict[str, dict[str, Any]] = {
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

#: The learned sampler imitates its targets well enough when, at EVERY level, its KL is at most
#: this much above the targets' and its collision-free share (paper convention) at most this many
#: points below: one-sided, a model better than its targets passes.
ACCEPTANCE = {"kl_nats": 0.3, "collision_free_pts": 8.0}

#: The per-level metrics of a sampler row: (row field, table field, scale).
LEVEL_METRICS = (
    ("kl_per_level", "kl", 1.0),
    ("collision_free_per_level", "collision_free_pct", 100.0),
    ("collision_free_strict_per_level", "collision_free_strict_pct", 100.0),
    ("entropy_per_level", "entropy_pct", 100.0),
)


def _fmt(v, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _p(v: float) -> str:
    return "-" if v is None or math.isnan(v) else (f"{v:.3f}" if v >= 0.001 else f"{v:.1e}")


def _level_mean(rows: list[dict], field: str, scale: float) -> list[float]:
    """Mean over scenes per level (NaN-aware); rows whose level count differs are left out."""
    lists = [v for r in rows if (v := r.get(field))]
    if not lists:
        return []
    n = max(len(v) for v in lists)
    arr = np.array([[math.nan if x is None else x for x in v] for v in lists if len(v) == n], dtype=np.float64)
    with np.errstate(all="ignore"):
        mean = np.nanmean(arr, axis=0) if np.isfinite(arr).any() else np.full(n, math.nan)
    return [round(float(v) * scale, 4) for v in mean]


def _sampler_stats(rows: list[dict]) -> dict:
    def mean(field: str, scale: float = 1.0) -> float:
        vals = [r[field] for r in rows if r.get(field) is not None and not (isinstance(r[field], float) and math.isnan(r[field]))]
        return scale * float(np.mean(vals)) if vals else math.nan

    return {
        "kl": mean("kl"),
        "collision_free_pct": mean("collision_free", 100.0),
        "collision_free_strict_pct": mean("collision_free_strict", 100.0),
        "entropy_pct": mean("entropy_ratio", 100.0),
        "scenes": len(rows),
        "per_level": {name: _level_mean(rows, field, scale) for field, name, scale in LEVEL_METRICS},
    }


def _group_of(row: dict) -> str:
    return f"{row.get('family', 'polygon')}/{row.get('lidar', 'navigation')}"


def model_vs_targets(per_sampler: dict, rows: list[dict] | None = None) -> dict | None:
    """Per level, CFU minus its targets: KL [nats] and collision-free (paper convention) [points],
    on the scenes both ran, against :data:`ACCEPTANCE`; None without both samplers."""
    if "cfu" not in per_sampler or "targets" not in per_sampler:
        return None
    if rows is not None:  # restrict to the scenes both samplers ran
        by: defaultdict[str, dict] = defaultdict(dict)
        for r in rows:
            by[r["scene"]][r["sampler"]] = r
        both = [v for v in by.values() if "cfu" in v and "targets" in v]
        model, targets = _sampler_stats([v["cfu"] for v in both]), _sampler_stats([v["targets"] for v in both])
    else:
        model, targets = per_sampler["cfu"], per_sampler["targets"]
    levels = []
    kl_m, kl_t = model["per_level"]["kl"], targets["per_level"]["kl"]
    cf_m, cf_t = model["per_level"]["collision_free_pct"], targets["per_level"]["collision_free_pct"]
    for t in range(min(len(kl_m), len(kl_t), len(cf_m), len(cf_t))):
        dkl, dcf = kl_m[t] - kl_t[t], cf_m[t] - cf_t[t]
        ok = bool((dkl <= ACCEPTANCE["kl_nats"] or math.isnan(dkl)) and (dcf >= -ACCEPTANCE["collision_free_pts"] or math.isnan(dcf)))
        levels.append({"level": t + 1, "kl_model": kl_m[t], "kl_targets": kl_t[t], "kl_diff": round(dkl, 4),
                       "cf_model_pct": cf_m[t], "cf_targets_pct": cf_t[t], "cf_diff_pts": round(dcf, 4), "within": ok})
    return {"criteria": ACCEPTANCE, "scenes": model["scenes"], "levels": levels, "within_at_every_level": bool(levels) and all(lv["within"] for lv in levels)}


def aggregate(out: Path, name: str, keys: list[str] | None = None) -> dict:
    """The table of an experiment from ``out/<name>/rows.jsonl`` (only the rows of ``keys`` when
    given: the run's own)."""
    rows = [r for r in ResultStore(out / name / "rows.jsonl").select(keys) if "rejected" not in r]
    if name in ("uniformity", "scaling"):
        grouped: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
        for r in rows:
            grouped[_group_of(r)][r["config"]][r["sampler"]].append(r)
        table: dict = {}
        for group, per_config in grouped.items():
            table[group] = {}
            for config, per in per_config.items():
                stats = {s: _sampler_stats(rs) for s, rs in per.items()}
                entry = {"samplers": stats}
                cmp = model_vs_targets(stats, [r for rs in per.values() for r in rs])
                if cmp is not None:
                    entry["model_vs_targets"] = cmp
                table[group][config] = entry
        return table
    if name == "single-frame":
        per = defaultdict(lambda: defaultdict(list))
        for r in rows:
            per[_group_of(r)][r["sampler"]].append(r["single_frame"])
        return {g: {s: {b: 100 * float(np.mean([t[b] for t in trials])) for b in trials[0]} | {"scenes": len(trials)} for s, trials in ps.items()} for g, ps in per.items()}
    if name in NAVIGATION_EXPERIMENTS:
        return navigation_summary(rows)
    raise ValueError(name)


# -- Markdown ----------------------------------------------------------------------------------------


def _group_order(table: dict) -> list[str]:
    """``family/lidar`` groups: the paper's family first (then BARN, indoor), the reference LiDAR first."""
    families = ("polygon", "barn", "barn-real", "indoor")

    def rank(group: str) -> tuple:
        family, lidar = group.split("/", 1)
        return (families.index(family) if family in families else len(families), family, lidar != "reference", lidar)

    return sorted(table, key=rank)


def _group_title(group: str) -> str:
    family, lidar = group.split("/", 1)
    return f"{family} scenes, {LIDAR_LABEL.get(lidar, lidar)}"


def _present(per: dict) -> list[str]:
    return [s for s in SAMPLER_ORDER if s in per] + sorted(s for s in per if s not in SAMPLER_ORDER)


def _uniformity_md(table: dict) -> list[str]:
    lines = [
        "Columns follow the authors' evaluation script (paper conventions): KL(Q || P*) in nats with the open-space",
        "level set as the domain and P* = 1/|S_t| on safe cells, 1e-9 elsewhere; collision-free % = trajectories with",
        "no point (10 per segment) off the map or at nearest-cell SDF < -0.051 m; **strict** collision-free % counts",
        "SDF <= 0 (bilinear) as a collision. Entropy % = entropy over the safe cells / log |S_t|. Targets = this scene's",
        "CFU supervision table followed with the exact dynamics (what the network imitates).",
        "",
    ]
    for group in _group_order(table):
        entry = table[group].get("nominal")
        if entry is None:
            continue
        per = entry["samplers"]
        present = _present(per)
        lines += [f"### {_group_title(group)}", ""]
        lines += ["| Sampler | Avg. KL | Collision-free % | Collision-free % (strict) | Entropy % | paper KL / CF % / H % | scenes |",
                  "|---|---|---|---|---|---|---|"]
        for s in present:
            v = per[s]
            p = PAPER["uniformity"].get(s)
            paper = f"{p[0]} / {p[1]} / {p[2]}" if p else "-"
            lines.append(f"| {SAMPLER_LABEL.get(s, s)} | {_fmt(v['kl'])} | {_fmt(v['collision_free_pct'])} | {_fmt(v['collision_free_strict_pct'])} | {_fmt(v['entropy_pct'])} | {paper} | {v['scenes']} |")
        n_levels = max((len(per[s]["per_level"]["kl"]) for s in present), default=0)
        for metric, title, digits in (("kl", "KL(Q || P*) [nats] per level", 2), ("collision_free_pct", "Collision-free % per level (paper convention)", 1),
                                      ("collision_free_strict_pct", "Collision-free % per level (**strict**: SDF <= 0)", 1), ("entropy_pct", "Entropy % per level", 1)):
            lines += ["", f"{title}:", "", "| t | " + " | ".join(SAMPLER_LABEL.get(s, s) for s in present) + " |", "|---|" + "---|" * len(present)]
            for t in range(n_levels):
                cells = [_fmt(per[s]["per_level"][metric][t] if t < len(per[s]["per_level"][metric]) else None, digits) for s in present]
                lines.append(f"| {t + 1} | " + " | ".join(cells) + " |")
        cmp = entry.get("model_vs_targets")
        if cmp:
            a = cmp["criteria"]
            intro = (f"CFU vs its targets (acceptance: at every level KL at most {a['kl_nats']} nats above the targets' and "
                     f"collision-free at most {a['collision_free_pts']:g} points below, paper convention; {cmp['scenes']} scenes):")
            lines += ["", intro, "", "| t | KL CFU | KL targets | diff | CF % CFU | CF % targets | diff (pts) | within |",
                      "|---|---|---|---|---|---|---|---|"]
            for lv in cmp["levels"]:
                lines.append(f"| {lv['level']} | {_fmt(lv['kl_model'])} | {_fmt(lv['kl_targets'])} | {_fmt(lv['kl_diff'], 2)} | {_fmt(lv['cf_model_pct'], 1)} | "
                             f"{_fmt(lv['cf_targets_pct'], 1)} | {_fmt(lv['cf_diff_pts'], 1)} | {'yes' if lv['within'] else '**no**'} |")
            lines += ["", f"**CFU {'is' if cmp['within_at_every_level'] else 'is not'} within the acceptance of its targets at every level.**"]
        lines.append("")
    return lines


def _scaling_md(table: dict) -> list[str]:
    lines = []
    for group in _group_order(table):
        cols = [c for c in SCALING_ORDER if c in table[group]]
        samplers = _present({s: 1 for c in cols for s in table[group][c]["samplers"]})
        lines += [f"### {_group_title(group)}", "", "| Sampler | " + " | ".join(SCALING_LABEL[c] for c in cols) + " |", "|---|" + "---|" * len(cols)]
        for s in samplers:
            cells = []
            for c in cols:
                v = table[group][c]["samplers"].get(s)
                paper = PAPER["scaling"].get(s)
                cells.append("-" if v is None else _fmt(v["kl"]) + (f" (paper {paper[SCALING_ORDER.index(c)]})" if paper else ""))
            lines.append(f"| {SAMPLER_LABEL.get(s, s)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _single_frame_md(table: dict) -> list[str]:
    lines = []
    for group in _group_order(table):
        per = table[group]
        budgets = sorted({int(b) for v in per.values() for b in v if b != "scenes"})
        present = _present(per)
        lines += [f"### {_group_title(group)}", "", "| Budget | " + " | ".join(f"{SAMPLER_LABEL.get(s, s)} (ours / paper)" for s in present) + " |", "|---|" + "---|" * len(present)]
        for b in budgets:
            cells = []
            for s in present:
                paper = PAPER["single-frame"][s][PAPER_BUDGETS.index(b)] if s in PAPER["single-frame"] and b in PAPER_BUDGETS else "-"
                cells.append(f"{_fmt(per[s].get(str(b)), 1)} / {paper}")
            lines.append(f"| {b} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _nav_groups(table: dict) -> list[str]:
    def rank(g: str) -> tuple:
        suite = g.split("|", 1)[0]
        return (suite != "all", suite, g)

    return sorted(table, key=rank)


_NAV = NavigatorConfig()
#: What a success is, by the run's arrival setting (``cfu eval navigation --arrival``).
SUCCESS_RULE = {
    "paper": "Success % = goal reached (0.15 m) with no footprint point in an occupied cell within the time limit; in brackets the",
    "robot": f"Success % = arrived as a robot (the goal pose within {_NAV.goal_xy_tolerance_m} m / {_NAV.goal_yaw_tolerance_rad} rad, "
             f"and stopped: |v| <= {_NAV.stopped_speed_mps} m/s) with no "
             "footprint point in an occupied cell within the time limit, after stops, backups and re-plans (cfu/navigator.py; "
             "the other outcomes: collision, timeout, stuck = out of recoveries); in brackets the",
}


def _navigation_md(table: dict, paper_numbers: bool, arrival: str = "paper") -> list[str]:
    lines = [
        SUCCESS_RULE.get(arrival, SUCCESS_RULE["paper"]),
        "median over episodes of each episode's median control-cycle time (perception + controller, this machine).",
        "Pairs: the same tasks and seeds for both controllers; p = exact two-sided sign test over the discordant pairs.",
        "Cycle times are measured during the sweep, whose workers share the machine's cores (with each other, and with",
        "whatever else runs): they are noisy, and a controller's can be inflated where another job ran beside it. The",
        "robot's cycle, controllers interleaved in one process, is `cfu-bench-latency`'s. Success rates do not depend on them.",
        "Perception: lidar = the local map built from the simulated LiDAR scan (720 beams, 4 m: what the robot has);",
        "oracle = the true map in the same local window (nothing occluded or out of range): the ceiling perception leaves.",
        "",
    ]
    for group in _nav_groups(table):
        g = table[group]
        suite, route, perception = group.split("|")
        controllers = [c for c in CONTROLLER_ORDER if c in g["controllers"]] + [c for c in g["controllers"] if c not in CONTROLLER_ORDER]
        show_paper = paper_numbers and suite == "polygon" and route == "none" and f"navigation_{perception}" in PAPER
        n = {c: max((v["episodes"] for v in g["cells"][c].values()), default=0) for c in controllers}
        title = "all families pooled" if suite == "all" else suite
        lines += [f"### {title} - {ROUTE_LABEL.get(route, route)} - {perception} perception", ""]
        lines += [f"Success % (median cycle ms){'; the paper (polygon, ' + perception + ') beside' if show_paper else ''}; episodes per cell: {max(n.values(), default=0)}.", ""]
        lines += ["| Budget | " + " | ".join(CONTROLLER_LABEL.get(c, c) for c in controllers) + " |", "|---|" + "---|" * len(controllers)]
        for b in g["budgets"]:
            cells = []
            for c in controllers:
                v = g["cells"][c].get(str(b))
                if v is None:
                    cells.append("-")
                    continue
                cell = f"{_fmt(v['success_pct'], 1)} ({_fmt(v['cycle_ms_median'], 0)} ms)"
                if show_paper and b in PAPER_BUDGETS and c in PAPER[f"navigation_{perception}"]:
                    cell += f" / paper {PAPER[f'navigation_{perception}'][c][PAPER_BUDGETS.index(b)]}"
                cells.append(cell)
            lines.append(f"| {b} | " + " | ".join(cells) + " |")
        pairs = [p for p in g["pairs"] if (p["a"], p["b"]) in PAIRS_OF_INTEREST] or g["pairs"]
        if pairs:
            lines += ["", "| Budget | A vs B | pairs | A % | B % | A - B (pts) | both | only A | only B | neither | p (sign test) | A / B cycle ms |",
                      "|---|---|---|---|---|---|---|---|---|---|---|---|"]
            for p in sorted(pairs, key=lambda p: (p["budget"], controllers.index(p["b"]) if p["b"] in controllers else 99)):
                lines.append(f"| {p['budget']} | {CONTROLLER_LABEL.get(p['a'], p['a'])} vs {CONTROLLER_LABEL.get(p['b'], p['b'])} | {p['n']} | "
                             f"{_fmt(p['success_a_pct'], 1)} | {_fmt(p['success_b_pct'], 1)} | {_fmt(p['diff_pts'], 1)} | {p['both']} | {p['only_a']} | "
                             f"{p['only_b']} | {p['neither']} | {_p(p['p_value'])} | {_fmt(p['cycle_a_ms'], 0)} / {_fmt(p['cycle_b_ms'], 0)} |")
        bar = g.get("bar")
        if bar and suite == "all":
            lines += ["", _bar_md(bar)]
        lines.append("")
    return lines


def _bar_md(bar: dict) -> str:
    """One sentence: the acceptance bar (:data:`cfu.evaluation.paired.NAVIGATION_BAR`) and where it holds."""
    def margin(c: dict) -> str:
        return f">= {c['min_pts']:g} points" + (f" with p < {c['max_p']:g}" if c["max_p"] is not None else "")

    bases = list(dict.fromkeys((c["baseline"], margin(c)) for c in bar["checks"]))
    rule = " and ".join(f"of {CONTROLLER_LABEL.get(b, b)} by {m}" for b, m in bases)
    missed = [f"{CONTROLLER_LABEL.get(c['baseline'], c['baseline'])} at {c['budget']} ({_fmt(c['diff_pts'], 1)} pts, p {_p(c['p_value'])})"
              for c in bar["checks"] if not c["met"]]
    head = f"Acceptance bar: {CONTROLLER_LABEL.get(bar['subject'], bar['subject'])} ahead {rule}, at every budget: "
    return head + ("**met**." if bar["met"] else "**not met**; short against " + "; ".join(missed) + ".")


def _markdown(name: str, table: dict, meta: dict | None = None) -> str:
    meta = meta or {}
    if name in ("uniformity", "scaling", "single-frame"):
        lines = {"uniformity": _uniformity_md, "scaling": _scaling_md, "single-frame": _single_frame_md}[name](table)
        if meta.get("rejected"):
            lines += [f"Scenes left out (no supervisable pose in 50 draws, or rejected at a configuration): {len(meta['rejected'])}.", ""]
    else:
        arrival = meta.get("arrival") or "paper"
        lines = _navigation_md(table, paper_numbers=name == "navigation" and arrival == "paper", arrival=arrival)
        rejected = meta.get("rejected", [])
        if rejected:
            lines += [f"Rejected before any controller ran ({len(rejected)} tasks; not counted as failures):", ""]
            lines += [f"- {r['suite']} {r['map']} {r['task']}: {r['rejected']}" for r in rejected[:20]]
            lines += [f"- ... and {len(rejected) - 20} more (summary.json)"] if len(rejected) > 20 else []
            lines.append("")
        sources = meta.get("task_sources") or {}
        if sources:
            lines += ["Maps and where their tasks came from:", ""] + [f"- `{m}`: {src}" for m, src in sources.items()] + [""]
        lines += [f"Note: {n}" for n in meta.get("notes", [])]
    return "\n".join(lines) + "\n"


# -- CSV ---------------------------------------------------------------------------------------------


def _write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        return
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def _csv_rows(name: str, table: dict) -> dict[str, list[dict]]:
    """File name -> rows."""
    if name in ("uniformity", "scaling"):
        summary, levels, cmp = [], [], []
        for group, per_config in table.items():
            for config, entry in per_config.items():
                for s, v in entry["samplers"].items():
                    summary.append({"group": group, "config": config, "sampler": s, **{k: v[k] for k in ("kl", "collision_free_pct", "collision_free_strict_pct", "entropy_pct", "scenes")}})
                    pl = v["per_level"]
                    for t in range(len(pl["kl"])):
                        levels.append({"group": group, "config": config, "sampler": s, "level": t + 1, **{m: (pl[m][t] if t < len(pl[m]) else None) for m in pl}})
                for lv in entry.get("model_vs_targets", {}).get("levels", []):
                    cmp.append({"group": group, "config": config, **lv})
        return {"table.csv": summary, "per_level.csv": levels, "model_vs_targets.csv": cmp}
    if name == "single-frame":
        return {"table.csv": [{"group": g, "sampler": s, "budget": b, "success_pct": v, "scenes": per["scenes"]}
                              for g, ps in table.items() for s, per in ps.items() for b, v in per.items() if b != "scenes"]}
    cells = [{"group": g, "controller": c, "budget": b, **v} for g, t in table.items() for c, byb in t["cells"].items() for b, v in byb.items()]
    pairs = [{"group": g, **p} for g, t in table.items() for p in t["pairs"]]
    return {"table.csv": cells, "pairs.csv": pairs}


def write_tables(out: Path, name: str, meta: dict, keys: list[str] | None = None) -> dict:
    """``summary.json``, ``table.md`` and the CSV files of an experiment under ``out/<name>``, from
    the rows of ``keys`` (every stored row when None)."""
    table = aggregate(out, name, keys)
    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "summary.json").write_text(json.dumps(nan_to_none({"meta": meta, "table": table}), indent=1, default=str))
    (d / "table.md").write_text(_markdown(name, table, meta))
    for file, rows in _csv_rows(name, table).items():
        _write_csv(d / file, rows)
    return table


# -- docs/RESULTS.md -----------------------------------------------------------------------------------


def _machine() -> str:
    from ..machine import describe

    m = describe()
    return f"{m['cpu']}, {m['cores']} cores, Python {m['python']}"


#: Options whose value is a place on the machine that ran the command, and the placeholder the
#: docs show instead (defined in ``docs/method.md`` section 9), so the page names no machine path.
PATH_PLACEHOLDERS = {"--barn-dir": "BARN_DIR"}
BARN_DIR_NOTE = "`BARN_DIR` in a command: a folder of the 300 real BARN grids (`grid_<i>.npy`; docs/method.md section 9)."


def portable_command(command: str) -> str:
    """``command`` with the value of each option of :data:`PATH_PLACEHOLDERS` replaced by its
    placeholder (``--barn-dir`` and any folder -> ``--barn-dir BARN_DIR``)."""
    words = command.split(" ")
    for i in range(len(words) - 1):
        if words[i] in PATH_PLACEHOLDERS:
            words[i + 1] = PATH_PLACEHOLDERS[words[i]]
    return " ".join(words)


def write_report(out: Path, docs: Path) -> None:
    """Regenerate ``docs/RESULTS.md`` from the result folders that exist; the figures it shows are
    copied next to it (``docs/figures``) so that the page works from a checkout."""
    import shutil
    import time

    sections = {
        "uniformity": "Table I - C-Free uniformity per level (nominal dynamics: 2.5 m/s, 0.2 s, 6 steps)",
        "scaling": "Table II - operational scaling: KL divergence (lower is better)",
        "single-frame": "Table III - single-frame planning success rate (%)",
        "navigation": "Tables IV and V - end-to-end navigation, paired episodes",
        "navigation-maps": "Navigation on your own maps (paired episodes; no paper numbers: other maps)",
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
        "Our environments are generated here (BARN-style training maps, VisDiff-like polygons and indoor floors for",
        "evaluation, seed 1000, never a training seed), so the numbers are not the paper's data sets: compare",
        "orderings and margins. Small runs (`--quick`) hold tens of scenes or episodes per cell: differences of a few",
        "points are within their noise; the paired sign tests say which differences are not.",
        "",
    ]
    figures = out / "figures"
    for name, title in sections.items():
        summary = out / name / "summary.json"
        if not summary.exists():
            continue
        meta = json.loads(summary.read_text())["meta"]
        parts += [f"## {title}", "", f"Command: `{portable_command(meta.get('command', 'cfu eval ' + name))}`", ""]
        parts.append((out / name / "table.md").read_text())
        own = sorted((out / name).glob("*.png"))
        shared = sorted(figures.glob(f"{name.replace('-', '_')}*.png")) if figures.exists() else []
        for fig in own + shared:
            parts += [figure(fig), ""]
    figs = sorted(figures.glob("fig1*.png")) if figures.exists() else []
    if figs:
        parts += ["## Figure 1 analogue", "", "512 samples per sampler on one cluttered local map: collision-free (blue) and colliding (grey)",
                  "trajectories, the goal (star) and the cheapest trajectory under the paper's cost (dashed orange).", ""]
        parts += [figure(f) for f in figs] + [""]
    if any(line.startswith("Command: ") and "BARN_DIR" in line for line in parts):
        parts.insert(4, BARN_DIR_NOTE)
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text("\n".join(parts) + "\n")
