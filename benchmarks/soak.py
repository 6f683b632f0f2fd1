#!/usr/bin/env python3
"""A long simulated run of the real runtime (default 10 minutes): cycles, deadline misses,
latency p50/p99 and CPU use. The robot drives to the goal, and each time it arrives a new goal
is drawn in the free space of the world, so the loop stays busy the whole time.

    python benchmarks/soak.py [--minutes 10] [--config config/sim.yaml] [--json out.json]
"""

import argparse
import asyncio
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine  # noqa: E402

from cfu.maps import load_map  # noqa: E402
from onboard.config import load_config  # noqa: E402
from onboard.sim import run_sim  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--config", type=Path, default=Path("config/sim.yaml"))
    p.add_argument("--run-dir", type=Path, default=Path("runs/soak"))
    p.add_argument("--json", default=None)
    args = p.parse_args()
    cfg = load_config(args.config)
    grid, _ = load_map(cfg.sim.world)
    free = np.argwhere(grid.sdf > 0.6)
    rng = np.random.default_rng(0)
    goals = [tuple(grid.geometry.pixel_to_world(*free[rng.integers(len(free))]).tolist()) for _ in range(1000)]
    cfg = replace(cfg, safety=replace(cfg.safety, brake_on_arrival=False), sim=replace(cfg.sim, time_limit_s=60 * args.minutes), log=replace(cfg.log, log_scans=False))

    counts = {"goals_reached": 0, "collisions": 0}

    def hooks(runtime, world):
        i = {"n": 0}
        plant = world["plant"]

        def on_cycle(rt, record):
            if rt.arrived:  # next goal
                counts["goals_reached"] += 1
                i["n"] += 1
                rt.goal_xy = goals[i["n"] % len(goals)]
                rt.arrived = False
            if plant.collided:  # the soak measures the runtime: put the robot back and go on
                counts["collisions"] += 1
                x, y = goals[(i["n"] + 500) % len(goals)]
                with plant._lock:
                    plant.x, plant.y, plant.v, plant.collided = x, y, 0.0, False
                i["n"] += 1
                rt.goal_xy = goals[i["n"] % len(goals)]

        runtime.on_cycle = on_cycle  # replaces the simulator's stop-on-collision
        runtime.goal_xy = goals[0]

    t0 = time.monotonic()
    result = asyncio.run(run_sim(cfg, args.run_dir, goal_xy=goals[0], hooks=hooks, world_process=False))  # moves the plant
    s = result.summary
    out = {
        "machine": machine(),
        "minutes": round((time.monotonic() - t0) / 60, 2),
        "cycles": s.cycles,
        "deadline_misses": s.deadline_misses,
        "deadline_miss_pct": round(100.0 * s.deadline_misses / max(s.cycles, 1), 4),
        "skipped_ticks": s.skipped_ticks,
        "latency_ms_p50": round(s.latency_ms_p50, 3),
        "latency_ms_p99": round(s.latency_ms_p99, 3),
        "latency_ms_max": round(s.latency_ms_max, 3),
        "cpu_percent_of_one_core": round(s.cpu_percent, 1),
        **counts,
        "brakes": s.brakes,
        "faults": s.faults,
        "outcome": s.outcome,
        "note": "CPU is the whole process: runtime + LiDAR driver + plant + fakes + ray casting",
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text)


if __name__ == "__main__":
    main()
