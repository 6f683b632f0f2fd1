"""The compiled kernels against their numpy references, interleaved in one process (ratios fair).

Per sample-step figures count ``K x T`` steps (T = 20 at the robot's 2.0 s / 0.1 s horizon; the
cost also scores the start state, which the count leaves out). Scenes: the robot's critics
(config/robot.yaml: goal distance, obstacle, terminal, dynamic obstacle) in open space (every
rollout scores all its states) and in the benchmark's BARN scene (cfu-bench-latency's; many
rollouts stop early at a collision) without and with 8 moving tracks near the robot, and the routed ones (config/sim_route.yaml: + path_align, path_angle every
4th state). Rollouts are the MPPI refinement's: Gaussian perturbations around a gentle nominal,
slew-limited as the robot plans. Times are CPU seconds of this process (``time.process_time``)
unless ``--wall``: on a shared machine they move less with the load.

    python benchmarks/bench_kernels.py [--k 2048] [--iters 100] [--threads 1,2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from cfu import jit
from cfu.controllers import ControllerConfig, make_controller, mppi_update_numpy, warm_up
from cfu.costs import CostConfig, FootprintTable, TrajectoryCost
from cfu.critics import CriticConfig
from cfu.dynamics import BicycleParams, limit_steer_rate, rollout
from cfu.envs import BarnSettings, generate_barn_env
from cfu.machine import describe
from cfu.moving import MovingObstacles
from cfu.perception import LidarSpec, local_map_from_scan, simulate_scan

F32 = np.float32
ROBOT = (CriticConfig("goal_distance", weight=1.0),
         CriticConfig("obstacle", weight=100.0, params={"threshold": 0.35, "penalty": 2000.0}),
         CriticConfig("terminal", weight=5.0),
         CriticConfig("dynamic_obstacle", weight=100.0, params={"margin_m": 0.5, "penalty": 2000.0}))
ROUTE = ROBOT + (CriticConfig("path_align", weight=5.0, params={"point_step": 4}),
                 CriticConfig("path_angle", weight=2.0, params={"point_step": 4}))


def _timed(fn, iters: int, wall: bool) -> float:
    clock = time.perf_counter if wall else time.process_time
    fn()
    samples = []
    for _ in range(iters):
        t0 = clock()
        fn()
        samples.append(clock() - t0)
    return float(np.median(samples))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=2048)
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--wall", action="store_true")
    args = ap.parse_args(argv)
    print(f"machine: {describe()}, load {os.getloadavg()}; {jit.describe()}")
    warm_up(ControllerConfig(kernel_threads=2))
    k, t = args.k, 20
    env = generate_barn_env(np.random.default_rng(0), BarnSettings(0.25, 3))
    scan = simulate_scan(env.grid, np.array([2.5, 0.3, 0.2]), LidarSpec(n_beams=1600, max_range_m=12.0))
    lm = local_map_from_scan(scan.ranges_m, scan.angles_rad)
    vehicle = BicycleParams(max_steer_rad=0.5236, min_speed_mps=0.5, max_speed_mps=2.5)
    rng = np.random.default_rng(1)
    nominal = np.stack([np.full(t, 0.3), 0.2 * np.sin(np.linspace(0, 3, t))], axis=-1).astype(F32)
    controls = (nominal + rng.normal(size=(k, t, 2)) * np.array([0.5, 0.1])).astype(F32)
    limit_steer_rate(controls[..., 1], 0.0, 0.4)
    state0 = np.array([0, 0, 0, 1.0], F32)
    table = FootprintTable(lm.costmap, lm.geometry, CostConfig().footprint)
    goal = np.array([3.5, 0.8], F32)
    tracks = np.array([[1.0 + 0.3 * m, (-1.0) ** m * (0.6 + 0.2 * m)] for m in range(8)], F32)
    walk = np.array([-0.5, 0.2], F32) * np.arange(t + 1, dtype=F32)[:, None] * F32(0.1)
    moving = MovingObstacles(tracks[:, None, :] + walk[None], np.full((8, t + 1), 0.35, F32), 0.1)
    path = np.array([[0, 0], [1.5, 0.4], [3.0, 0.7], [4.5, 0.9]], F32)
    steps = k * t
    rows = []

    def both(label: str, compiled, reference) -> None:
        prev = jit.set_enabled(True)
        c = _timed(compiled, args.iters, args.wall)
        jit.set_enabled(False)
        r = _timed(reference, args.iters, args.wall)
        jit.set_enabled(prev)
        rows.append((label, c, r))

    both("rollout", lambda: rollout(state0, controls, 0.1, vehicle, clamped=True),
         lambda: rollout(state0, controls, 0.1, vehicle, clamped=True))
    states = rollout(state0, controls, 0.1, vehicle, clamped=True)
    free = FootprintTable(np.zeros_like(lm.costmap), lm.geometry, CostConfig().footprint)
    scenes = {"robot critics, open space (no early exit)": (ROBOT, {"table": free}),
              "robot critics, no tracks": (ROBOT, {}), "robot critics, 8 tracks": (ROBOT, {"moving": moving}),
              "route critics, 8 tracks": (ROUTE, {"moving": moving, "path_xy": path}),
              "route critics, 8 tracks, open space (no early exit)": (ROUTE, {"moving": moving, "path_xy": path, "table": free})}
    for label, (critics, kw) in scenes.items():
        cfg = CostConfig(critics=critics, goal_tolerance_m=0.3)
        ctrl = make_controller("mppi", ControllerConfig(cost=cfg, prefetch_noise=False), seed=0)
        kw = dict(kw)
        cost = TrajectoryCost(cfg, kw.pop("table", table), goal, critics=ctrl.critics, **kw)
        both(f"cost: {label}", lambda c=cost: c(states), lambda c=cost: c(states))
        for n in [int(x) for x in args.threads.split(",") if int(x) > 1]:
            cost.threads = n
            jit.set_enabled(True)
            rows.append((f"cost: {label}, {n} threads", _timed(lambda c=cost: c(states), args.iters, args.wall), float("nan")))
            cost.threads = 1
        both(f"rollout + cost: {label}", lambda c=cost: c(rollout(state0, controls, 0.1, vehicle, clamped=True)),
             lambda c=cost: c(rollout(state0, controls, 0.1, vehicle, clamped=True)))
    costs = rng.uniform(0, 50, k).astype(F32)
    noise = (controls - nominal).astype(F32)
    from cfu.kernels.mppi import mppi_update

    both("mppi update", lambda: mppi_update(costs, 0.5, noise, nominal, vehicle.max_accel_mps2, vehicle.max_steer_rad),
         lambda: mppi_update_numpy(costs, 0.5, noise, nominal, vehicle))
    clock = "wall" if args.wall else "CPU"
    print(f"\nK = {k}, T = {t} ({steps} sample-steps); median of {args.iters}, {clock} time\n")
    print("| part | compiled ms | ns / sample-step | numpy ms | ns / sample-step | speed-up |")
    print("|---|---|---|---|---|---|")
    for label, c, r in rows:
        print(f"| {label} | {c * 1e3:.3f} | {c / steps * 1e9:.1f} | {r * 1e3:.3f} | {r / steps * 1e9:.1f} | {r / c:.1f}x |")
    print(f"\nload at the end {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
