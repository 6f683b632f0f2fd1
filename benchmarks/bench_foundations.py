#!/usr/bin/env python3
"""Foundations: a 720-beam scan on a 0.05 m map plus the 121 x 121 local SDF; BARN map generation.

    python benchmarks/bench_foundations.py [--json out.json]
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats, timeit  # noqa: E402

from cfu.envs import BarnSettings, generate_barn_env, generate_barn_grid  # noqa: E402
from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    env = generate_barn_env(rng, BarnSettings(0.25, 3))
    grid = env.grid
    _ = grid.sdf
    spec, lidar = LocalMapSpec(), LidarSpec(720, 4.0)
    free = np.argwhere(grid.sdf > 0.3)
    poses = [np.r_[grid.geometry.pixel_to_world(*free[rng.integers(len(free))]), rng.uniform(-3, 3)] for _ in range(64)]
    i = {"k": 0}

    def frame():
        pose = poses[i["k"] % len(poses)]
        i["k"] += 1
        scan = simulate_scan(grid, pose, lidar)
        return local_map_from_scan(scan.ranges_m, scan.angles_rad, spec)

    def scan_only():
        pose = poses[i["k"] % len(poses)]
        i["k"] += 1
        return simulate_scan(grid, pose, lidar)

    sc = simulate_scan(grid, poses[0], lidar)

    def sdf_only():
        return local_map_from_scan(sc.ranges_m, sc.angles_rad, spec)

    gen_rng = np.random.default_rng(1)
    result = {
        "machine": machine(),
        "scan_720_plus_local_sdf": stats(timeit(frame, args.iters)),
        "scan_720_only": stats(timeit(scan_only, args.iters)),
        "local_map_from_scan_only": stats(timeit(sdf_only, args.iters)),
        "barn_grid_generation_fill0.25": stats(timeit(lambda: generate_barn_grid(gen_rng, BarnSettings(0.25, 3)), 200)),
        "barn_grid_generation_fill0.30": stats(timeit(lambda: generate_barn_grid(gen_rng, BarnSettings(0.30, 4)), 200)),
        "barn_env_generation_with_conversion": stats(timeit(lambda: generate_barn_env(gen_rng, BarnSettings(0.25, 3)), 100)),
        "targets": {"scan_plus_sdf_ms": 3.0, "barn_map_ms": 50.0},
    }
    dump(result, args.json)


if __name__ == "__main__":
    main()
