"""Figures: the paper's Fig. 1 analogue, uniformity per level, success rate vs budget, and every
failed navigation episode over its map."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

from ..plotting import _plt, grid_extent
from .labels import CONTROLLER_LABEL, CONTROLLER_ORDER, SAMPLER_LABEL, SAMPLER_ORDER

__all__ = ["make_figures", "figure_one", "uniformity_level_plots", "failure_plots", "failure_plot_name"]


def figure_one(path: Path, model: str | None, env_index: int = 3, samples: int = 512, seed: int = 0) -> None:
    """512 samples per sampler on one cluttered local map: free (blue) vs colliding (grey)
    trajectories, the goal (star) and the cheapest trajectory under the paper's cost (orange)."""
    from ..costs import CostConfig, FootprintTable, TrajectoryCost
    from ..supervision.config import Discretisation
    from .common import EVAL_SEED, SamplerSet, family_environment, rollout_collides, sample_poses, scene_local_map
    from .sampler_metrics import NOMINAL, eval_scene_for

    env = family_environment("polygon", env_index)
    scene, sup = eval_scene_for(env, env_index, 0, EVAL_SEED)
    lm = scene_local_map(scene.occupancy)
    disc = Discretisation.for_config(NOMINAL)
    last = disc.centre(sup.cells[-1])
    goal = last[np.argmax(np.abs(last[:, 1]) + 0.3 * last[:, 0])][:2]  # a far, off-axis safe cell
    names = [s for s in ("cfu", "c-uniform", "mppi", "log-mppi") if s != "cfu" or model]
    samplers = SamplerSet(NOMINAL, model).build(names)
    cost = TrajectoryCost(CostConfig(), FootprintTable(lm.costmap, lm.geometry, CostConfig().footprint), goal)
    plt = _plt()
    fig, axes = plt.subplots(1, len(samplers), figsize=(4 * len(samplers), 4.2))
    for ax, (name, sampler) in zip(np.atleast_1d(axes), samplers.items()):
        poses = sample_poses(sampler, lm, NOMINAL, samples, np.random.default_rng(seed))
        coll = rollout_collides(lm, poses).any(axis=1)
        ax.imshow(lm.occupancy, cmap="Greys", extent=grid_extent(lm.geometry), origin="upper", interpolation="nearest")
        for k in np.flatnonzero(coll):
            ax.plot(poses[k, :, 0], poses[k, :, 1], color="0.6", lw=0.4, alpha=0.5)
        for k in np.flatnonzero(~coll):
            ax.plot(poses[k, :, 0], poses[k, :, 1], color="tab:blue", lw=0.5, alpha=0.6)
        states = np.concatenate([poses, np.zeros(poses.shape[:2] + (1,), poses.dtype)], axis=-1)
        best = int(np.argmin(cost(states).total))
        ax.plot(poses[best, :, 0], poses[best, :, 1], "--", color="tab:orange", lw=2)
        ax.plot(*goal, marker="*", color="gold", markeredgecolor="k", markersize=16)
        ax.set_title(f"{SAMPLER_LABEL[name]}: {100 * (~coll).mean():.0f}% collision-free")
        ax.set_xlim(-1.5, 3.2)
        ax.set_ylim(-3.2, 3.2)
        ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def uniformity_level_plots(table: dict, folder: Path, config: str = "nominal") -> list[Path]:
    """Per ``family/lidar`` group of a uniformity table, ``per_level_<family>_<lidar>.png``: KL,
    collision-free % (paper convention) and collision-free % (strict) against the level, one
    line per sampler."""
    plt = _plt()
    written = []
    panels = (("kl", "KL(Q || P*) [nats]"), ("collision_free_pct", "collision-free % (paper)"), ("collision_free_strict_pct", "collision-free % (strict)"))
    for group, per_config in sorted(table.items()):
        per = per_config.get(config, {}).get("samplers", {})
        if not per:
            continue
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6))
        for ax, (metric, label) in zip(axes, panels):
            for s in [s for s in SAMPLER_ORDER if s in per]:
                ys = [np.nan if v is None else v for v in per[s]["per_level"][metric]]
                ax.plot(range(1, len(ys) + 1), ys, marker="o", label=SAMPLER_LABEL[s], ls="--" if s.startswith("targets") else "-")
            ax.set_xlabel("level t")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"Uniformity per level: {group.replace('/', ' scenes, ')} LiDAR")
        fig.tight_layout()
        path = folder / f"per_level_{group.replace('/', '_')}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def _budget_plot(path: Path, series: dict[str, dict], title: str, labels: dict[str, str], order: tuple[str, ...]) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name in order:
        if name not in series:
            continue
        pts = sorted((int(b), v) for b, v in series[name].items())
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=labels[name])
    ax.set_xscale("log", base=2)
    ax.set_xlabel("sampling budget (trajectories)")
    ax.set_ylabel("success rate [%]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def failure_plot_name(row: dict) -> str:
    """``<map>_<task>_<controller>_<budget>.png`` of an episode row (characters other than letters,
    digits and ``._@-`` as ``-``), with ``_r<trial>``, ``_<perception>`` and ``_route-<mode>`` where
    they are not trial 0, LiDAR and goal only."""
    def safe(text: object) -> str:
        return re.sub(r"[^A-Za-z0-9._@-]+", "-", str(text)).strip("-")

    name = f"{safe(row['map'])}_{safe(row['task'])}_{safe(row['controller'])}_{row['budget']}"
    if row.get("trial", 0):
        name += f"_r{row['trial']}"
    if row.get("perception", "lidar") != "lidar":
        name += f"_{safe(row['perception'])}"
    if row.get("route", "none") != "none":
        name += f"_route-{safe(row['route'])}"
    return name + ".png"


def _view_m(points: list[np.ndarray], geometry, margin_m: float = 1.5) -> tuple[float, float, float, float]:
    """``(x0, x1, y0, y1)``: the box around ``points`` ``(N, 2)`` with a margin, within the map."""
    xy = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points])
    ex0, ex1, ey0, ey1 = geometry.extent_m
    x0, y0 = np.maximum(xy.min(axis=0) - margin_m, (ex0, ey0))
    x1, y1 = np.minimum(xy.max(axis=0) + margin_m, (ex1, ey1))
    return float(x0), float(x1), float(y0), float(y1)


