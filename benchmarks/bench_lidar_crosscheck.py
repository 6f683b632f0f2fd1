#!/usr/bin/env python3
"""The LiDAR cross-check's detection times in real time, under CPU load: the simulated robot
(``cfu-onboard --sim``: the real runtime, the fake S2 on a pseudo-terminal read by the real driver,
Vicon over loopback UDP, the VESC on a virtual CAN bus) in the attack suite's set-up
(tests/attack_helpers.py: no map, goal 9 m ahead, a block in the way, 1 m/s), with each lying
LiDAR switched on ``--t-fault`` seconds after the first control cycle and ``--load`` busy-loop
processes competing for the cores. The safety layer latches as on the robot (no automatic re-arm,
which ``--sim`` otherwise has). Prints, per fault and run, the time from the fault's start to
the first braking cycle that names the expected fault (None: not caught before the time limit),
the distance driven after the fault and whether the car hit the block.

    python benchmarks/bench_lidar_crosscheck.py --load 4 --repeats 3 [--faults stuck,constant] [--json out.json]

The fault is applied in the fake S2's ranges provider, per revolution (as onboard.lockstep.Faults
does in simulated time): a revolution that starts after the fault's time carries it. A number, not
a test: the lockstep figures are in tests/test_crosscheck_lidar.py.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import multiprocessing
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "benchmarks"), str(ROOT / "tests")]
from attack_helpers import attack_config
from common import dump, machine

from onboard.sim import run_sim

#: name -> (the fault it must latch, f(ranges (N,), revolutions since the fault, the last clean ranges, rng) -> ranges)
FAULTS = {
    "stuck": ("lidar frozen", lambda r, k, last, rng: np.where(np.isfinite(last), last + rng.normal(0.0, 0.002, last.shape), last)),
    "frozen": ("lidar frozen", lambda r, k, last, rng: last),
    "constant": ("lidar walls lost", lambda r, k, last, rng: np.full_like(r, 7.9)),
    "dark": ("lidar dark sector", lambda r, k, last, rng: np.where(np.abs((np.arange(r.size) * 2 * np.pi / r.size + np.pi) % (2 * np.pi) - np.pi) <= np.pi / 2, np.inf, r)),
    "rotate": ("lidar motion mismatch", lambda r, k, last, rng: np.roll(r, round(k * 6.0 / 360.0 * r.size))),  # 6 deg a revolution
}


def _busy() -> None:  # pragma: no cover - a load process
    while True:
        pass


class _Injector:
    """Wraps the fake S2's ranges provider: clean until ``t_fault`` (monotonic), then the fault."""

    def __init__(self, base, fn):
        self.base, self.fn = base, fn
        self.t_fault = math.inf
        self.last = None
        self.k = 0
        self.rng = np.random.default_rng(0)

    def __call__(self) -> np.ndarray:
        r = np.asarray(self.base(), dtype=np.float64)
        if time.monotonic() < self.t_fault or self.last is None:
            self.last = r
            return r
        self.k += 1
        return self.fn(r, self.k, self.last, self.rng)


def run_one(name: str, t_fault_s: float, time_limit_s: float, run_dir: Path, mpc_budget: int) -> dict:
    expected, fn = FAULTS[name]
    cfg = attack_config(run_dir, budget=mpc_budget)
    marks: dict = {}
    injector: list[_Injector] = []

    def hooks(runtime, world):
        # the robot's latching, as the attack suite's configuration has it (run_sim arms automatically)
        runtime.core.safety.auto_rearm = False
        inj = _Injector(world["lidar"].ranges_provider, fn)
        world["lidar"].ranges_provider = inj
        injector.append(inj)
        plant = world["plant"]

        def on_cycle(rt, record):
            if "t0" not in marks:
                marks["t0"] = record["t"]
                inj.t_fault = record["t"] + t_fault_s
            if "fault_m" not in marks and record["t"] >= inj.t_fault:
                marks["fault_m"] = plant.distance_m
            if "detect" not in marks and record["t"] >= inj.t_fault and record.get("brake") and expected in record.get("reason", ""):
                marks["detect"] = record["t"] - inj.t_fault
        runtime.on_cycle = on_cycle
        marks["plant"], marks["check"] = plant, runtime.core.scan_motion_check

    res = asyncio.run(run_sim(cfg, run_dir, time_limit_s=t_fault_s + time_limit_s, hooks=hooks, world_process=False))  # injects into the fake S2
    plant, check = marks["plant"], marks["check"]
    return {"fault": name, "expected": expected, "detect_s": None if "detect" not in marks else round(marks["detect"], 3),
            "after_fault_m": round(plant.distance_m - marks.get("fault_m", plant.distance_m), 3), "collided": bool(plant.collided),
            "faults": {k: v for k, v in res.summary.faults.items() if k.startswith("fault:")},
            # the scans compared, those whose end the poses did not reach, those without the motion verdict
            "compared": None if check is None else check.checked, "uncovered": None if check is None else check.uncovered,
            "unsteady": None if check is None else check.unsteady}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--load", type=int, default=0, help="busy-loop processes running meanwhile (default 0)")
    p.add_argument("--repeats", type=int, default=1, help="runs per fault (default 1)")
    p.add_argument("--faults", default=",".join(FAULTS), help=f"comma-separated, of {', '.join(FAULTS)} (default all)")
    p.add_argument("--t-fault", type=float, default=2.0, help="seconds after the first cycle (default 2.0: at speed)")
    p.add_argument("--after", type=float, default=1.5, help="seconds run after the fault (default 1.5)")
    p.add_argument("--budget", type=int, default=512, help="plain MPPI's K, as the attack suite (default 512)")
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    names = [n.strip() for n in args.faults.split(",") if n.strip()]
    for n in names:
        if n not in FAULTS:
            p.error(f"unknown fault {n!r}; choose from {', '.join(FAULTS)}")
    procs = [multiprocessing.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for pr in procs:
        pr.start()
    rows = []
    try:
        time.sleep(0.5 if procs else 0.0)
        m = machine()
        print(f"cpu: {m['cpu']} ({m['cores']} cores); load avg {m['load_avg']}; busy loops {args.load}; thread env {m['thread_env']}")
        for name in names:
            for i in range(args.repeats):
                with tempfile.TemporaryDirectory(prefix="bench-lidar-") as tmp:
                    row = run_one(name, args.t_fault, args.after, Path(tmp), args.budget)
                row["threads"] = threading.active_count()
                row["os_threads"] = len(os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else None
                rows.append(row)
                print(f"{name:9s} run {i}: detect {row['detect_s']} s ({row['expected']}), after the fault {row['after_fault_m']} m, "
                      f"collided {row['collided']}, faults {row['faults']}, scans compared {row['compared']} "
                      f"(uncovered {row['uncovered']}, unsteady {row['unsteady']})", flush=True)
        m_end = machine()
    finally:
        for pr in procs:
            pr.terminate()
            pr.join(timeout=2.0)
    for name in names:
        d = [r["detect_s"] for r in rows if r["fault"] == name]
        ok = [x for x in d if x is not None]
        print(f"{name:9s}: detected {len(ok)}/{len(d)}, " + (f"{min(ok):.3f}-{max(ok):.3f} s" if ok else "never"))
    if args.json:
        dump({"machine": m, "machine_end": m_end, "load": args.load, "rows": rows}, args.json)
    print(f"load avg at the end {m_end['load_avg']}")


if __name__ == "__main__":
    main()
