#!/usr/bin/env python3
"""Global planner time per plan on a large floor: a procedural indoor map of SIZE x SIZE m at
0.05 m (100 m: 2000 x 2000 cells), plans between far-apart free points.

    python benchmarks/bench_planner.py [--size 100] [--plans 5] [--json out.json]

Reported separately: building the planner for a map (inflation and the clearance cost, once per
map) and one plan (the minimum-cost path on that cost, smoothing and the route), which is what a
re-plan costs.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats  # noqa: E402

from cfu.envs import IndoorSettings, generate_indoor_env  # noqa: E402
from cfu.planning import GlobalPlanner, PlannerConfig, PlanningError  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=float, default=100.0, help="floor side [m]")
    p.add_argument("--plans", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    head = machine()
    print(f"machine: {head['cpu']}, {head['cores']} cores, load {head['load_avg']} (single-threaded planner)", flush=True)
    t0 = time.perf_counter()
    env = generate_indoor_env(np.random.default_rng(args.seed), IndoorSettings(min_size_m=args.size, max_size_m=args.size, max_room_m=12.0))
    grid = env.grid
    gen_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    planner = GlobalPlanner(grid, PlannerConfig(inflation_m=0.3))
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    free = np.argwhere(grid.sdf >= 0.5)
    times, lengths = [], []
    while len(times) < args.plans:
        a, b = free[rng.integers(len(free), size=2)]
        start, goal = (tuple(float(v) for v in grid.geometry.pixel_to_world(np.array(c[0]), np.array(c[1]))) for c in (a, b))
        if np.hypot(start[0] - goal[0], start[1] - goal[1]) < 0.6 * args.size:
            continue
        t0 = time.perf_counter()
        try:
            route = planner.plan(start, goal)
        except PlanningError:
            continue
        times.append((time.perf_counter() - t0) * 1000.0)
        lengths.append(route.length_m)
    dump({"machine": head, "map": {"size_m": args.size, "cells": list(grid.occupied.shape), "resolution_m": grid.resolution_m, "generate_s": round(gen_s, 2)},
          "planner_build_s": round(build_s, 3), "plan_ms": stats(np.array(times)), "route_lengths_m": [round(v, 1) for v in lengths]}, args.json)


if __name__ == "__main__":
    main()
