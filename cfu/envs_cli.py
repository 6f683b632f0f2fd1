"""``cfu envs``: generate and save seeded environments with PNG previews."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from .envs import (
    BarnSettings,
    Environment,
    IndoorSettings,
    OfficeSettings,
    PolygonSettings,
    barn_setting_for_world,
    generate_barn_env,
    generate_indoor_env,
    generate_office_env,
    generate_polygon_env,
    save_environment,
)
from .progress import progress


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kind", choices=("barn", "polygon", "indoor", "office"), default="barn",
                   help="generator (default: barn); office: corridors 1-2 m with dead ends, doors 0.8-1.0 m, "
                        "rooms 2-4 m, 16 routed tasks of 8-40 m")
    p.add_argument("-n", "--count", type=int, default=10, help="number of environments (default: 10)")
    p.add_argument("--seed", type=int, default=0, help="base seed; environment i uses seed + i (default: 0)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--fill", type=float, default=None, help="BARN fill fraction (default: the BARN data set's schedule)")
    p.add_argument("--smooth", type=int, default=None, help="BARN smoothing passes (default: the schedule)")
    p.add_argument("--no-preview", action="store_true", help="skip the PNG previews")
    p.add_argument("--format", choices=("npz", "ros"), default="npz", help="npz (grid, tasks, metadata) or ros (map_server yaml + pgm, and a .tasks file)")
    p.add_argument("--tasks", type=int, default=None,
                   help="indoor/office: tasks per map (default: indoor 8, office 16)")
    p.add_argument("--task-distance", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="indoor/office: route length of a task [m] (default: indoor 4 10, office 8 40)")
    p.add_argument("--size", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="indoor/office: floor side [m] (default: indoor 12 22, office 15 30)")
    p.add_argument("--max-detour", type=float, default=None,
                   help="indoor/office: a task's route at most this times the straight line "
                        "(default: indoor 1.6, office 3)")
    p.add_argument("--min-separation", type=float, default=None,
                   help="indoor/office: start and goal at least this far apart in a straight line [m]")


def environment(kind: str, index: int, seed: int, fill: float | None = None, smooth: int | None = None,
                indoor: IndoorSettings | None = None, office: OfficeSettings | None = None) -> Environment:
    """The ``index``-th environment of a seeded family (same inputs, same map)."""
    rng = np.random.default_rng([seed, index])
    name = f"{kind}_{index:04d}"
    if kind == "barn":
        settings = barn_setting_for_world(index % 300)
        if fill is not None or smooth is not None:
            settings = BarnSettings(fill if fill is not None else settings.fill_pct, smooth if smooth is not None else settings.smooth_iter)
        return generate_barn_env(rng, settings, name)
    if kind == "polygon":
        return generate_polygon_env(rng, PolygonSettings(), name)
    if kind == "indoor":
        return generate_indoor_env(rng, indoor or IndoorSettings(), name)
    if kind == "office":
        return generate_office_env(rng, office or OfficeSettings(), name)
    raise ValueError(f"unknown environment kind {kind!r}")


def save_preview(env: Environment, path: Path) -> None:
    from .plotting import plot_environment

    plot_environment(env, path)


def run(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    manifest = []
    t0 = time.perf_counter()
    from dataclasses import replace

    # The task and floor options mean the same for both floor generators (same field names).
    overrides = {}
    if args.tasks is not None:
        overrides["tasks"] = args.tasks
    if args.task_distance is not None:
        overrides["task_distance_m"] = tuple(args.task_distance)
    if args.size is not None:
        overrides.update(min_size_m=args.size[0], max_size_m=args.size[1])
    if args.max_detour is not None:
        overrides["task_max_detour"] = args.max_detour
    if args.min_separation is not None:
        overrides["task_min_separation_m"] = args.min_separation
    indoor = replace(IndoorSettings(), **overrides)
    office = replace(OfficeSettings(), **overrides) if args.kind == "office" else None
    for i in progress(range(args.count), desc=f"{args.kind} environments"):
        path = out / f"{args.kind}_{i:04d}.{'yaml' if args.format == 'ros' else 'npz'}"
        if path.exists():  # resumable: same seed, same file
            manifest.append({"index": i, "file": path.name})
            continue
        env = environment(args.kind, i, args.seed, args.fill, args.smooth, indoor, office)
        if args.format == "ros":
            from .map_files import save_ros_map, write_tasks

            save_ros_map(path, env.grid)
            write_tasks(path.with_suffix(".tasks"), env.tasks)
        else:
            save_environment(env, path)
        if not args.no_preview:
            save_preview(env, path.with_suffix(".png"))
        manifest.append({"index": i, "file": path.name, "tasks": [[*t.start, *t.goal] for t in env.tasks]})
    (out / "manifest.json").write_text(
        json.dumps({"kind": args.kind, "seed": args.seed, "count": args.count, "environments": manifest}, indent=1)
    )
    print(f"wrote {args.count} {args.kind} environments to {out} in {time.perf_counter() - t0:.1f} s")
    return 0
