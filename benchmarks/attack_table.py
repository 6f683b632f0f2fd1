#!/usr/bin/env python3
"""The fault-injection suite's figures as a table: each lockstep attack's detection time, when the car
stood still after the brake and how far it went from the fault to there (the attack set-up of
``tests/attack_helpers.py``: no map, a block 3 m ahead, ~1 m/s, the fault at 2 s).

    CFU_ATTACK_TABLE=attacks.jsonl python -m pytest -q tests/test_crosscheck_lidar.py tests/test_crosscheck_pose.py \\
        tests/test_stop_without_computer.py tests/test_rearm.py
    python benchmarks/attack_table.py attacks.jsonl
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=Path, help="the JSON lines the tests wrote (CFU_ATTACK_TABLE)")
    args = p.parse_args()
    rows = [json.loads(line) for line in args.file.read_text().splitlines() if line.strip()]
    print("| test | expected fault | brake reason | detected after [s] | stood still after [s] | m from the fault to the stop | collision |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        det = "-" if r["detect_s"] is None else f"{r['detect_s']:.2f}"
        stop_s = "-" if r.get("stop_s") is None else f"{r['stop_s']:.2f}"
        stop_m = "-" if r.get("fault_to_stop_m") is None else f"{r['fault_to_stop_m']:.2f}"
        test = r["test"].split("::", 1)[-1]
        print(f"| `{test}` | {r['fault']} | {r['reason'] or '-'} | {det} | {stop_s} | {stop_m} | {'yes' if r['collided'] else 'no'} |")


if __name__ == "__main__":
    main()
