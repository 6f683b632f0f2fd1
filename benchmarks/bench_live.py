#!/usr/bin/env python3
"""The live view's cost to the control loop, in real time: the simulated robot (``onboard.sim.run_sim``,
the real asyncio runtime against the protocol fakes, config/sim.yaml) to the S-turn's goal, under
three conditions, alternated ``--repeats`` times, each run in a fresh process:

    off      no live view
    idle     the live view serving, no viewer (the publisher converts nothing)
    viewer   a viewer subscribed to every channel, in another process (``python -m onboard.live_client``,
             as Foxglove would be), reading all the while; the run starts once it has subscribed

Prints, per run, the loop's cycle time (tick to command sent: latency p50/p99) and the plan's compute
time, deadline misses, the live view's counters (records offered and dropped, messages published), the
messages the viewer received, and the OS threads of the process (named: ``top -H``), with the CPU
model, core count and load average.

    PYTHONPATH=. nice python benchmarks/bench_live.py [--repeats 2] [--config config/sim.yaml] [--json out.json]
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
from collections import Counter
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from common import dump, machine

CONDITIONS = ("off", "idle", "viewer")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _os_threads() -> dict:
    names = Counter()
    for comm in Path("/proc/self/task").glob("*/comm"):
        try:
            names[comm.read_text().strip()] += 1
        except OSError:
            pass
    return dict(sorted(names.items()))


def run_once(config_path: str, condition: str, port: int, run_dir: str) -> dict:
    """One real-time run (in a fresh process): the loop's numbers, the live view's counters, the threads."""
    import asyncio

    from onboard.config import load_config
    from onboard.sim import run_sim

    config = load_config(config_path)
    if condition != "off":
        config = replace(config, live=replace(config.live, enabled=True, port=port, wait_for_viewer_s=60.0 if condition == "viewer" else 0.0))
    seen: dict = {}

    def hooks(runtime, world):
        seen["live"] = world.get("live")
        cycles = [0]

        def on_cycle(rt, record):
            cycles[0] += 1
            if cycles[0] == 30:  # mid-run: every thread is up
                seen["threads"] = _os_threads()

        runtime.on_cycle = on_cycle

    result = asyncio.run(run_sim(config, run_dir, hooks=hooks))
    s = result.summary
    live = seen.get("live")
    return {"condition": condition, "success": result.success, "cycles": s.cycles, "latency_ms_p50": round(s.latency_ms_p50, 2),
            "latency_ms_p99": round(s.latency_ms_p99, 2), "latency_ms_max": round(s.latency_ms_max, 2),
            "compute_ms_p50": round(s.compute_ms_p50, 2), "compute_ms_p99": round(s.compute_ms_p99, 2),
            "deadline_misses": s.deadline_misses, "held_ticks": s.held_ticks, "cpu_percent": round(s.cpu_percent, 1),
            "live": None if live is None else live.stats(), "threads": seen.get("threads")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=str(ROOT / "config" / "sim.yaml"))
    p.add_argument("--repeats", type=int, default=1, help="rounds of the three conditions (alternated)")
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=CONDITIONS)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args(argv)

    from cfu.machine import in_fresh_process

    head = {**machine(), "loadavg_start": [round(v, 2) for v in os.getloadavg()]}
    print(f"CPU: {head['cpu']}, {head['cores']} cores; load average {' '.join(map(str, head['loadavg_start']))}", flush=True)
    runs = []
    for rep in range(args.repeats):
        for condition in args.conditions:
            port = _free_port()
            viewer = None
            if condition == "viewer":
                viewer = subprocess.Popen([sys.executable, "-m", "onboard.live_client", f"ws://127.0.0.1:{port}", "--seconds", "300",
                                           "--connect-timeout", "120", "--json"], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                                          env={**os.environ, "PYTHONPATH": str(ROOT)})
            with tempfile.TemporaryDirectory(prefix="bench-live-") as d:
                row = in_fresh_process(run_once, args.config, condition, port, d)
            if viewer is not None:
                try:
                    out, _ = viewer.communicate(timeout=60)
                    got = json.loads(out.strip().splitlines()[-1])
                    row["viewer_messages"] = {t: v["messages"] for t, v in got["topics"].items()}
                    row["viewer_bytes"] = sum(v["bytes"] for v in got["topics"].values())
                except (subprocess.TimeoutExpired, ValueError, IndexError) as exc:
                    viewer.kill()
                    row["viewer_error"] = f"{type(exc).__name__}: {exc}"
            row["repeat"] = rep
            row["loadavg"] = [round(v, 2) for v in os.getloadavg()]
            runs.append(row)
            if "error" in row:
                print(f"{condition:7s} error: {row['error']}", flush=True)
                continue
            live = row.get("live") or {}
            print(f"{condition:7s} latency p50 {row['latency_ms_p50']:6.2f} / p99 {row['latency_ms_p99']:6.2f} ms, compute p50 "
                  f"{row['compute_ms_p50']:6.2f} / p99 {row['compute_ms_p99']:6.2f} ms, misses {row['deadline_misses']}, "
                  f"{row['cycles']} cycles, CPU {row['cpu_percent']}%, success {row['success']}; live: offered {live.get('offered', '-')}, "
                  f"dropped {live.get('dropped', '-')}, published {live.get('published', '-')}"
                  + (f"; viewer got {sum(row['viewer_messages'].values())} messages, {row['viewer_bytes'] / 1e6:.1f} MB"
                     if "viewer_messages" in row else "") + f"; load {row['loadavg'][0]}", flush=True)
            print(f"        OS threads: {row.get('threads')}", flush=True)
    dump({**head, "loadavg_end": [round(v, 2) for v in os.getloadavg()], "runs": runs}, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
