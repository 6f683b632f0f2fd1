"""Benchmark: how far the car rolls in real time once the VESC hears nothing more, from ~1 m/s.

The real-time simulator (``onboard.sim.run_sim``: the runtime, the deadman thread, the pty LiDAR,
loopback Vicon, the fake ECU and the plant on the wall clock) with the robot configuration's ECU
settings (``config/robot.yaml``: the VESC's timeout and timeout brake current, the deadman and its
refresh; ``--before``: the firmware's defaults the issue measured, 0.25 s and 0 A, no refresh).
Once the car runs at >= 0.95 m/s, every frame the process sends is lost at the bus from then on
(a dead bus, and what the VESC sees of a SIGKILL: no frame ever again), or for ``--for-s`` (what
the VESC sees of a frozen process). The ECU, the plant and this process's own threads run on, so a
real freeze (the plant would freeze with it) is only emulated at the bus. Printed: the distance
from the first lost frame to the stop, and from the ECU's release (its timeout) to the stop.

Prints numbers; asserts nothing. ``--runs 3`` takes about a minute; the cores are shared.

    python benchmarks/bench_coast.py [--runs 3] [--for-s 0] [--before] [--busy 0]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_deadman import _busy, cpu_model

from drivers.can import FaultyBus
from onboard.config import load_config
from onboard.sim import run_sim


def config(before: bool):
    robot = load_config(ROOT / "config" / "robot.yaml")
    cfg = load_config(ROOT / "config" / "sim.yaml")
    act = robot.actuator.actuator
    safety = replace(cfg.safety, deadman_timeout_s=robot.safety.deadman_timeout_s, deadman_refresh_s=robot.safety.deadman_refresh_s)
    if before:
        act = replace(act, vesc=replace(act.vesc, timeout_s=0.25, timeout_brake_current_a=0.0))
        safety = replace(safety, deadman_refresh_s=0.0)
    mpc = replace(cfg.control.mpc, budget=1024, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, actuator=replace(cfg.actuator, actuator=act), safety=safety,
                   control=replace(cfg.control, controller="mppi", mpc=mpc),
                   sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), goal_xy_m=(3.0, 5.4),
                               ecu_timeout_s=act.vesc.timeout_s, time_limit_s=30.0))


def one_run(cfg, for_s: float) -> dict:
    out: dict = {}

    def hooks(runtime, world):
        plant, ecu = world["plant"], world["ecu"]
        bus = FaultyBus(runtime.actuator.bus)
        runtime.actuator.bus = bus

        def watch():
            while "stop" not in out:
                if "t0" not in out and plant.v >= 0.95 and time.monotonic() - out.setdefault("start", time.monotonic()) > 1.0:
                    out.update(t0=time.monotonic(), d0=plant.distance_m, v0=plant.v)
                    bus.fail_sends(count=None)
                    if for_s > 0:
                        threading.Timer(for_s, bus.heal).start()
                elif "t0" in out:
                    if "t_release" not in out and ecu.state.throttle_released:
                        out.update(t_release=time.monotonic(), d_release=plant.distance_m)
                    if abs(plant.v) < 1e-3:
                        out.update(stop=time.monotonic(), d_stop=plant.distance_m)
                        runtime.request_stop()
                time.sleep(0.001)

        threading.Thread(target=watch, name="bench-watch", daemon=True).start()

    asyncio.run(run_sim(cfg, tempfile.mkdtemp(prefix="bench-coast-"), hooks=hooks, world_process=False))  # reads the plant as it moves
    out.setdefault("stop", None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--for-s", type=float, default=0.0, help="frames lost this long, then sent again (0: for good)")
    ap.add_argument("--before", action="store_true", help="the firmware's defaults: 0.25 s timeout, 0 A, no refresh")
    ap.add_argument("--busy", type=int, default=0, help="busy-loop processes beside it")
    args = ap.parse_args()
    cfg = config(args.before)
    v = cfg.actuator.actuator.vesc
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"{args.busy} busy-loop processes")
    print(f"VESC timeout {v.timeout_s} s, timeout brake current {v.timeout_brake_current_a} A; deadman {cfg.safety.deadman_timeout_s} s, "
          f"refresh {cfg.safety.deadman_refresh_s} s; frames lost {'for good' if args.for_s <= 0 else f'for {args.for_s} s'}")
    busy = [mp.get_context("spawn").Process(target=_busy, args=(0,), daemon=True) for _ in range(args.busy)]
    for p in busy:
        p.start()
    try:
        for i in range(args.runs):
            r = one_run(cfg, args.for_s)
            if r.get("stop") is None or "t0" not in r:
                print(f"run {i + 1}: no measurement ({r})")
                continue
            print(f"run {i + 1}: v0 {r['v0']:.3f} m/s; ECU released {1000 * (r['t_release'] - r['t0']):.0f} ms after the first lost frame; "
                  f"stopped after {1000 * (r['stop'] - r['t0']):.0f} ms: {r['d_stop'] - r['d0']:.3f} m from the first lost frame, "
                  f"{r['d_stop'] - r['d_release']:.3f} m from the release")
    finally:
        for p in busy:
            p.kill()


if __name__ == "__main__":
    main()
