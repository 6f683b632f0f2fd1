#!/usr/bin/env python3
"""The run log's size and cost: a lockstep run of the shipped simulator (``config/sim.yaml``:
CFU-MPPI on the S-turn, every 1600-beam scan logged) written as MCAP (onboard.runlog), against
the JSON lines of the same records (the log of earlier versions, as ``cfu-onboard log-to-jsonl``
writes it). Prints bytes per simulated hour of each, and the time ``RunLog.write`` takes on the
control loop's thread per record kind (p50 / p99 / max, ms; this machine's interpreter).

    python benchmarks/bench_runlog.py [--time-limit 30] [--config config/sim.yaml] [--points 400] [--no-rollouts] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from common import machine  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=ROOT / "config" / "sim.yaml")
    p.add_argument("--time-limit", type=float, default=30.0, help="simulated seconds (the run also ends on arrival)")
    p.add_argument("--points", type=int, default=None, help="the simulated LiDAR's beams per revolution (default: the config's, 1600)")
    p.add_argument("--no-rollouts", action="store_true", help="log.rollouts: false (the sampled rollouts stay out of the file)")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = p.parse_args()

    import onboard.sim
    from onboard.config import load_config
    from onboard.runlog import LINK_NAME, RunLog, run_files, to_jsonl

    timings: dict[str, list[float]] = {}
    write = RunLog.write

    def timed(self, kind, **fields):
        t0 = time.perf_counter()
        write(self, kind, **fields)
        timings.setdefault(kind, []).append(1000.0 * (time.perf_counter() - t0))

    RunLog.write = timed  # type: ignore[method-assign]
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp)
        cfg = load_config(args.config)
        if args.points:
            cfg = replace(cfg, sim=replace(cfg.sim, lidar_points_per_rev=args.points))
        if args.no_rollouts:
            cfg = replace(cfg, log=replace(cfg.log, rollouts=False))
        res = onboard.sim.run_lockstep(cfg, run_dir, time_limit_s=args.time_limit)
        RunLog.write = write  # type: ignore[method-assign]
        parts = run_files(run_dir)
        mcap_bytes = sum(f.size for f in parts)
        jsonl = run_dir / "records.jsonl"
        records = sum(to_jsonl(f.path, jsonl.with_suffix(f".{i}.jsonl")) for i, f in enumerate(parts))
        jsonl_bytes = sum(p.stat().st_size for p in run_dir.glob("records.*.jsonl"))
        assert (run_dir / LINK_NAME).exists()
    hours = res.time_s / 3600.0
    out = {
        "machine": machine(), "points_per_rev": args.points or cfg.sim.lidar_points_per_rev, "rollouts": not args.no_rollouts, "simulated_s": round(res.time_s, 2), "outcome": res.summary.outcome, "records": records, "parts": len(parts),
        "mcap_bytes": mcap_bytes, "jsonl_bytes": jsonl_bytes,
        "mcap_mb_per_h": round(mcap_bytes / hours / 1e6, 1), "jsonl_mb_per_h": round(jsonl_bytes / hours / 1e6, 1),
        "write_ms": {k: {"n": len(v), "p50": round(float(np.percentile(v, 50)), 3), "p99": round(float(np.percentile(v, 99)), 3),
                         "max": round(max(v), 3)} for k, v in sorted(timings.items())},
    }
    print(f"{res.time_s:.1f} s simulated ({res.summary.outcome}), {records} records in {len(parts)} part(s)")
    print(f"MCAP  {mcap_bytes / 1e6:8.2f} MB  = {out['mcap_mb_per_h']:8.1f} MB per hour")
    print(f"JSONL {jsonl_bytes / 1e6:8.2f} MB  = {out['jsonl_mb_per_h']:8.1f} MB per hour (the same records, the former log)")
    for kind, t in out["write_ms"].items():
        print(f"RunLog.write {kind:8s} n {t['n']:5d}  p50 {t['p50']:7.3f} ms  p99 {t['p99']:7.3f} ms  max {t['max']:7.3f} ms")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
