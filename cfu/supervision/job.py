"""``cfu supervise``: supervision for a set of local scenes, in parallel, resumable, into shards.

Scenes come from ``.npz`` files holding ``occupancy`` (one ``H x W`` local map or a stack
``S x H x W``, robot at the centre facing +x) and optionally ``resolution_m``. With
``--open-space`` the command computes (or reuses) the cached open-space C-Uniform table instead.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from ..configuration import from_mapping, load_yaml
from ..errors import DatasetError
from ..grid import GridGeometry, signed_distance
from ..parallel import Parallel
from ..progress import progress
from .config import SupervisionConfig
from .pipeline import Supervision, SupervisionRejected, open_space_table, peak_rss_mb, supervise
from .shards import SceneRecord, ShardWriter, completed_keys

__all__ = ["add_supervision_arguments", "supervision_config_from_args", "record_from_supervision", "add_arguments", "run"]

_FLAGS = {
    "speed_mps": "--speed",
    "dt_s": "--dt",
    "steps": "--steps",
    "n_actions": "--actions",
    "inflation_m": "--inflation",
    "reps_per_cell": "--reps-per-cell",
    "rep_subdivisions": "--rep-subdivisions",
    "flow": "--flow",
    "check_edges": "--edge-checks",
}


def add_supervision_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("supervision (defaults: the CFU training settings)")
    g.add_argument("--supervision-config", type=Path, help="YAML file of SupervisionConfig fields")
    g.add_argument("--speed", type=float, help="fixed speed [m/s] (2.5)")
    g.add_argument("--dt", type=float, help="time step [s] (0.2)")
    g.add_argument("--steps", type=int, help="levels (6)")
    g.add_argument("--actions", type=int, help="steering bins in +-30 deg (31)")
    g.add_argument("--inflation", type=float, help="collision when sdf <= this [m] (0)")
    g.add_argument("--reps-per-cell", type=int, help="continuous representatives kept per cell (16)")
    g.add_argument("--rep-subdivisions", type=int, help="sub-cell grid for representatives (4)")
    g.add_argument("--flow", choices=("spread", "max"), help="policy from the maximally spread max flow (spread, default) or any max flow (max, the reference's)")
    g.add_argument("--edge-checks", action=argparse.BooleanOptionalAction, default=None,
                   help="collision-check graph arcs along the swept segment (default on; --no-edge-checks: states only, as the reference)")


def supervision_config_from_args(args: argparse.Namespace) -> SupervisionConfig:
    base = load_yaml(args.supervision_config, SupervisionConfig) if args.supervision_config else SupervisionConfig()
    overrides = {name: getattr(args, flag[2:].replace("-", "_")) for name, flag in _FLAGS.items()}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return from_mapping(SupervisionConfig, {**asdict(base), **overrides})


def record_from_supervision(key: str, occupancy: np.ndarray, sup: Supervision, meta: dict) -> SceneRecord:
    safe_level = np.concatenate([np.full(len(c), t, np.int8) for t, c in enumerate(sup.cells)])
    return SceneRecord(
        key,
        occupancy,
        sup.table.cells.astype(np.int16),
        sup.table.level.astype(np.int8),
        sup.table.probs.astype(np.float16),
        np.concatenate(sup.cells).astype(np.int16),
        safe_level,
        {
            **meta,
            "counts": sup.counts,
            "counts_unpruned": sup.counts_unpruned,
            "flow_ratio": [round(r, 6) for r in sup.flow_ratio],
            "seconds": {k: round(v, 4) for k, v in sup.seconds.items()},
            "peak_rss_mb": round(peak_rss_mb(), 1),
        },
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenes", nargs="*", type=Path, help=".npz files with 'occupancy' (H x W or S x H x W)")
    p.add_argument("--open-space", action="store_true", help="compute/cache the open-space C-Uniform table")
    p.add_argument("--out", type=Path, help="output folder for shards (required with scenes)")
    p.add_argument("--resolution", type=float, default=0.05, help="local map resolution if the file has none [m]")
    Parallel.add_arguments(p)
    p.add_argument("--scenes-per-shard", type=int, default=50)
    p.add_argument("--cache-dir", type=Path, default=None, help="where the open-space table is cached")
    add_supervision_arguments(p)


def _supervise_item(item: tuple) -> dict:
    key, occupancy, resolution, config = item
    geom = GridGeometry.centred(occupancy.shape[0], resolution)
    try:
        sup = supervise(config, signed_distance(occupancy, resolution), geom)
    except SupervisionRejected as exc:
        return {"key": key, "rejected": str(exc)}
    return {"key": key, "record": record_from_supervision(key, occupancy, sup, {})}


def _scenes(paths: list[Path], default_res: float):
    for path in paths:
        with np.load(path, allow_pickle=False) as z:
            if "occupancy" not in z.files:
                raise DatasetError(f"{path}: no 'occupancy' array")
            occ = z["occupancy"].astype(bool)
            res = float(z["resolution_m"]) if "resolution_m" in z.files else default_res
        if occ.ndim == 2:
            occ = occ[None]
        for i, o in enumerate(occ):
            yield f"{path.stem}/{i:05d}", o, res


def run(args: argparse.Namespace) -> int:
    config = supervision_config_from_args(args)
    if args.open_space:
        t0 = time.perf_counter()
        table = open_space_table(config, args.cache_dir)
        print(json.dumps({"dynamics_key": config.dynamics_key(), "rows": len(table), "seconds": round(time.perf_counter() - t0, 2)}))
        return 0
    if not args.scenes or args.out is None:
        raise DatasetError("cfu supervise: give scene files and --out (or --open-space)")
    done = completed_keys(args.out)
    items = [(k, o, r, config) for k, o, r in _scenes(args.scenes, args.resolution) if k not in done]
    rejected = []
    (args.out / "supervision_config.json").parent.mkdir(parents=True, exist_ok=True)
    (args.out / "supervision_config.json").write_text(json.dumps({f.name: getattr(config, f.name) for f in fields(config)}, indent=1))
    with ShardWriter(args.out, args.scenes_per_shard) as writer:
        results = Parallel.from_args(args).map(_supervise_item, items)
        for _item, result in progress(results, desc="supervise", total=len(items)):
            if "record" in result:
                writer.add(result["record"])
            else:
                rejected.append(result)
    (args.out / "rejected.json").write_text(json.dumps(rejected, indent=1))
    print(f"{len(items) - len(rejected)} scenes supervised, {len(rejected)} rejected, {len(done)} already done -> {args.out}")
    return 0
