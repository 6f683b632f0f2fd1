"""Benchmark: when the deadman fires in real time at load, and the longest gap between its frames.

The robot configuration's deadman (``config/robot.yaml``: ``safety.deadman_timeout_s``,
``safety.deadman_refresh_s``) runs its real thread on the monotonic clock and sends through the real
VESC actuator onto python-can's virtual bus; a "loop" thread feeds it at 10 Hz with a command for
``--feed-s``, then falls silent for ``--silence-s`` (a hung loop), ``--trials`` times. Beside it:
``--busy`` busy-loop processes (the load) and a neighbour thread in this process (``--neighbour``: the
real plan back to back, default; a pure-Python busy loop, the interpreter lock's worst case; none). Printed, per trial and in total:

* the deadman's firing time: the loop's silence when it braked (the bar: its timeout plus little);
* the longest gap between two throttle frames on the bus (the loop's, the refreshes, the brakes),
  stamped by the bus when sent: the VESC's own timeout fires only after a gap that long, so
  ``margin = vesc.timeout_s - longest gap`` is what is left before the VESC would act on its own
  (the configuration refuses less than ``onboard.config.DEADMAN_MARGIN_S`` by design).

Prints numbers; asserts nothing. Keep it short: the cores are shared.

    python benchmarks/bench_deadman.py [--busy 4] [--trials 5] [--feed-s 1.0] [--silence-s 0.4]
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import platform
import sys
import threading
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.can import make_actuator
from drivers.can.vesc import (
    VescCommand,
    split_arbitration_id,
)
from onboard.config import DEADMAN_MARGIN_S, load_config
from onboard.safety import Deadman

THROTTLE = {VescCommand.SET_RPM, VescCommand.SET_CURRENT, VescCommand.SET_CURRENT_BRAKE, VescCommand.SET_DUTY}


def _busy(nice: int) -> None:
    if nice:
        os.nice(nice)
    while True:
        pass


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "robot.yaml"))
    ap.add_argument("--busy", type=int, default=4, help="busy-loop processes beside it")
    ap.add_argument("--load-nice", type=int, default=0, help="the busy loops this much nicer than the deadman's process "
                    "(5: the unit's Nice=-5 against ordinary load)")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--feed-s", type=float, default=1.0)
    ap.add_argument("--silence-s", type=float, default=0.4)
    ap.add_argument("--neighbour", choices=("plan", "plan-process", "python", "none"), default="plan",
                    help="a thread beside the deadman in this process: the real plan (config/sim.yaml's controller, "
                         "back to back), the same plan in a planner process (control.plan_process: the thread only waits), "
                         "a pure-Python busy loop (the interpreter lock's worst case), or none")
    ap.add_argument("--switch-interval-ms", type=float, default=None, help="sys.setswitchinterval (default: Python's 5 ms)")
    ap.add_argument("--no-realtime", action="store_true", help="the deadman thread without SCHED_FIFO (Deadman.RT_PRIORITY 0)")
    args = ap.parse_args()

    cfg = load_config(args.config)
    if args.no_realtime:
        Deadman.RT_PRIORITY = 0
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1000.0)
    act_cfg = cfg.actuator.actuator
    vesc_timeout = act_cfg.vesc.timeout_s
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"Python {platform.python_version()} (switch interval {1000 * sys.getswitchinterval():g} ms); deadman {cfg.safety.deadman_timeout_s} s, refresh {cfg.safety.deadman_refresh_s} s; "
          f"VESC timeout {vesc_timeout} s; margin required {DEADMAN_MARGIN_S} s")
    ctx = mp.get_context("spawn")
    busy = [ctx.Process(target=_busy, args=(args.load_nice,), daemon=True) for _ in range(args.busy)]
    for p in busy:
        p.start()
    stop_gil = threading.Event()
    if args.neighbour == "python":
        def neighbour():
            x = 0
            while not stop_gil.is_set():
                x += 1
    elif args.neighbour in ("plan", "plan-process"):
        from dataclasses import replace

        from onboard.core import ControlCore
        from onboard.planproc import start_planner

        sim_cfg = load_config(ROOT / "config" / "sim.yaml")
        sim_cfg = replace(sim_cfg, control=replace(sim_cfg.control, plan_process=args.neighbour == "plan-process"))
        planner, _ = start_planner(sim_cfg)
        core = ControlCore(sim_cfg, None, None, planner=planner)
        inputs = core.warm_up_inputs(0.0)
        core.compute(inputs)

        def neighbour():
            while not stop_gil.is_set():
                core.compute(inputs)
    if args.neighbour != "none":
        threading.Thread(target=neighbour, name="neighbour", daemon=True).start()
    print(f"load: {args.busy} busy-loop processes (nice +{args.load_nice} relative); beside the deadman: {args.neighbour}; "
          f"threads in this process: {threading.active_count()}")

    channel = f"bench-deadman-{os.getpid()}"
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    actuator = make_actuator(act_cfg, tx)
    deadman = Deadman.for_config(cfg.safety, actuator.brake, actuator.resend)
    frames: list[float] = []
    done = threading.Event()

    def listen():
        while not done.is_set():
            msg = rx.recv(timeout=0.05)
            if msg is not None and msg.is_extended_id and split_arbitration_id(msg.arbitration_id)[1] in THROTTLE:
                frames.append(msg.timestamp)

    listener = threading.Thread(target=listen, name="listener", daemon=True)
    listener.start()
    time.sleep(0.5)  # the load settles
    deadman.start()
    fired, gaps = [], []
    try:
        for trial in range(args.trials):
            n0 = len(frames)
            t_feed_end = time.monotonic() + args.feed_s
            next_t = time.monotonic()
            while next_t < t_feed_end:
                actuator.command(0.0, speed_mps=1.0)
                deadman.feed()
                next_t += 0.1
                time.sleep(max(0.0, next_t - time.monotonic()))
            trips = deadman.trips
            time.sleep(args.silence_s)
            silence = deadman.trip_silence_s[trips:]
            ts = frames[n0:]
            g = max((b - a for a, b in itertools.pairwise(ts)), default=float("nan"))
            fired += silence
            gaps.append(g)
            print(f"trial {trial + 1}: deadman fired at {1000 * silence[0]:.1f} ms of silence" if silence else f"trial {trial + 1}: no trip",
                  f"(timeout {1000 * cfg.safety.deadman_timeout_s:.0f} ms); longest gap between throttle frames {1000 * g:.1f} ms;"
                  f" margin to the VESC's timeout {1000 * (vesc_timeout - g):.1f} ms")
            deadman.feed()
    finally:
        deadman.stop()
        done.set()
        stop_gil.set()
        for p in busy:
            p.kill()
        listener.join(1.0)
        actuator.close()
        tx.shutdown()
        rx.shutdown()
    late = [1000 * (s - cfg.safety.deadman_timeout_s) for s in fired]
    print(f"deadman: {len(fired)} trips, fired {min(late):.1f}-{max(late):.1f} ms after its {1000 * cfg.safety.deadman_timeout_s:.0f} ms timeout"
          if fired else "deadman: no trips")
    worst = max(gaps)
    print(f"longest gap between throttle frames: {1000 * worst:.1f} ms -> margin {1000 * (vesc_timeout - worst):.1f} ms before the VESC's "
          f"{1000 * vesc_timeout:.0f} ms timeout (required {1000 * DEADMAN_MARGIN_S:.0f} ms); refreshes {deadman.refreshes}, "
          f"brakes {deadman.calls}")
    print(f"deadman thread SCHED_FIFO: {deadman.realtime}")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
