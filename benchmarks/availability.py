#!/usr/bin/env python3
"""Availability under load: real-time runs of the simulated robot with the robot's latching (no
automatic re-arm; armed at start) while busy-loop processes compete for the cores, and nothing
injected. Every fault that latches in such a run stops a healthy robot until a person comes.

Each run drives the shipped `config/sim.yaml` (CFU-MPPI, K 2048, the S-turn) to its goal, in a
process of its own. With ``--compare OTHER_CHECKOUT`` every run is repeated on that checkout's code
right after (paired, under the same load). It prints one line per run (outcome, the faults that
latched and when) and writes JSON and CSV.

    python benchmarks/availability.py --runs 25 --load 2 [--compare ../before] [--json out.json] [--csv out.csv]
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import multiprocessing as mp
import os
import subprocess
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


def _one(config: Path, time_limit_s: float, run_dir: Path) -> dict:
    """One real-time run with the robot's latching (the simulator would re-arm by itself)."""
    import onboard.sim
    from onboard.config import load_config

    cfg = load_config(config)
    cfg = replace(cfg, safety=replace(cfg.safety, auto_rearm=False, arm_on_start=True), sim=replace(cfg.sim, time_limit_s=time_limit_s),
                  log=replace(cfg.log, log_scans=False))
    onboard.sim.sim_config = lambda c: c  # keep the latching above: a person re-arms
    t0 = time.monotonic()
    res = asyncio.run(onboard.sim.run_sim(cfg, run_dir))
    s = res.summary
    latched = {k.split(":", 1)[1]: v for k, v in s.faults.items() if k.startswith("fault:")}
    first = _first_fault(run_dir)
    return {"success": res.success, "outcome": "collision" if res.collided else s.outcome, "time_s": round(res.time_s, 2), "wall_s": round(time.monotonic() - t0, 2),
            "latched": latched, "first_fault": first, "deadline_misses": s.deadline_misses, "cycles": s.cycles,
            "deadman_trips": s.deadman_trips}


def _first_fault(run_dir: Path) -> str:
    """The first cycle after the start-up arming that braked for a latched fault, as
    ``"t s: reason"`` ("" for none; t from the first cycle), from the run log in ``run_dir``."""
    from onboard.replay import read_log

    try:
        records = read_log(run_dir)
    except IsADirectoryError:  # a checkout from before the MCAP log (--compare): its read_log takes the file
        link = run_dir / "run.jsonl"
        records = read_log(link.resolve()) if link.exists() else []
    except FileNotFoundError:
        return ""
    t0, armed_once = None, False
    for rec in records:
        if rec.get("type") != "cycle":
            continue
        t0 = rec["t"] if t0 is None else t0
        if armed_once and rec.get("armed") is False and rec.get("reason", "").startswith("not armed"):
            return f"{rec['t'] - t0:.2f} s: {rec['reason']}"
        armed_once = armed_once or rec.get("armed") is True
    return ""


def _in_process(root: Path, config: Path, time_limit_s: float, run_dir: Path) -> dict:
    """:func:`_one` in a fresh interpreter on the code of ``root``."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, __file__, "--one", str(run_dir), "--config", str(config), "--time-limit", str(time_limit_s)],
                         capture_output=True, text=True, env=env, cwd=root)
    if out.returncode != 0:
        return {"success": False, "outcome": "error", "error": out.stderr[-2000:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=25, help="real-time runs (default %(default)s)")
    p.add_argument("--load", type=int, default=2, help="busy-loop processes beside the robot (default %(default)s)")
    p.add_argument("--config", type=Path, default=ROOT / "config" / "sim.yaml", help="the robot (default %(default)s)")
    p.add_argument("--time-limit", type=float, default=20.0, help="seconds per run (default %(default)s)")
    p.add_argument("--compare", type=Path, default=None, help="another checkout: each run again on its code, right after")
    p.add_argument("--json", default=None, help="write the runs and the summary here")
    p.add_argument("--csv", default=None, help="one row per run")
    p.add_argument("--keep", type=Path, default=None, help="keep every run's folder (run log, summary) under this one")
    p.add_argument("--one", type=Path, default=None, help=argparse.SUPPRESS)  # internal: one run into this folder, JSON on stdout
    args = p.parse_args()
    if args.one is not None:
        print(json.dumps(_one(args.config, args.time_limit, args.one)))
        return
    trees = {"this": ROOT, **({"compare": args.compare.resolve()} if args.compare else {})}
    procs = [mp.Process(target=_spin, daemon=True) for _ in range(args.load)]
    for pr in procs:
        pr.start()
    info = {**machine(), "busy_loops": args.load, "loadavg_start": os.getloadavg(), "trees": {k: str(v) for k, v in trees.items()}}
    print(json.dumps(info))
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="cfu-avail-") as scratch:
            tmp = args.keep or scratch
            for i in range(args.runs):
                for name, root in trees.items():
                    row = {"run": i, "code": name, **_in_process(root, args.config.resolve(), args.time_limit, Path(tmp) / f"{name}{i}")}
                    rows.append(row)
                    print(f"[{i + 1}/{args.runs}] {name:8s} {row['outcome']:10s} {row.get('time_s', 0):5.1f} s  first {row.get('first_fault') or '-'}  "
                          f"misses {row.get('deadline_misses')}/{row.get('cycles')}  deadman {row.get('deadman_trips')}", flush=True)
    finally:
        for pr in procs:
            pr.terminate()
    # (A run starts with `stale` latched until the first scan and pose: the start-up arming clears it.)
    summary = {**info, "loadavg_end": os.getloadavg(), "runs": args.runs}
    for name in trees:
        mine = [r for r in rows if r["code"] == name]
        summary[name] = {"arrived": sum(bool(r["success"]) for r in mine), "stopped_by_a_latched_fault": sum(bool(r.get("first_fault")) for r in mine),
                         "errors": sum(r["outcome"] == "error" for r in mine)}
    print(json.dumps(summary))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))
    if args.csv:
        keys = sorted({"latched"} | {k for r in rows for k in r})
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows({**r, "latched": json.dumps(r.get("latched", {}))} for r in rows)


if __name__ == "__main__":
    main()