def _crop(cells: np.ndarray, geometry, view: tuple[float, float, float, float]) -> tuple[np.ndarray, list[float]]:
    """The part of a map array ``(H, W)`` inside ``view`` and its extent (drawing a large map whole is slow)."""
    x0, x1, y0, y1 = view
    res = geometry.resolution_m
    ox, oy = geometry.origin_xy_m
    h, w = cells.shape
    c0, c1 = max(0, int((x0 - ox) / res)), min(w, int(math.ceil((x1 - ox) / res)))
    r_lo, r_hi = max(0, int((y0 - oy) / res)), min(h, int(math.ceil((y1 - oy) / res)))  # rows counted from the bottom
    part = cells[h - r_hi : h - r_lo, c0:c1]
    return part, [ox + c0 * res, ox + c1 * res, oy + r_lo * res, oy + r_hi * res]


def _failure_figure(path: Path, row: dict, nav_task) -> None:
    from .tasks import load_grid, planner_grid

    plt = _plt()
    world = load_grid(nav_task.map_ref)
    planner = planner_grid(nav_task.map_ref)
    task = nav_task.task
    traj = np.asarray(row["trajectory"], dtype=np.float64) if row.get("trajectory") else None
    end = traj[-1, :2] if traj is not None else (np.asarray(row["final_xy"]) if row.get("final_xy") else None)
    shown = [np.array(task.start[:2]), np.array(task.goal)] + [a for a in (traj[:, :2] if traj is not None else None, nav_task.route, end) if a is not None]
    view = _view_m(shown, world.geometry)
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * (view[3] - view[2]) / max(view[1] - view[0], 1e-6) + 0.6))
    cells, extent = _crop(world.occupied, world.geometry, view)
    ax.imshow(cells, cmap="Greys", vmin=0, vmax=1.6, extent=extent, origin="upper", interpolation="nearest")
    if planner is not world and planner.geometry == world.geometry:
        for differ, colour, label in ((world.occupied & ~planner.occupied, (0.85, 0.1, 0.1, 0.45), "obstacle the planner's map lacks"),
                                      (~world.occupied & planner.occupied, (0.1, 0.3, 0.9, 0.35), "planner's obstacle not in the world")):
            if differ.any():
                part, _ = _crop(differ, world.geometry, view)
                overlay = np.zeros(part.shape + (4,))
                overlay[part] = colour
                ax.imshow(overlay, extent=extent, origin="upper", interpolation="nearest")
                ax.plot([], [], "s", color=colour, label=label)
    if nav_task.route is not None:
        ax.plot(nav_task.route[:, 0], nav_task.route[:, 1], "--", color="tab:green", lw=1.2, label="route")
    if traj is not None:
        ax.plot(traj[:, 0], traj[:, 1], color="tab:blue", lw=1.4, label="driven")
    x, y, th = task.start
    ax.arrow(x, y, 0.4 * math.cos(th), 0.4 * math.sin(th), width=0.04, color="tab:blue", length_includes_head=True)
    ax.plot(x, y, "o", color="tab:blue", label="start")
    ax.plot(*task.goal, marker="*", color="gold", markeredgecolor="k", markersize=15, ls="", label="goal")
    if task.goal_yaw is not None:
        ax.arrow(task.goal[0], task.goal[1], 0.4 * math.cos(task.goal_yaw), 0.4 * math.sin(task.goal_yaw), width=0.03, color="goldenrod",
                 length_includes_head=True)
    if end is not None:
        ax.plot(end[0], end[1], "X", color="tab:red", markeredgecolor="k", markersize=11, ls="", label=f"end: {row['outcome']}")
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{row['controller']} @ {row['budget']}, {row.get('perception', '')}, route {row.get('route', 'none')}: "
                 f"{row['outcome']} at {row.get('time_s', 0):.1f} of {row.get('time_limit_s', 0):.1f} s\n{row['map']} {row['task']} trial {row.get('trial', 0)}",
                 fontsize=8)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def failure_plots(folder: Path, rows: list[dict], tasks: list) -> tuple[list[Path], str | None]:
    """Draw every episode row that did not succeed over its map, in ``folder``
    (:func:`failure_plot_name`): the map near the episode (obstacles the planner's map lacks in red,
    its own in blue), the route, the path driven (rows keep the trajectory of a failed
    episode), the start pose, the goal (and its heading) and where and how the episode ended.
    ``tasks``: the run's :class:`cfu.evaluation.tasks.NavTask` (maps and routes). Plots of
    earlier runs that this run has not are removed, so that the folder shows this run. Returns the
    plots, and why there are none (matplotlib missing) or None."""
    failed = [r for r in rows if "rejected" not in r and r.get("outcome") != "success"]
    by_task = {(t.map_id, t.task_id): t for t in tasks}
    wanted = {failure_plot_name(r): r for r in failed if (r["map"], r["task"]) in by_task}
    if folder.exists():
        for old in folder.glob("*.png"):
            if old.name not in wanted:
                old.unlink()
    if not wanted:
        return [], None
    try:
        _plt()
    except ImportError:
        return [], "matplotlib is not installed (pip install 'cfu-onboard[viz]')"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, row in sorted(wanted.items(), key=lambda kv: kv[1]["map"]):  # map by map: the grid cache holds
        _failure_figure(folder / name, row, by_task[(row["map"], row["task"])])
        written.append(folder / name)
    return written, None


def make_figures(out: Path, model: str | None) -> list[Path]:
    """The Fig. 1 analogue and success-vs-budget plots of the finished experiments, in ``out/figures``."""
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    written = []
    p = figs / "fig1_samplers.png"
    figure_one(p, model)
    written.append(p)
    sf = out / "single-frame" / "summary.json"
    if sf.exists():
        for group, t in json.loads(sf.read_text())["table"].items():
            series = {s: {b: v for b, v in per.items() if b != "scenes"} for s, per in t.items()}
            p = figs / f"single_frame_success_{group.replace('/', '_')}.png"
            _budget_plot(p, series, f"Single-frame planning ({group})", SAMPLER_LABEL, SAMPLER_ORDER)
            written.append(p)
    nav = out / "navigation" / "summary.json"
    if nav.exists():
        for group, g in json.loads(nav.read_text())["table"].items():
            series = {c: {b: v["success_pct"] for b, v in byb.items()} for c, byb in g["cells"].items()}
            p = figs / f"navigation_success_{group.replace('|', '_')}.png"
            _budget_plot(p, series, f"End-to-end navigation ({group.replace('|', ', ')})", CONTROLLER_LABEL, CONTROLLER_ORDER)
            written.append(p)
    return written
