"""Sampler experiments: uniformity (Table I), operational scaling (Table II), single-frame (Table III).

Metric (``docs/method.md`` section 8, the conventions of the authors' evaluation script): per level
``t >= 1`` the sampled states are binned on the supervision grid. The domain is the OPEN-SPACE
level set ``L_open[t]``; the target ``P*`` gives each safe cell inside it probability
``1 / |S_t|`` and every other domain cell ``epsilon = 1e-9``, then is divided by its sum; ``Q``
is the histogram of the samples inside the domain; the metric is ``KL(Q || P*)`` in nats. The
collision-free ratio counts trajectories with no collision up to level ``t`` (10 interpolation
points per segment; "paper": nearest-cell SDF < -0.051 m or off the map; "strict", its own
column: bilinear SDF <= 0); the entropy ratio is the entropy of the samples over the safe cells
divided by the log of their number. Every metric is kept per level and averaged over levels.

Scenes: a pose drawn in an evaluation environment of a map family (seed ``EVAL_SEED``), the
local map perceived there with one of the LiDARs of :data:`cfu.evaluation.common.LIDARS`, the
pose redrawn until the scene is supervisable. Samplers: those of
:class:`~cfu.evaluation.common.SamplerSet`, plus the scene's own supervision (``targets``).

Single-frame planning: per local map, goals drawn uniformly from the last safe level set; a trial
succeeds at budget ``K`` when one of ``K`` sampled trajectories reaches the goal (within the
tolerance) without collision. One draw of the largest budget per trial serves every budget
(its first ``K`` trajectories are a draw of ``K``).
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from ..envs import Environment
from ..perception import LocalMap
from ..scenes import LocalScene, SceneSpec, make_scene, sample_pose
from ..supervision.config import Discretisation, SupervisionConfig
from ..supervision.levelsets import open_space_level_sets
from ..supervision.pipeline import Supervision, SupervisionRejected, supervise
from .common import (
    EVAL_SEED,
    LIDARS,
    SamplerSet,
    family_environment,
    family_label,
    rollout_collides,
    sample_poses,
    scene_local_map,
)

__all__ = [
    "NOMINAL",
    "SCALING_CONFIGS",
    "SamplerEvalConfig",
    "SceneItem",
    "uniformity_metrics",
    "evaluate_scene",
    "eval_scene_for",
    "scene_rows",
]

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
    """Sizes of the sampler experiments (``docs/method.md`` section 8)."""

    samples: int = field(default=50_000, metadata={"range": (1, 10**7)})  # trajectories per sampler and scene
    epsilon: float = 1e-9  # P* on domain cells outside the safe level set
    budgets: tuple[int, ...] = (128, 256, 512, 1024, 2048, 4096)  # single-frame budgets
    goals_per_map: int = field(default=10, metadata={"range": (1, 1000)})
    goal_tolerance_m: float = 0.15


def uniformity_metrics(poses: np.ndarray, collides: np.ndarray, safe: list[np.ndarray], domain: list[np.ndarray], disc: Discretisation, epsilon: float = 1e-9) -> dict:
    """KL per level, collision-free ratio and entropy ratio of one sampler on one scene.

    Args:
        poses: ``(K, T + 1, 3)`` sampled trajectories, local frame [m, rad].
        collides: ``(K, T)`` whether each step's segment collides, under whichever convention
            the caller chose (:func:`rollout_collides`).
        safe: per level ``t = 0..T`` the safe cells ``(n_t, 3)`` (the supervision's level sets).
        domain: per level the open-space level set's cells.
        disc: the cell discretisation.
        epsilon: ``P*`` of a domain cell outside the safe set, before normalisation.

    Returns per-level lists of length ``T`` (NaN where a level has no safe cell in its domain)
    and their means over levels: ``kl`` [nats], ``entropy_ratio``; ``collision_free_per_level``
    is the share of trajectories free up to each level, ``collision_free`` at the last one.
    """
    kls, ents = [], []
    for t in range(1, len(domain)):
        dom_flat, _ = disc.flat(domain[t])
        safe_flat, _ = disc.flat(safe[t]) if len(safe[t]) else (np.zeros(0, np.int64), None)
        in_safe = np.isin(dom_flat, safe_flat)
        if len(dom_flat) == 0 or not in_safe.any():
            kls.append(math.nan)
            ents.append(math.nan)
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
    free_per_level = _free_per_level(collides)
    return {
        "kl": _nanmean(kls),
        "kl_per_level": [round(v, 5) for v in kls],
        "collision_free": float(free_per_level[-1]) if free_per_level else math.nan,
        "collision_free_per_level": free_per_level,
        "entropy_ratio": _nanmean(ents),
        "entropy_per_level": [round(v, 5) for v in ents],
    }


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def _free_per_level(collides: np.ndarray) -> list[float]:
    """``(K, T)`` segment collisions -> the share of trajectories free up to each level."""
    hit_by = np.cumsum(collides, axis=1) > 0  # collided at or before step t
    return [round(float(v), 5) for v in 1.0 - hit_by.mean(axis=0)]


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
    local_map: LocalMap,
    supervision: Supervision,
    scene_key: str,
    config_name: str,
    samplers: dict[str, object],
    cfg: SamplerEvalConfig,
    seed: int,
    single_frame: bool,
) -> list[dict]:
    """Every metric of every sampler on one scene at one dynamics configuration (that of
    ``supervision``, whose safe level sets define ``S_t``); one row per sampler."""
    sup_cfg = supervision.config
    domain = open_space_level_sets(sup_cfg).cells
    disc = Discretisation.for_config(sup_cfg)
    rows = []
    rng_goals = np.random.default_rng([seed, 11])
    last = supervision.cells[-1]
    goals = disc.centre(last[rng_goals.integers(0, len(last), cfg.goals_per_map)]) if single_frame else None
    for name, sampler in samplers.items():
        # A sampler's stream depends on its name, not on which other samplers run beside it.
        rng = np.random.default_rng([seed, 23, zlib.crc32(name.encode())])
        t1 = time.perf_counter()
        poses = sample_poses(sampler, local_map, sup_cfg, cfg.samples, rng)
        strict = _free_per_level(rollout_collides(local_map, poses, "strict"))
        row = {
            "key": f"{scene_key}|{config_name}|{name}",
            "scene": scene_key,
            "config": config_name,
            "sampler": name,
            "samples": cfg.samples,
            **uniformity_metrics(poses, rollout_collides(local_map, poses, "paper"), supervision.cells, domain, disc, cfg.epsilon),
            "collision_free_strict": strict[-1],
            "collision_free_strict_per_level": strict,
            "safe_counts": supervision.counts,
            "sample_seconds": round(time.perf_counter() - t1, 3),
        }
        if single_frame:
            kmax = max(cfg.budgets)
            success = dict.fromkeys(cfg.budgets, 0)
            assert goals is not None  # drawn for single_frame
            for g in goals:
                p = sample_poses(sampler, local_map, sup_cfg, kmax, rng)
                ok = _reaches(p, rollout_collides(local_map, p, "paper"), g, cfg.goal_tolerance_m)
                for b in cfg.budgets:
                    success[b] += int(ok[:b].any())
            row["single_frame"] = {str(b): success[b] / len(goals) for b in cfg.budgets}
        rows.append(row)
    return rows


def eval_scene_for(source_env: Environment, env_index: int, pose_index: int, seed: int, spec: SceneSpec = SceneSpec(region="field"),
                   config: SupervisionConfig = NOMINAL, attempts: int = 50) -> tuple[LocalScene, Supervision]:
    """The evaluation scene ``pose_index`` of an environment and its supervision at ``config``:
    seeded, the pose redrawn until the scene is supervisable. The pose does not depend on the
    LiDAR of ``spec`` (the same rng draws it), so both LiDARs see the same places when both
    first draws are supervisable. Raises :class:`SupervisionRejected` after ``attempts``."""
    for attempt in range(attempts):
        rng = np.random.default_rng([seed, 5, env_index, pose_index, attempt])
        pose = sample_pose(source_env, rng, spec)
        scene = make_scene(source_env, pose, spec, rng)
        lm = scene_local_map(scene.occupancy, spec.local_map)
        try:
            return scene, supervise(config, lm.sdf, lm.geometry)
        except SupervisionRejected:
            continue
    raise SupervisionRejected(f"{source_env.name}: no supervisable pose in {attempts} attempts")


@dataclass(frozen=True)
class SceneItem:
    """One scene of a sampler experiment, every configuration and sampler on it (a work item).

    ``family`` / ``index`` / ``barn_dir``: the environment (:func:`family_environment`);
    ``pose``: which seeded pose; ``lidar``: a key of :data:`LIDARS`.
    """

    family: str
    index: int
    pose: int
    lidar: str
    configs: tuple[str, ...]
    samplers: tuple[str, ...]
    model: str | None
    model_digest: str | None
    eval_config: SamplerEvalConfig
    single_frame: bool
    barn_dir: str | None = None

    @property
    def scene_key(self) -> str:
        label = family_label(self.family, self.barn_dir)
        return f"{label}/{self.lidar}/{label}_{self.index:04d}/p{self.pose}"

    def row_keys(self) -> list[str]:
        return [f"{self.scene_key}|{c}|{s}" for c in self.configs for s in self.samplers if s != "cfu" or self.model]

    def expect(self, sampler: str) -> dict:
        """The settings a stored row of ``sampler`` must match to count as done."""
        return {"samples": self.eval_config.samples, **({"model": self.model_digest} if sampler == "cfu" else {})}


def scene_rows(item: SceneItem) -> list[dict]:
    """Evaluate one :class:`SceneItem`: a rejected row when no pose is supervisable."""
    t0 = time.perf_counter()
    env = family_environment(item.family, item.index, item.barn_dir)
    spec = SceneSpec(region="field", lidar=LIDARS[item.lidar])
    label = family_label(item.family, item.barn_dir)
    common = {"scene": item.scene_key, "family": label, "lidar": item.lidar, "env": env.name}
    try:
        scene, nominal = eval_scene_for(env, item.index, item.pose, EVAL_SEED, spec)
    except SupervisionRejected as exc:
        return [{"key": f"{item.scene_key}|rejected", **common, "rejected": str(exc)}]
    lm = scene_local_map(scene.occupancy, spec.local_map)
    rows: list[dict] = []
    for config_name in item.configs:
        config = SCALING_CONFIGS[config_name]
        try:
            sup = nominal if config == NOMINAL else supervise(config, lm.sdf, lm.geometry)
        except SupervisionRejected as exc:
            rows.append({"key": f"{item.scene_key}|{config_name}|rejected", **common, "config": config_name, "rejected": str(exc)})
            continue
        sampler_set = SamplerSet(config, item.model)
        samplers = {**_shared_samplers(config_name, item.model, item.samplers), **sampler_set.for_scene(item.samplers, sup.table, lm)}
        samplers = {s: samplers[s] for s in item.samplers if s in samplers}  # the requested order
        seed = EVAL_SEED + 97 * item.index + item.pose
        for row in evaluate_scene(lm, sup, item.scene_key, config_name, samplers, item.eval_config, seed, item.single_frame):
            row.update(common, pose=[round(float(v), 4) for v in scene.pose], supervision_seconds=round(sup.seconds.get("total", 0.0), 3))
            if row["sampler"] == "cfu":
                row["model"] = item.model_digest
            rows.append(row)
    for row in rows:
        row["item_seconds"] = round(time.perf_counter() - t0, 2)
    return rows


@lru_cache(maxsize=8)
def _shared_samplers(config_name: str, model: str | None, names: tuple[str, ...]) -> dict[str, object]:
    """The scene-independent samplers of a configuration, built once per process."""
    return SamplerSet(SCALING_CONFIGS[config_name], model).build(names)
