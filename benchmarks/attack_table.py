#!/usr/bin/env python3
"""The fault-injection suite's figures as a table: each lockstep attack's detection time and the
distance the car travelled after the fault and after the brake (the attack set-up of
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
    print("| test | expected fault | brake reason | detected after [s] | m after the fault | m after the brake | collision |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        det = "-" if r["detect_s"] is None else f"{r['detect_s']:.2f}"
        brake = "-" if r["after_brake_m"] is None else f"{r['after_brake_m']:.2f}"
        test = r["test"].split("::", 1)[-1]
        print(f"| `{test}` | {r['fault']} | {r['reason'] or '-'} | {det} | {r['after_fault_m']:.2f} | {brake} | {'yes' if r['collided'] else 'no'} |")


if __name__ == "__main__":
    main()
