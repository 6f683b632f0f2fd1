#!/usr/bin/env python3
"""Global planner time per plan on a large floor: a procedural indoor map of SIZE x SIZE m at
0.05 m (100 m: 2000 x 2000 cells), plans between far-apart free points.

    python benchmarks/bench_planner.py [--size 100] [--plans 5] [--hybrid-size 50] [--hybrid-tasks 8] [--json out.json]

Reported separately: building the planner for a map (inflation and the clearance cost, once per
map) and one plan (the minimum-cost path on that cost, smoothing and the route), which is what a
re-plan costs.

Then (``hybrid``) the Hybrid A* method on an office floor of HYBRID_SIZE x HYBRID_SIZE m at 0.05 m,
for tasks whose grid route is 40-60 m, starting along the grid route's heading: the first plan to
a goal (its cost-to-go field built, which later plans to that goal reuse), re-plans to the same
goal from poses every 2 m along the first 10 m of the route (the car driving on), a re-plan with a
new obstacle on the route (its cost-to-go rebuilt), the cost-to-go field alone, and the grid
method's plan for the same start and goal. Set --hybrid-size 0 to skip it, --size 0 to skip the
grid floor.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats  # noqa: E402

from cfu.envs import IndoorSettings, generate_indoor_env  # noqa: E402
from cfu.planning import GlobalPlanner, PlannerConfig, PlanningError, Route  # noqa: E402


def far_points(grid, rng: np.random.Generator, min_apart_m: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Two free points (clearance >= 0.5 m) at least ``min_apart_m`` apart [m, map frame]."""
    free = np.argwhere(grid.sdf >= 0.5)
    while True:
        a, b = free[rng.integers(len(free), size=2)]
        start, goal = (tuple(float(v) for v in grid.geometry.pixel_to_world(np.array(c[0]), np.array(c[1]))) for c in (a, b))
        if np.hypot(start[0] - goal[0], start[1] - goal[1]) >= min_apart_m:
            return start, goal


def pose_along(route: Route, distance_m: float) -> tuple[float, float, float]:
    """The route's pose ``(x, y, yaw)`` about ``distance_m`` from its start."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route.waypoints, axis=0).T))])
    i = min(int(np.searchsorted(s, distance_m)), len(s) - 1)
    return float(route.waypoints[i, 0]), float(route.waypoints[i, 1]), float(route.headings[i])


def bench_hybrid(size_m: float, tasks: int, seed: int) -> dict:
    """Hybrid A* on an office floor: first plans, re-plans, a re-plan around a new obstacle (ms)."""
    t0 = time.perf_counter()
    env = generate_indoor_env(np.random.default_rng(seed), IndoorSettings(min_size_m=size_m, max_size_m=size_m, max_room_m=12.0, tasks=0))
    grid = env.grid
    gen_s = time.perf_counter() - t0
    config = PlannerConfig(inflation_m=0.3)
    planner = GlobalPlanner(grid, config)
    rng = np.random.default_rng(seed)
    first, replans, blocked, heuristic, grid_ms, lengths, grid_lengths, expansions, failures = [], [], [], [], [], [], [], [], []
    while len(first) < tasks and len(failures) < 4 * tasks:
        start, goal = far_points(grid, rng, 0.5 * size_m)
        try:
            coarse = planner.plan(start, goal)  # a start without heading: the grid route
        except PlanningError:
            continue
        if not 40.0 <= coarse.length_m <= 60.0:
            continue
        ahead = coarse.waypoints[min(4, len(coarse) - 1)] - coarse.waypoints[0]
        pose = (start[0], start[1], float(np.arctan2(ahead[1], ahead[0])))
        t0 = time.perf_counter()
        try:
            route = planner.plan(pose, goal)
        except PlanningError as exc:
            failures.append("first plan: " + str(exc))
            continue
        first.append((time.perf_counter() - t0) * 1000.0)
        grid_ms.append(coarse.seconds * 1000.0)
        lengths.append(route.length_m)
        grid_lengths.append(coarse.length_m)
        expansions.append(route.cells_searched)
        for d in (2.0, 4.0, 6.0, 8.0, 10.0):
            t0 = time.perf_counter()
            try:
                planner.plan(pose_along(route, d), goal)
            except PlanningError as exc:
                failures.append("re-plan: " + str(exc))
                continue
            replans.append((time.perf_counter() - t0) * 1000.0)
        # A box of new obstacle points (what replan() passes on) on the route's most open point 4-12 m
        # ahead, so that a detour usually exists (in a corridor or a door it blocks the way).
        ahead = [pose_along(route, d) for d in np.arange(4.0, 12.0, 0.5)]
        cx, cy, _ = max(ahead, key=lambda q: float(grid.sdf_at(np.array([q[:2]]))[0]))
        box = np.stack(np.meshgrid(np.linspace(cx - 0.2, cx + 0.2, 5), np.linspace(cy - 0.2, cy + 0.2, 5)), axis=-1).reshape(-1, 2)
        t0 = time.perf_counter()
        try:
            planner.plan(pose_along(route, 1.0), goal, blocked_xy=box)
            blocked.append((time.perf_counter() - t0) * 1000.0)
        except PlanningError as exc:
            failures.append("new obstacle: " + str(exc))
        planner.hybrid.clear_cache()
        heuristic.append(planner.hybrid.heuristic(goal)[1] * 1000.0)
    summary = lambda v: stats(np.array(v)) if v else None  # noqa: E731
    return {
        "map": {"size_m": size_m, "cells": list(grid.occupied.shape), "resolution_m": grid.resolution_m, "generate_s": round(gen_s, 2)},
        "config": {k: getattr(config, k) for k in ("turn_radius_m", "inflation_m", "hybrid_cell_m", "hybrid_step_m", "heading_bins",
                                                   "steering_samples", "heuristic_cell_m", "heuristic_weight", "expansion_batch")},
        "first_plan_ms": summary(first), "replan_same_goal_ms": summary(replans), "replan_new_obstacle_ms": summary(blocked),
        "cost_to_go_field_ms": summary(heuristic), "grid_plan_ms": summary(grid_ms),
        "expansions_first_plan": [int(v) for v in expansions],
        "route_lengths_m": [round(v, 1) for v in lengths], "grid_route_lengths_m": [round(v, 1) for v in grid_lengths],
        "failures": failures,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=float, default=100.0, help="floor side [m]")
    p.add_argument("--plans", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hybrid-size", type=float, default=50.0, help="office floor side for the Hybrid A* runs [m] (0: skip)")
    p.add_argument("--hybrid-tasks", type=int, default=8)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    head = machine()
    print(f"machine: {head['cpu']}, {head['cores']} cores, load {head['load_avg']} (single-threaded planner)", flush=True)
    result = {"machine": head}
    if args.size > 0:
        result.update(bench_grid(args))
    if args.hybrid_size > 0:
        result["hybrid"] = bench_hybrid(args.hybrid_size, args.hybrid_tasks, args.seed)
        result["load_avg_after"] = machine()["load_avg"]
    dump(result, args.json)


def bench_grid(args: argparse.Namespace) -> dict:
    """The grid method on a SIZE x SIZE m floor: building the planner, one plan (ms)."""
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
    return {"map": {"size_m": args.size, "cells": list(grid.occupied.shape), "resolution_m": grid.resolution_m, "generate_s": round(gen_s, 2)},
            "planner_build_s": round(build_s, 3), "plan_ms": stats(np.array(times)), "route_lengths_m": [round(v, 1) for v in lengths]}


if __name__ == "__main__":
    main()
