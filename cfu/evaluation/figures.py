"""Figures: the paper's Fig. 1 analogue, success rate vs budget, uniformity per level."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..plotting import _plt, grid_extent
from .report import CONTROLLER_LABEL, CONTROLLER_ORDER, SAMPLER_LABEL, SAMPLER_ORDER

__all__ = ["make_figures", "figure_one"]


def figure_one(path: Path, model: str | None, env_index: int = 3, samples: int = 512, seed: int = 0) -> None:
    """512 samples per sampler on one cluttered local map: free (blue) vs colliding (grey)
    trajectories, the goal (star) and the cheapest trajectory under the paper's cost (orange)."""
    from ..costs import CostConfig, FootprintTable, TrajectoryCost
    from ..supervision.config import Discretisation
    from ..supervision.pipeline import supervise
    from .cli import EVAL_SEED, _polygon_env
    from .common import SamplerSet, rollout_collides, sample_poses, scene_local_map
    from .sampler_metrics import NOMINAL, eval_scene_for

    env = _polygon_env(env_index)
    scene = eval_scene_for(env, env_index, 0, EVAL_SEED)
    lm = scene_local_map(scene.occupancy)
    sup = supervise(NOMINAL, lm.sdf, lm.geometry)
    disc = Discretisation.for_config(NOMINAL)
    last = disc.centre(sup.cells[-1])
    goal = last[np.argmax(np.abs(last[:, 1]) + 0.3 * last[:, 0])][:2]  # a far, off-axis safe cell
    names = [s for s in SAMPLER_ORDER if s != "cfu" or model]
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
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    written = []
    p = figs / "fig1_samplers.png"
    figure_one(p, model)
    written.append(p)
    sf = out / "single-frame" / "summary.json"
    if sf.exists():
        t = json.loads(sf.read_text())["table"]
        series = {s: {b: v for b, v in per.items() if b != "scenes"} for s, per in t.items()}
        p = figs / "single_frame_success.png"
        _budget_plot(p, series, "Single-frame planning", SAMPLER_LABEL, SAMPLER_ORDER)
        written.append(p)
    nav = out / "navigation" / "summary.json"
    if nav.exists():
        t = json.loads(nav.read_text())["table"]
        for perc, per in t.items():
            series = {c: {b: v["success_pct"] for b, v in byb.items()} for c, byb in per.items()}
            p = figs / f"navigation_success_{perc}.png"
            _budget_plot(p, series, f"End-to-end navigation ({perc})", CONTROLLER_LABEL, CONTROLLER_ORDER)
            written.append(p)
    uni = out / "uniformity" / "summary.json"
    if uni.exists():
        t = json.loads(uni.read_text())["table"].get("nominal", {})
        plt = _plt()
        fig, ax = plt.subplots(figsize=(5.5, 3.8))
        for s in SAMPLER_ORDER:
            if s in t:
                kl = t[s]["kl_per_level"]
                ax.plot(range(1, len(kl) + 1), kl, marker="o", label=SAMPLER_LABEL[s])
        ax.set_xlabel("level t")
        ax.set_ylabel("KL(Q || P*) [nats]")
        ax.set_title("Uniformity per level")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        p = figs / "uniformity_per_level.png"
        fig.savefig(p, dpi=100)
        plt.close(fig)
        written.append(p)
    return written
