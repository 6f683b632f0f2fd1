"""``cfu dataset``: the local-perception data set (paper Sec. "Local Perception Data Pipeline").

Per environment, sample collision-free poses (clearance >= 0.2 m, random yaw), perceive the
local map there (simulated LiDAR, or the oracle crop), and compute the CFU supervision; a pose
whose supervision is rejected is resampled. Environments are split 80/10/10 into
train/val/test (by environment, never by scene). Output: shards (:mod:`cfu.supervision.shards`),
``manifest.json``, ``scenes.csv`` and ``summary.png``. Re-running the same command resumes.

Sources: BARN-style maps generated here (default), the real BARN grids (``--barn-dir``), or
polygon maps (``--source polygon``).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import asdict
from functools import lru_cache
from pathlib import Path

import numpy as np

from .configuration import to_mapping
from .envs import Environment, barn_env_from_grid
from .errors import DatasetError
from .parallel import Parallel
from .perception import LidarSpec
from .progress import progress
from .scenes import SceneSpec, make_scene, sample_pose
from .supervision.config import SupervisionConfig
from .supervision.job import add_supervision_arguments, record_from_supervision, supervision_config_from_args
from .supervision.pipeline import SupervisionRejected, supervise
from .supervision.shards import SceneRecord, ShardWriter, completed_keys, load_records

__all__ = ["split_of", "load_split", "add_arguments", "run", "build_dataset"]

SPLITS = ("train", "val", "test")


def split_of(env_index: int, n_envs: int, seed: int, fractions=(0.8, 0.1, 0.1)) -> str:
    """The split of an environment: a seeded permutation cut 80/10/10."""
    order = np.random.default_rng([seed, 7]).permutation(n_envs)
    rank = int(np.flatnonzero(order == env_index)[0])
    n_train = int(round(fractions[0] * n_envs))
    n_val = int(round(fractions[1] * n_envs))
    return "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")


@lru_cache(maxsize=4)
def _environment(source: str, index: int, seed: int, barn_dir: str | None) -> Environment:
    from .envs_cli import environment

    if source == "barn-dir":
        assert barn_dir is not None, "source barn-dir needs barn_dir"
        return barn_env_from_grid(np.load(Path(barn_dir) / f"grid_{index}.npy"), f"barn_real_{index:03d}")
    return environment(source, index, seed)


def _scene_item(item: tuple) -> dict:
    """Supervise one (environment, pose) slot, resampling the pose until supervision succeeds."""
    source, env_index, pose_index, seed, barn_dir, config, spec, max_attempts, split = item
    env = _environment(source, env_index, seed, barn_dir)
    key = f"{env.name}/p{pose_index}"
    t0 = time.perf_counter()
    reasons = []
    for attempt in range(max_attempts):
        rng = np.random.default_rng([seed, 1, env_index, pose_index, attempt])
        pose = sample_pose(env, rng, spec)
        scene = make_scene(env, pose, spec, rng)
        try:
            sup = supervise(config, scene.sdf, scene.geometry)
        except SupervisionRejected as exc:
            reasons.append(str(exc))
            continue
        meta = {
            "env": env.name,
            "env_index": env_index,
            "pose_index": pose_index,
            "split": split,
            "pose": [round(float(v), 6) for v in pose],
            "attempts": attempt + 1,
            "scene_seconds": round(time.perf_counter() - t0, 4),
        }
        return {"record": record_from_supervision(key, scene.occupancy, sup, meta), "rejections": reasons}
    return {"key": key, "failed": reasons}


def build_dataset(
    out: Path,
    source: str = "barn",
    n_envs: int = 300,
    poses_per_env: int = 5,
    seed: int = 0,
    config: SupervisionConfig = SupervisionConfig(),
    spec: SceneSpec = SceneSpec(),
    barn_dir: Path | None = None,
    parallel: Parallel = Parallel(),
    scenes_per_shard: int = 50,
    max_attempts: int = 20,
) -> dict:
    """Build (or resume) a data set; returns the manifest. The scenes are made and supervised as
    ``parallel`` says (local processes, or Ray tasks)."""
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    settings = {
        "source": source,
        "n_envs": n_envs,
        "poses_per_env": poses_per_env,
        "seed": seed,
        "barn_dir": str(barn_dir) if barn_dir else None,
        "supervision": asdict(config),
        "scene": to_mapping(spec),
    }
    if manifest_path.exists():
        previous = json.loads(manifest_path.read_text())
        if previous.get("settings") != settings:
            raise DatasetError(f"{out} holds a data set built with other settings; use another --out")
    manifest_path.write_text(json.dumps({"settings": settings, "complete": False}, indent=1))
    done = completed_keys(out)
    items = []
    for e in range(n_envs):
        split = split_of(e, n_envs, seed)
        name = _environment(source, e, seed, str(barn_dir) if barn_dir else None).name
        for p in range(poses_per_env):
            if f"{name}/p{p}" not in done:
                items.append((source, e, p, seed, str(barn_dir) if barn_dir else None, config, spec, max_attempts, split))
    failed = []
    t0 = time.perf_counter()
    with ShardWriter(out, scenes_per_shard) as writer:
        for _item, res in progress(parallel.map(_scene_item, items), desc="dataset", total=len(items), disable=False):
            if "record" in res:
                writer.add(res["record"])
            else:
                failed.append(res)
    wall = time.perf_counter() - t0
    records = load_records(out)
    from .machine import git_commit

    manifest = {"settings": settings, "complete": not failed, "failed": failed, **git_commit(), **_summarise(records, out)}
    if items:
        manifest["last_run"] = {"scenes": len(items), "wall_s": round(wall, 1), "workers": parallel.n_workers, "backend": parallel.backend}
    manifest_path.write_text(json.dumps(manifest, indent=1))
    return manifest


def _summarise(records: list[SceneRecord], out: Path) -> dict:
    rows = []
    for r in records:
        m = r.meta
        rows.append(
            {
                "key": r.key,
                "split": m["split"],
                "attempts": m["attempts"],
                "scene_seconds": m["scene_seconds"],
                "supervision_seconds": m["seconds"]["total"],
                "policy_rows": len(r.policy_cells),
                "counts": " ".join(map(str, m["counts"])),
                "flow_ratio": " ".join(f"{v:.3f}" for v in m["flow_ratio"]),
                "peak_rss_mb": m["peak_rss_mb"],
            }
        )
    if rows:
        with open(out / "scenes.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    secs = np.array([r["supervision_seconds"] for r in rows]) if rows else np.zeros(0)
    scene_secs = np.array([r["scene_seconds"] for r in rows]) if rows else np.zeros(0)
    flows = np.array([r.meta["flow_ratio"] for r in records]) if records else np.zeros((0, 0))
    counts = np.array([r.meta["counts"] for r in records]) if records else np.zeros((0, 0))
    summary = {
        "scenes": len(records),
        "splits": {s: sum(1 for r in records if r.meta["split"] == s) for s in SPLITS},
        "policy_rows": int(sum(len(r.policy_cells) for r in records)),
        "supervision_seconds": _stats(secs),
        "scene_seconds": _stats(scene_secs),
        "flow_ratio_per_transition": {"mean": flows.mean(axis=0).round(4).tolist(), "min": flows.min(axis=0).round(4).tolist()} if len(flows) else {},
        "cells_per_level_mean": counts.mean(axis=0).round(1).tolist() if len(counts) else [],
        "peak_rss_mb_max": max((r.meta["peak_rss_mb"] for r in records), default=0.0),
    }
    if records:
        try:
            _plot_summary(secs, flows, counts, out / "summary.png")
        except ImportError:
            pass
    return summary


def _stats(a: np.ndarray) -> dict:
    if len(a) == 0:
        return {}
    return {"median": round(float(np.median(a)), 3), "p90": round(float(np.percentile(a, 90)), 3), "max": round(float(a.max()), 3), "mean": round(float(a.mean()), 3)}


def _plot_summary(secs: np.ndarray, flows: np.ndarray, counts: np.ndarray, path: Path) -> None:
    from .plotting import _plt

    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].hist(secs, bins=40)
    ax[0].set_xlabel("supervision time per scene [s]")
    ax[1].boxplot([flows[:, t] for t in range(flows.shape[1])])
    ax[1].set_xticks(range(1, flows.shape[1] + 1), [f"{t}->{t + 1}" for t in range(flows.shape[1])])
    ax[1].set_ylabel("flow ratio")
    ax[2].boxplot([counts[:, t] for t in range(counts.shape[1])])
    ax[2].set_xticks(range(1, counts.shape[1] + 1), [str(t) for t in range(counts.shape[1])])
    ax[2].set_yscale("log")
    ax[2].set_xlabel("level")
    ax[2].set_ylabel("safe cells")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def load_split(directory: str | Path, split: str | None) -> list[SceneRecord]:
    """Records of one split (``None`` = all)."""
    records = load_records(directory)
    if not records:
        raise FileNotFoundError(f"{directory}: no shards (build it with `cfu dataset --out {directory}`)")
    return [r for r in records if split is None or r.meta.get("split") == split]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="data set folder (re-run to resume)")
    p.add_argument("--source", choices=("barn", "polygon", "indoor"), default="barn", help="generated environments (default: barn)")
    p.add_argument("--barn-dir", type=Path, default=None, help="use the real BARN grids in this folder (grid_*.npy)")
    p.add_argument("--envs", type=int, default=300, help="environments (default: 300)")
    p.add_argument("--poses-per-env", type=int, default=5, help="scenes per environment (default: 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--perception", choices=("lidar", "oracle"), default="lidar")
    p.add_argument("--beams", type=int, default=720, help="simulated LiDAR beams (reference training set-up: 180)")
    p.add_argument("--lidar-range", type=float, default=4.0, help="simulated LiDAR range [m] (reference: 3)")
    Parallel.add_arguments(p)
    p.add_argument("--scenes-per-shard", type=int, default=50)
    add_supervision_arguments(p)


def run(args: argparse.Namespace) -> int:
    source = "barn-dir" if args.barn_dir else args.source
    if args.barn_dir and not (args.barn_dir / "grid_0.npy").exists():
        raise DatasetError(f"--barn-dir {args.barn_dir}: no grid_0.npy there")
    spec = SceneSpec(perception=args.perception, lidar=LidarSpec(n_beams=args.beams, max_range_m=args.lidar_range), region="field")
    manifest = build_dataset(
        args.out,
        source,
        args.envs,
        args.poses_per_env,
        args.seed,
        supervision_config_from_args(args),
        spec,
        args.barn_dir,
        Parallel.from_args(args),
        args.scenes_per_shard,
    )
    print(json.dumps({k: manifest[k] for k in ("scenes", "splits", "supervision_seconds", "scene_seconds", "complete")}, indent=1))
    return 0 if manifest["complete"] else 1
