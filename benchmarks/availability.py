#!/usr/bin/env python3
"""Availability under load: real-time runs of the simulated robot with the robot's latching (no
automatic re-arm; armed at start) while busy-loop processes compete for the cores, and nothing
injected. Every fault that latches in such a run stops a healthy robot until a person comes.

Each run drives the shipped `config/sim.yaml` (CFU-MPPI, K 2048, the S-turn) to its goal. It
prints one line per run (outcome, the faults that latched and when, the overload episodes and
the cycles they braked) and writes JSON and CSV.

    python benchmarks/availability.py --runs 25 --load 2 [--json out.json] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from common import machine  # noqa: E402


def _spin() -> None:
    while True:
        pass


def _one(cfg, run_dir: Path) -> dict:
    from onboard.sim import run_sim

    t0 = time.monotonic()
    res = asyncio.run(run_sim(cfg, run_dir))
    s = res.summary
    latched = {k.split(":", 1)[1]: v for k, v in s.faults.items() if k.startswith("fault:")}
    first = _first_fault(run_dir / "run.jsonl")
    return {"success": res.success, "outcome": s.outcome, "time_s": round(res.time_s, 2), "wall_s": round(time.monotonic() - t0, 2),
            "latched": latched, "first_fault": first, "deadline_misses": s.deadline_misses, "cycles": s.cycles,
            "deadman_trips": s.deadman_trips}


def _first_fault(path: Path) -> str:
    """The first cycle after the start-up arming that braked for a latched fault, as
    ``"t s: reason"`` ("" for none; t from the first cycle)."""
    if not path.exists():
        return ""
    t0, armed_once = None, False
    with path.open() as f:
        for line in f:
            rec = json.loads(line)
            if rec.get("type") != "cycle":
                continue
            t0 = rec["t"] if t0 is None else t0
            if armed_once and rec.get("armed") is False and rec.get("reason", "").startswith("not armed"):
                return f"{rec['t'] - t0:.2f} s: {rec['reason']}"
            armed_once = armed_once or rec.get("armed") is True
    return ""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=25, help="real-time runs (default %(default)s)")
    p.add_argument("--load", type=int, default=2, help="busy-loop processes beside the robot (default %(default)s)")
    p.add_argument("--config", type=Path, default=ROOT / "config" / "sim.yaml", help="the robot (default %(default)s)")
    p.add_argument("--time-limit", type=float, default=20.0, help="seconds per run (default %(default)s)")
    p.add_argument("--json", default=None, help="write the runs and the summary here")
    p.add_argument("--csv", default=None, help="one row per run")
    args = p.parse_args()

    from onboard.config import load_config

    cfg = load_config(args.config)
    cfg = replace(cfg, safety=replace(cfg.safety, auto_rearm=False, arm_on_start=True), sim=replace(cfg.sim, time_limit_s=args.time_limit),
                  log=replace(cfg.log, log_scans=False))
    procs = [mp.Process(target=_spin, daemon=True) for _ in range(args.load)]
    for pr in procs:
        pr.start()
    info = {**machine(), "busy_loops": args.load, "loadavg_start": os.getloadavg()}
    print(json.dumps(info))
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="cfu-avail-") as tmp:
            for i in range(args.runs):
                row = {"run": i, **_one(cfg, Path(tmp) / f"run{i}")}
                rows.append(row)
                print(f"[{i + 1}/{args.runs}] {row['outcome']:10s} {row['time_s']:5.1f} s  latched {row['latched'] or '-'}  "
                      f"first {row['first_fault'] or '-'}  misses {row['deadline_misses']}/{row['cycles']}  deadman {row['deadman_trips']}",
                      flush=True)
    finally:
        for pr in procs:
            pr.terminate()
    # (A run starts with `stale` latched until the first scan and pose: the start-up arming clears it.)
    stopped = sum(bool(r["first_fault"]) for r in rows)
    summary = {**info, "loadavg_end": os.getloadavg(), "runs": len(rows), "arrived": sum(r["success"] for r in rows),
               "stopped_by_a_latched_fault": stopped}
    print(json.dumps(summary))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows({**r, "latched": json.dumps(r["latched"])} for r in rows)


if __name__ == "__main__":
    main()
