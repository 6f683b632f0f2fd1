"""Sampler experiments: uniformity (Table I), operational scaling (Table II), single-frame (Table III).

Metric (``method.md`` section 8): per level ``t >= 1`` the sampled states are binned on the
supervision grid. The domain is the OPEN-SPACE level set ``L_open[t]``; the target ``P*`` is
uniform on the safe cells inside it and ``epsilon = 1e-9`` on the rest of it, renormalised;
``Q`` is the histogram of the samples inside the domain; the metric is ``KL(Q || P*)`` in nats,
averaged over levels. The collision-free ratio counts trajectories with no collision (10
interpolation points per segment); the entropy ratio is the entropy of the samples over the safe
cells divided by the log of their number.

Single-frame planning: per local map, goals drawn uniformly from the last safe level set; a trial
succeeds at budget ``K`` when one of ``K`` sampled trajectories reaches the goal (within the
tolerance) without collision. One draw of the largest budget per trial serves every budget
(its first ``K`` trajectories are a draw of ``K``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..envs import Environment
from ..scenes import LocalScene, SceneSpec, make_scene, sample_pose
from ..supervision.config import Discretisation, SupervisionConfig
from ..supervision.levelsets import open_space_level_sets
from ..supervision.pipeline import SupervisionRejected, supervise
from .common import rollout_collides, sample_poses, scene_local_map

__all__ = ["SCALING_CONFIGS", "SamplerEvalConfig", "uniformity_metrics", "evaluate_scene", "eval_scene_for"]

F32 = np.float32
NOMINAL = SupervisionConfig()
SCALING_CONFIGS: dict[str, SupervisionConfig] = {
    "nominal": NOMINAL,
    "scale_v": replace(NOMINAL, speed_mps=1.25),
    "scale_dt": replace(NOMINAL, dt_s=0.1, steps=12),
    "scale_v_dt": replace(NOMINAL, speed_mps=1.25, dt_s=0.1, steps=12),
    "scale_v_dt_T": replace(NOMINAL, speed_mps=1.25, dt_s=0.1, steps=24),
}


@dataclass(frozen=True)
class SamplerEvalConfig:
    samples: int = field(default=50_000, metadata={"range": (1, 10**7)})
    epsilon: float = 1e-9
    budgets: tuple[int, ...] = (128, 256, 512, 1024, 2048, 4096)
    goals_per_map: int = field(default=10, metadata={"range": (1, 1000)})
    goal_tolerance_m: float = 0.15


def uniformity_metrics(poses: np.ndarray, collides: np.ndarray, safe: list[np.ndarray], domain: list[np.ndarray], disc: Discretisation, epsilon: float = 1e-9) -> dict:
    """KL per level, collision-free ratio and entropy ratio of one sampler on one scene.

    The paper's conventions (the authors' ``run_c_safe_uniformity_analysis.py``): ``P*`` gives
    each safe cell probability ``1 / |S_t|`` and every other domain cell probability
    ``epsilon``, then is divided by its sum; ``Q`` is the histogram of the samples inside the
    domain ``D_t``. ``collides`` ``(K, T)`` marks the steps whose segment collides, under
    whichever convention the caller chose (:func:`rollout_collides`); ``collision_free_per_level``
    is the share of trajectories free up to each level.
    """
    kls, ents = [], []
    for t in range(1, len(domain)):
        dom_flat, _ = disc.flat(domain[t])
        if len(dom_flat) == 0:
            continue
        safe_flat, _ = disc.flat(safe[t]) if len(safe[t]) else (np.zeros(0, np.int64), None)
        in_safe = np.isin(dom_flat, safe_flat)
        if not in_safe.any():
            continue
        n_safe = int(in_safe.sum())
        flat, inside = disc.flat(disc.index(poses[:, t]))
        order = np.argsort(dom_flat)
        pos = np.searchsorted(dom_flat[order], flat)
        pos = np.clip(pos, 0, len(dom_flat) - 1)
        hit = inside & (dom_flat[order][pos] == flat)
        counts = np.bincount(order[pos[hit]], minlength=len(dom_flat)).astype(np.float64)
        if counts.sum() > 0:
            q = counts / counts.sum()
            p = np.where(in_safe, 1.0 / n_safe, epsilon)
            p /= p.sum()
            nz = q > 0
            kls.append(float((q[nz] * np.log(q[nz] / p[nz])).sum()))
        else:
            kls.append(float(math.log(1.0 / epsilon)))  # no sample in the domain at all
        cs = counts[in_safe]
        if cs.sum() > 0 and n_safe > 1:
            qs = cs / cs.sum()
            qs = qs[qs > 0]
            ents.append(float(-(qs * np.log(qs)).sum() / math.log(n_safe)))
        else:
            ents.append(0.0)
    hit_by = np.cumsum(collides, axis=1) > 0  # (K, T): collided at or before step t
    free_per_level = (1.0 - hit_by.mean(axis=0)).tolist()
    return {
        "kl": float(np.mean(kls)) if kls else math.nan,
        "kl_per_level": [round(v, 5) for v in kls],
        "collision_free": float(free_per_level[-1]) if free_per_level else math.nan,
        "collision_free_per_level": [round(v, 5) for v in free_per_level],
        "entropy_ratio": float(np.mean(ents)) if ents else math.nan,
        "entropy_per_level": [round(v, 5) for v in ents],
    }


def _reaches(poses: np.ndarray, collides: np.ndarray, goal: np.ndarray, tol: float, points: int = 10) -> np.ndarray:
    """``(K,)``: the trajectory passes within ``tol`` of ``goal`` before any collision."""
    frac = (np.arange(0, points + 1, dtype=F32) / F32(points))[:, None]
    a, b = poses[:, :-1, None, :2], poses[:, 1:, None, :2]
    d = np.sqrt(((a + (b - a) * frac - goal[:2]) ** 2).sum(-1)).min(-1)  # (K, T)
    near = d <= tol
    # Segments up to and including the first one that reaches the goal must be collision-free.
    first = np.where(near.any(1), near.argmax(1), near.shape[1] - 1)
    hit_before = np.take_along_axis(np.cumsum(collides, axis=1) > 0, first[:, None], axis=1)[:, 0]
    return near.any(1) & ~hit_before


def evaluate_scene(
    scene: LocalScene,
    scene_key: str,
    config_name: str,
    samplers: dict[str, object],
    cfg: SamplerEvalConfig,
    seed: int,
    single_frame: bool,
) -> list[dict]:
    """Every metric for one scene and one dynamics configuration; one row per sampler."""
    sup_cfg = SCALING_CONFIGS[config_name]
    t0 = time.perf_counter()
    lm = scene_local_map(scene.occupancy)
    try:
        sup = supervise(sup_cfg, lm.sdf, lm.geometry)
    except SupervisionRejected as exc:
        return [{"key": f"{scene_key}|{config_name}|rejected", "scene": scene_key, "config": config_name, "rejected": str(exc)}]
    domain = open_space_level_sets(sup_cfg).cells
    disc = Discretisation.for_config(sup_cfg)
    sup_s = time.perf_counter() - t0
    rows = []
    rng_goals = np.random.default_rng([seed, 11])
    last = sup.cells[-1]
    goals = disc.centre(last[rng_goals.integers(0, len(last), cfg.goals_per_map)]) if single_frame else None
    for si, (name, sampler) in enumerate(samplers.items()):
        rng = np.random.default_rng([seed, 23, si])
        t1 = time.perf_counter()
        poses = sample_poses(sampler, lm, sup_cfg, cfg.samples, rng)
        coll = rollout_collides(lm, poses, "paper")
        strict = rollout_collides(lm, poses, "strict")
        strict_free = 1.0 - (np.cumsum(strict, axis=1) > 0).mean(axis=0)
        row = {
            "key": f"{scene_key}|{config_name}|{name}",
            "scene": scene_key,
            "config": config_name,
            "sampler": name,
            **uniformity_metrics(poses, coll, sup.cells, domain, disc, cfg.epsilon),
            "collision_free_strict": float(strict_free[-1]),
            "collision_free_strict_per_level": [round(float(v), 5) for v in strict_free],
            "safe_counts": sup.counts,
            "sample_seconds": round(time.perf_counter() - t1, 3),
            "supervision_seconds": round(sup_s, 3),
        }
        if single_frame:
            kmax = max(cfg.budgets)
            success = {b: 0 for b in cfg.budgets}
            for g in goals:
                p = sample_poses(sampler, lm, sup_cfg, kmax, rng)
                c = rollout_collides(lm, p, "paper")
                ok = _reaches(p, c, g, cfg.goal_tolerance_m)
                for b in cfg.budgets:
                    success[b] += int(ok[:b].any())
            row["single_frame"] = {str(b): success[b] / len(goals) for b in cfg.budgets}
        rows.append(row)
    return rows


def eval_scene_for(source_env: Environment, env_index: int, pose_index: int, seed: int, spec: SceneSpec = SceneSpec(region="map")) -> LocalScene:
    """The evaluation scene ``pose_index`` of an environment (seeded; resampled until supervisable)."""
    for attempt in range(50):
        rng = np.random.default_rng([seed, 5, env_index, pose_index, attempt])
        pose = sample_pose(source_env, rng, spec)
        scene = make_scene(source_env, pose, spec, rng)
        try:
            supervise(NOMINAL, scene.sdf, scene.geometry)
        except SupervisionRejected:
            continue
        return scene
    raise RuntimeError(f"{source_env.name}: no supervisable pose in 50 attempts")

