"""Figures: the paper's Fig. 1 analogue, uniformity per level, success rate vs budget."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..plotting import _plt, grid_extent
from .labels import CONTROLLER_LABEL, CONTROLLER_ORDER, SAMPLER_LABEL, SAMPLER_ORDER

__all__ = ["make_figures", "figure_one", "uniformity_level_plots"]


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
