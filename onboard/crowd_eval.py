"""``cfu eval crowd``: the robot runtime crossing crowds, paired across controllers and settings.

Every episode is the whole runtime in lockstep (:class:`onboard.lockstep.LockstepSim`: the fake S2
sees the people, the core tracks them, plans and guards the commands, the fake ECU drives the
plant) on a generated crossing (:func:`cfu.crowd.crossing_task`: a 16 m hall, start and goal
10-12 m apart through two opposing streams, 0.05-0.3 people per m^2 walking 0.8-1.6 m/s), for
each controller and each *variant*:

* ``people``: the configuration as shipped (``config/sim.yaml``): the tracker, the
  ``dynamic_obstacle`` critic and the safety layer's speed and separation monitor;
* ``static``: none of them (the runtime before people were seen: the crowd is only what the
  local map shows of it, frame by frame);
* ``sampler``: as ``people``, and the swept space of the next second stamped into the map the
  C-Uniform / CFU initialiser samples on (``mpc.moving_in_map: sampler``).

People react to the robot (``--reactive yes``: they avoid its rectangle) or do not (``no``: they
walk through it, the worst case). The reference is a blind robot that drives the straight line
at the top speed and stops at the goal. A contact with the robot moving (> 0.1 m/s) ends an
episode (outcome ``contact``); contacts with the robot at rest are counted and it goes on.

Per episode: outcome, time to the goal, contacts by class (robot moving or at rest; who closed
the gap), the minimum separation to anyone, the time stopped; the tables count arrivals within
30-300 s too (the times within the limit). Per crossing (with the blind reference): :func:`standing_blocked`, the share of
the time the speed and separation monitor would hold a robot standing at the crossing's midpoint
if it knew every person exactly, a bound from the crowd alone on how much of the crossing any
passively safe robot can spend moving. Results go to ``<out>/crowd/``:
``rows.jsonl`` (a rerun skips finished episodes), ``summary.json``, ``table.md``, ``rows.csv``
and ``contacts/`` (a plot of every contact: the hall, the robot's path, the people then).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cfu.costs import FootprintSpec
from cfu.crowd import ContactMonitor, RobotState, crossing_task, make_crowd
from cfu.evaluation.common import EVAL_SEED, ResultStore
from cfu.evaluation.paired import paired_counts
from cfu.mission import Mission
from cfu.parallel import Parallel

from .lockstep import LockstepSim
from .planner import build_controller

__all__ = ["CrowdEvalConfig", "VARIANTS", "run_crowd", "crowd_summary", "episode"]

log = logging.getLogger(__name__)

VARIANTS = ("people", "static", "sampler")
BLIND = "blind"
REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class CrowdEvalConfig:
    crossings: int = 100
    reactive: tuple[bool, ...] = (False, True)
    controllers: tuple[str, ...] = ("cfu-mppi",)
    variants: tuple[str, ...] = ("people", "static")
    blind: bool = True
    time_limit_s: float = 180.0  # dense crowds that do not react hold a passively safe robot most of the time (standing_blocked)
    max_speed_mps: float = 1.0
    budget: int = 2048
    compute_time_s: float = 0.04  # modelled per plan (lockstep): deterministic for a seed
    config: str = "config/sim.yaml"
    density_per_m2: float | None = None  # None: drawn per crossing in 0.05-0.3
    seed: int = EVAL_SEED
    plots: bool = True
    extra: dict = field(default_factory=dict)

    def items(self) -> list[dict]:
        out = []
        for i in range(self.crossings):
            for reactive in self.reactive:
                base = {"crossing": i, "seed": self.seed + i, "reactive": reactive}
                if self.blind:
                    out.append({**base, "controller": BLIND, "variant": "-"})
                for c in self.controllers:
                    for v in self.variants:
                        out.append({**base, "controller": c, "variant": v})
        return out

    def key(self, item: dict) -> str:
        return f"{item['seed']}|{'reactive' if item['reactive'] else 'blind-people'}|{item['controller']}|{item['variant']}"

    def settings(self) -> dict:
        return {"time_limit_s": self.time_limit_s, "max_speed_mps": self.max_speed_mps, "budget": self.budget,
                "compute_time_s": self.compute_time_s, "config": self.config, "density": self.density_per_m2}


def _load_config(cfg: CrowdEvalConfig):
    """The robot configuration the episodes start from (``cfg.config``, relative to the repository
    where it is not a path from here)."""
    from onboard.config import load_config

    path = Path(cfg.config)
    return load_config(path if path.exists() else REPO / path)


def _robot_config(cfg: CrowdEvalConfig, item: dict, task):
    from onboard.sim import sim_config

    rc = _load_config(cfg)
    ctl = rc.control
    mpc = ctl.mpc
    variant = item["variant"]
    critics = tuple(c for c in mpc.cost.critics if variant != "static" or c.name != "dynamic_obstacle")
    mpc = replace(mpc, budget=cfg.budget, cost=replace(mpc.cost, critics=critics),
                  vehicle=replace(mpc.vehicle, max_speed_mps=min(cfg.max_speed_mps, mpc.vehicle.max_speed_mps)),
                  moving_in_map="sampler" if variant == "sampler" else "none")
    ctl = replace(ctl, controller=item["controller"], map="", route_xy_m=None, goal_xy_m=None, mpc=mpc, seed=int(item["seed"]),
                  tracker=replace(ctl.tracker, enabled=variant != "static"))
    safety = replace(rc.safety, separation=replace(rc.safety.separation, enabled=variant != "static"))
    sim = replace(rc.sim, start_pose=task.start, goal_xy_m=task.goal, time_limit_s=cfg.time_limit_s)
    return sim_config(replace(rc, control=ctl, safety=safety, sim=sim))


def _blind(cfg: CrowdEvalConfig, task, crowd, footprint, rate_hz: float = 100.0):
    """The reference: straight at the goal at the top speed (3 m/s^2 to get there), stopping at it
    (braking at 4 m/s^2 from where it must), people ignored."""
    x, y, yaw = task.start
    gx, gy = task.goal
    yaw = math.atan2(gy - y, gx - x)
    dt = 1.0 / rate_hz
    monitor = ContactMonitor(footprint)
    v, t, stopped, path = 0.0, 0.0, 0.0, 0.0
    traj = []
    outcome = "time limit"
    while t < cfg.time_limit_s:
        left = math.hypot(gx - x, gy - y)
        if left <= 0.05 and v <= 0.05:
            outcome = "arrived"
            break
        target = min(cfg.max_speed_mps, math.sqrt(2.0 * 4.0 * max(left - 0.02, 0.0)))
        v = min(target, v + 3.0 * dt) if target > v else max(target, v - 4.0 * dt)
        crowd.step(t, dt, RobotState((x, y, yaw), v, footprint))
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        path += v * dt
        t += dt
        stopped += dt if v <= 0.1 else 0.0
        traj.append((t, x, y, yaw, v))
        onsets = monitor.update(t, (x, y, yaw), (v * math.cos(yaw), v * math.sin(yaw)), crowd)
        if any(c.robot_moving for c in onsets):
            outcome = "contact"
            break
    return outcome, t, path, monitor, stopped, np.array(traj)


def standing_blocked(cfg: CrowdEvalConfig, task, crowd, separation, footprint, rate_hz: float = 100.0, settle_s: float = 5.0,
                     duration_s: float = 60.0) -> float:
    """How much of the time a robot standing at the crossing's midpoint, facing the goal, would
    be held by the speed and separation monitor (``separation``, the configuration's) if it knew
    every person exactly (true positions and velocities, radii): a bound on how much of a
    crossing any passively safe robot can spend moving, from the crowd alone. People pass the
    standing robot (reactive ones avoid it); the first ``settle_s`` of ``duration_s`` (at most the
    time limit) are left out."""
    from .separation import SeparationMonitor

    pose = (0.5 * (task.start[0] + task.goal[0]), 0.5 * (task.start[1] + task.goal[1]), task.start[2])
    monitor = SeparationMonitor(separation, footprint)
    dt = 1.0 / rate_hz
    every = max(1, int(round(0.1 * rate_hz)))  # one check a control period
    held = checks = 0
    t, step = 0.0, 0
    while t < min(duration_s, cfg.time_limit_s):
        crowd.step(t, dt, RobotState(pose, 0.0, footprint))
        t += dt
        step += 1
        if step % every or t < settle_s:
            continue
        r = crowd.radii
        tracks = np.column_stack([crowd.positions, crowd.velocities, np.zeros(len(r)), np.zeros(len(r)), r])
        held += monitor.limit(t, pose, tracks, 0.1, at_rest=True).stop
        checks += 1
    return held / max(checks, 1)


def episode(cfg: CrowdEvalConfig, item: dict) -> dict:
    """One crossing for one controller and variant: its row (and, for contacts, plot data)."""
    task = crossing_task(int(item["seed"]), density_per_m2=cfg.density_per_m2, reactive=bool(item["reactive"]))
    crowd = make_crowd(task.crowd, task.grid)
    t0 = time.perf_counter()
    frames: list = []
    people: dict | None
    if item["controller"] == BLIND:
        outcome, t_end, path, monitor, stopped, traj = _blind(cfg, task, crowd, FootprintSpec())
        people = {**monitor.to_dict(), "stopped_s": round(stopped, 3)}
        shipped = _load_config(cfg)
        extra: dict = {"standing_blocked": round(standing_blocked(cfg, task, make_crowd(task.crowd, task.grid), shipped.safety.separation,
                                                            shipped.control.mpc.cost.footprint), 4)}
    else:
        rc = _robot_config(cfg, item, task)
        controller, _ = build_controller(rc)
        sim = LockstepSim(rc, controller, task.grid, Mission(task.goal, None, rc.control.mission), cfg.compute_time_s, crowd=crowd,
                          record=cfg.plots)
        try:
            res = sim.run(cfg.time_limit_s)
        finally:
            sim.close()
            controller.close()
        outcome, t_end, path, people = res.summary.outcome, res.time_s, res.path_length_m, res.people
        traj = res.trajectory if res.trajectory is not None else np.zeros((0, 5))
        frames = res.crowd_frames
        c = sim.core.counters
        extra = {"separation_stops": c.separation_stops, "separation_caps": c.separation_caps, "faults": res.summary.faults,
                 "recoveries": sim.core.navigator.recoveries if sim.core.navigator else 0}
        if outcome == "arrived" and not res.success:
            outcome = "time limit"
    assert people is not None  # a run with a crowd reports its people
    contacts = people["contacts"]
    row = {
        "key": cfg.key(item), **item, **cfg.settings(), "task": task.name, "density_per_m2": round(task.crowd.density_per_m2, 4),
        "distance_m": round(task.distance_m, 3), "outcome": outcome, "arrived": outcome == "arrived",
        "time_s": round(t_end, 2), "time_to_goal_s": round(t_end, 2) if outcome == "arrived" else None, "path_length_m": round(path, 3),
        "contacts_moving": sum(c["robot_moving"] for c in contacts), "contacts_at_rest": sum(not c["robot_moving"] for c in contacts),
        "closer_robot": sum(c["closer"] == "robot" for c in contacts), "closer_person": sum(c["closer"] == "person" for c in contacts),
        "min_gap_m": people["min_gap_m"], "stopped_s": people["stopped_s"], "contacts": contacts, **extra,
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    if cfg.plots and contacts:
        row["_plot"] = {"grid": task.grid, "traj": np.asarray(traj), "frames": frames, "start": task.start, "goal": task.goal}
    return row


def _episode_job(args):
    cfg, item = args
    return episode(cfg, item)


def _plot_contacts(folder: Path, row: dict) -> int:
    """One PNG per contact: the hall, the robot's path (speed-coloured), the people at that moment."""
    from cfu.plotting import _plt, grid_extent

    data = row.pop("_plot")
    folder.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    traj, frames = data["traj"], data["frames"]
    n = 0
    for i, c in enumerate(row["contacts"]):
        fig, ax = plt.subplots(figsize=(6, 6))
        grid = data["grid"]
        ax.imshow(grid.occupied, cmap="Greys", extent=grid_extent(grid.geometry), origin="upper", interpolation="nearest")
        if len(traj):
            cols = (1, 2) if traj.shape[1] >= 5 else (0, 1)
            upto = traj[traj[:, 0] <= c["t_s"] + 1e-6] if traj.shape[1] >= 5 else traj
            ax.scatter(upto[:, cols[0]], upto[:, cols[1]], c=upto[:, 4] if upto.shape[1] >= 5 else None, s=2, cmap="viridis", vmin=0, vmax=1.5)
        if frames:
            k = int(np.argmin([abs(f[0] - c["t_s"]) for f in frames]))
            _, ids, pos, rad = frames[k]
            for pid, (px, py), r in zip(ids, pos, rad):
                ax.add_patch(plt.Circle((px, py), r, color="tab:red" if pid == c["person_id"] else "tab:gray", alpha=0.6))
            # The person's last 3 s.
            past = [(f[0], f[2][list(f[1]).index(c["person_id"])]) for f in frames[max(0, k - 30) : k + 1] if c["person_id"] in list(f[1])]
            if past:
                p = np.array([q for _, q in past])
                ax.plot(p[:, 0], p[:, 1], "-", color="tab:red", lw=1)
        rx, ry, ryaw = c["robot_pose"]
        fp = FootprintSpec()
        body = np.array([[-fp.rear_offset_m, -fp.width_m / 2], [fp.length_m - fp.rear_offset_m, -fp.width_m / 2],
                         [fp.length_m - fp.rear_offset_m, fp.width_m / 2], [-fp.rear_offset_m, fp.width_m / 2]])
        rot = np.array([[math.cos(ryaw), -math.sin(ryaw)], [math.sin(ryaw), math.cos(ryaw)]])
        ax.add_patch(plt.Polygon(body @ rot.T + [rx, ry], closed=True, color="tab:blue", alpha=0.8))
        ax.plot(*data["goal"], "*", color="gold", markeredgecolor="k", markersize=14)
        ax.set_xlim(rx - 4, rx + 4)
        ax.set_ylim(ry - 4, ry + 4)
        state = "MOVING" if c["robot_moving"] else "at rest"
        ax.set_title(f"{row['task']} {row['controller']}/{row['variant']} {'reactive' if row['reactive'] else 'non-reactive'}\n"
                     f"t {c['t_s']:.2f} s: robot {state} {c['robot_speed_mps']:.2f} m/s, person {c['person_speed_mps']:.2f} m/s, "
                     f"{c['closer']} closed the gap", fontsize=8)
        ax.set_aspect("equal")
        fig.tight_layout()
        name = row["key"].replace("|", "_") + f"_{i}.png"
        fig.savefig(folder / name, dpi=80)
        plt.close(fig)
        n += 1
    return n


def run_crowd(cfg: CrowdEvalConfig, out: Path, parallel: Parallel | None = None) -> tuple[list[str], dict]:
    """Run (or resume) the episodes (``parallel``: where; default one at a time in this process);
    returns the run's keys and its summary (also written)."""
    from cfu.progress import progress

    parallel = Parallel(workers=1) if parallel is None else parallel

    folder = Path(out) / "crowd"
    store = ResultStore(folder / "rows.jsonl")
    items = cfg.items()
    keys = [cfg.key(it) for it in items]
    todo = [it for it in items if not store.done(cfg.key(it), cfg.settings())]
    print(f"crowd: {len(items)} episodes, {len(items) - len(todo)} done, {len(todo)} to run")
    done = 0
    for _, row in progress(parallel.map(_episode_job, [(cfg, it) for it in todo]),
                           desc="crowd", total=len(todo), disable=False):
        if "_plot" in row:
            try:
                row["plots"] = _plot_contacts(folder / "contacts", row)
            except ImportError:
                row.pop("_plot", None)
        store.add(row)
        done += 1
        if done % 10 == 0 or done == len(todo):
            print(f"crowd: {done}/{len(todo)} episodes run", flush=True)
    rows = store.select(keys)
    summary = crowd_summary(rows)
    summary["settings"] = {**cfg.settings(), "crossings": cfg.crossings, "controllers": list(cfg.controllers), "variants": list(cfg.variants),
                           "reactive": list(cfg.reactive), "eval_seed": cfg.seed}
    (folder / "summary.json").write_text(json.dumps(summary, indent=1))
    _write_csv(folder / "rows.csv", rows)
    (folder / "table.md").write_text(crowd_table(summary))
    return keys, summary


def _write_csv(path: Path, rows: list[dict]) -> None:
    cols = ["key", "crossing", "seed", "reactive", "controller", "variant", "density_per_m2", "distance_m", "outcome", "arrived", "time_s",
            "time_to_goal_s", "contacts_moving", "contacts_at_rest", "closer_robot", "closer_person", "min_gap_m", "stopped_s", "path_length_m"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _median(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


DENSITY_BINS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3)
#: Arrivals counted within each of these times (those within every episode's time limit).
ARRIVAL_TIMES_S = (30, 60, 90, 120, 180, 300)


def _by_density(rows: list[dict]) -> list[dict]:
    """Arrivals and contacts with the robot moving per density bin [people per m^2]."""
    out = []
    for lo, hi in zip(DENSITY_BINS[:-1], DENSITY_BINS[1:]):
        rs = [r for r in rows if lo <= r["density_per_m2"] < hi or (hi == DENSITY_BINS[-1] and r["density_per_m2"] == hi)]
        if rs:
            held = [r["standing_blocked"] for r in rs if r.get("standing_blocked") is not None]
            out.append({"density": f"{lo:.2f}-{hi:.2f}", "n": len(rs), "arrived": sum(r["arrived"] for r in rs),
                        "contacts_moving": sum(r["contacts_moving"] for r in rs),
                        "standing_blocked_mean": float(np.mean(held)) if held else None})
    return out


def crowd_summary(rows: list[dict]) -> dict:
    """Per (people reactive?, controller, variant): arrivals, contacts by class, separations, times;
    and paired sign tests of arrival (and of "no contact while moving") between the groups."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((bool(r["reactive"]), r["controller"], r["variant"]), []).append(r)
    table = []
    for (reactive, ctl, variant), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1] == BLIND, kv[0][1], kv[0][2])):
        n = len(rs)
        moving = [r["contacts_moving"] for r in rs]
        table.append({
            "reactive": reactive, "controller": ctl, "variant": variant, "n": n,
            "arrived": sum(r["arrived"] for r in rs), "arrived_pct": 100.0 * sum(r["arrived"] for r in rs) / n,
            "contacts_moving": int(sum(moving)), "episodes_with_moving_contact": sum(m > 0 for m in moving),
            "contacts_at_rest": int(sum(r["contacts_at_rest"] for r in rs)),
            "closer_robot": int(sum(r["closer_robot"] for r in rs)), "closer_person": int(sum(r["closer_person"] for r in rs)),
            "min_gap_m_median": _median(r["min_gap_m"] for r in rs), "min_gap_m_min": min((r["min_gap_m"] for r in rs if r["min_gap_m"] is not None), default=None),
            "stopped_s_median": _median(r["stopped_s"] for r in rs), "time_to_goal_s_median": _median(r["time_to_goal_s"] for r in rs),
            "arrived_by_s": {str(t): sum(r["arrived"] and r["time_s"] <= t for r in rs) for t in ARRIVAL_TIMES_S
                             if all(t <= r.get("time_limit_s", math.inf) + 1e-9 for r in rs)},
            "outcomes": {o: sum(r["outcome"] == o for r in rs) for o in sorted({r["outcome"] for r in rs})},
            "by_density": _by_density(rs),
        })
    pairs = []
    by = {g: {r["seed"]: r for r in rs} for g, rs in groups.items()}
    names = sorted(by)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if a[0] != b[0]:
                continue
            ra, rb = by[a], by[b]
            arrived = paired_counts({k: v["arrived"] for k, v in ra.items()}, {k: v["arrived"] for k, v in rb.items()})
            clean = paired_counts({k: v["contacts_moving"] == 0 for k, v in ra.items()}, {k: v["contacts_moving"] == 0 for k, v in rb.items()})
            pairs.append({"reactive": a[0], "a": f"{a[1]}/{a[2]}", "b": f"{b[1]}/{b[2]}", "arrived": arrived, "no_moving_contact": clean})
    return {"groups": table, "pairs": pairs}


def _fmt(v, nd=2) -> str:
    if v is None:
        return "-"
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def crowd_table(summary: dict) -> str:
    lines = ["# Crowd crossings (`cfu eval crowd`)", "",
             "| people | controller | variant | n | arrived | contacts, robot moving (episodes) | contacts, robot at rest | robot / person closed | "
             "min gap median (min) [m] | stopped median [s] | time to goal median [s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in summary["groups"]:
        lines.append(f"| {'reactive' if g['reactive'] else 'non-reactive'} | {g['controller']} | {g['variant']} | {g['n']} | "
                     f"{g['arrived']} ({g['arrived_pct']:.0f} %) | {g['contacts_moving']} ({g['episodes_with_moving_contact']}) | {g['contacts_at_rest']} | "
                     f"{g['closer_robot']} / {g['closer_person']} | {_fmt(g['min_gap_m_median'])} ({_fmt(g['min_gap_m_min'])}) | "
                     f"{_fmt(g['stopped_s_median'], 1)} | {_fmt(g['time_to_goal_s_median'], 1)} |")
    lines += ["", "By density [people per m^2]: arrived / crossings (contacts with the robot moving):", "",
              "| people | controller | variant | " + " | ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in zip(DENSITY_BINS[:-1], DENSITY_BINS[1:])) + " |",
              "|---|---|---|" + "---|" * (len(DENSITY_BINS) - 1)]
    for g in summary["groups"]:
        cells = {b["density"]: f"{b['arrived']}/{b['n']} ({b['contacts_moving']})" for b in g.get("by_density", [])}
        lines.append(f"| {'reactive' if g['reactive'] else 'non-reactive'} | {g['controller']} | {g['variant']} | "
                     + " | ".join(cells.get(f"{lo:.2f}-{hi:.2f}", "-") for lo, hi in zip(DENSITY_BINS[:-1], DENSITY_BINS[1:])) + " |")
    times = sorted({int(t) for g in summary["groups"] for t in g.get("arrived_by_s", {})})
    if times:
        lines += ["", "Arrived within a time [s] (of the crossings):", "",
                  "| people | controller | variant | " + " | ".join(f"{t} s" for t in times) + " |", "|---|---|---|" + "---|" * len(times)]
        for g in summary["groups"]:
            by = g.get("arrived_by_s", {})
            lines.append(f"| {'reactive' if g['reactive'] else 'non-reactive'} | {g['controller']} | {g['variant']} | "
                         + " | ".join(str(by[str(t)]) if str(t) in by else "-" for t in times) + " |")
    held = [(g, {b["density"]: b["standing_blocked_mean"] for b in g.get("by_density", []) if b.get("standing_blocked_mean") is not None})
            for g in summary["groups"] if g["controller"] == BLIND]
    if any(h for _, h in held):
        lines += ["", "A robot standing at the crossing's midpoint, people known exactly: the share of the time the speed and separation "
                  "monitor holds it (what any passively safe robot must spend waiting there):", "",
                  "| people | " + " | ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in zip(DENSITY_BINS[:-1], DENSITY_BINS[1:])) + " |",
                  "|---|" + "---|" * (len(DENSITY_BINS) - 1)]
        for g, h in held:
            lines.append(f"| {'reactive' if g['reactive'] else 'non-reactive'} | "
                         + " | ".join(f"{100 * h[k]:.0f} %" if k in h else "-" for k in (f"{lo:.2f}-{hi:.2f}" for lo, hi in zip(DENSITY_BINS[:-1], DENSITY_BINS[1:]))) + " |")
    lines += ["", "Paired on the same crossings (sign test, two-sided):", "",
              "| people | a | b | n | arrived a / b | only a / only b | p | no moving contact a / b | p |", "|---|---|---|---|---|---|---|---|---|"]
    for p in summary["pairs"]:
        a, c = p["arrived"], p["no_moving_contact"]
        lines.append(f"| {'reactive' if p['reactive'] else 'non-reactive'} | {p['a']} | {p['b']} | {a['n']} | {a['success_a_pct']:.0f} / {a['success_b_pct']:.0f} % | "
                     f"{a['only_a']} / {a['only_b']} | {a['p_value']:.3g} | {c['success_a_pct']:.0f} / {c['success_b_pct']:.0f} % | {c['p_value']:.3g} |")
    s = summary.get("settings", {})
    if s:
        lines += ["", "Settings: " + ", ".join(f"{k} {v}" for k, v in s.items())]
    return "\n".join(lines) + "\n"
