#!/usr/bin/env python3
"""Pair two navigation runs episode by episode: the same tasks and seeds under two settings (e.g.
``--arrival robot`` with and without ``--no-recovery``), outcomes of each, and the exact sign test
over the discordant pairs.

    python scripts/pair_runs.py RUN_A/navigation-maps/rows.jsonl RUN_B/navigation-maps/rows.jsonl \\
        [--names recovery,no-recovery] [--json out.json]

Episodes are matched by their key (suite, route, perception, map, task, trial, controller,
budget); a key in one run only is left out and counted.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

from cfu.evaluation.paired import paired_counts


def _episodes(path: Path) -> dict[str, dict]:
    rows = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            if "outcome" in r:
                rows[r["key"]] = r
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="rows.jsonl of the first run")
    p.add_argument("b", type=Path, help="rows.jsonl of the second run")
    p.add_argument("--names", default="A,B", help="labels of the two runs (default: A,B)")
    p.add_argument("--json", type=Path, default=None, help="also write the comparison here")
    args = p.parse_args()
    name_a, name_b = (args.names.split(",") + ["B"])[:2]
    a, b = _episodes(args.a), _episodes(args.b)
    common = sorted(set(a) & set(b))
    out = {"paired_episodes": len(common), "only_in_" + name_a: len(set(a) - set(b)), "only_in_" + name_b: len(set(b) - set(a))}
    for name, rows in ((name_a, a), (name_b, b)):
        outcomes = Counter(rows[k]["outcome"] for k in common)
        maps = len({rows[k]["map"] for k in common})
        out[name] = {"outcomes": dict(outcomes), "maps": maps,
                     "success_pct": round(100.0 * outcomes.get("success", 0) / max(1, len(common)), 1),
                     "median_time_s": sorted(rows[k]["time_s"] for k in common if rows[k]["outcome"] == "success")[len(common) // 2]
                     if outcomes.get("success") else None}
    counts = paired_counts({k: a[k]["outcome"] == "success" for k in common}, {k: b[k]["outcome"] == "success" for k in common})
    out["paired"] = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in counts.items()}
    print(f"{len(common)} paired episodes on {out[name_a]['maps']} maps")
    for name in (name_a, name_b):
        o = out[name]
        print(f"  {name}: {o['success_pct']} % arrived; outcomes {o['outcomes']}")
    print(f"  {name_a} - {name_b}: {counts['diff_pts']:+.1f} points ({counts['only_a']} pairs only {name_a}, "
          f"{counts['only_b']} only {name_b}), sign test p = {counts['p_value']:.2g}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
