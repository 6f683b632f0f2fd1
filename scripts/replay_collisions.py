#!/usr/bin/env python3
"""Replay the collisions of a `cfu eval navigation` run with a recording controller, and say for
each whether the robot still had a collision-free plan when it crashed.

Each collision episode is run again from its task and seed (the episodes are deterministic) with
the controller's per-cycle results kept: for every cycle, the fraction of the MPPI batch that is
collision-free and, for the hybrids, of the initialiser's samples. An episode is *trapped* from
the first cycle after which no sample of any later cycle is collision-free; the trap's length is
how long before the crash that was. A trap is a place that no future within the horizon leaves
safely: a better sampler cannot help there, only a cost or horizon that sees it coming.

    python scripts/replay_collisions.py results/final --budget 1024 --perception lidar \\
        --controllers cfu-mppi,cu-mppi --out trapped.json

The run's settings come from its ``navigation/summary.json``; a run made with
``--controller-config`` needs the same file here. Run from the repository root.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from cfu.evaluation.common import ResultStore, resolve_model
from cfu.evaluation.navigation_eval import (
    NavEvalConfig,
    controller_config_from_yaml,
    episode_controller,
    episode_items,
    plan_navigation,
    run_item_episode,
)
from cfu.progress import progress


def nav_config(meta: dict, controller_yaml: Path | None) -> NavEvalConfig:
    """The run's :class:`NavEvalConfig` from its summary's meta."""
    names = {f.name for f in fields(NavEvalConfig)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in meta.items() if k in names}
    config = NavEvalConfig(**kw)
    if controller_yaml is not None:
        config = replace(config, controller=controller_config_from_yaml(controller_yaml))
    if config.controller_digest() != meta.get("controller_config"):
        sys.exit(f"the run's controller settings (digest {meta.get('controller_config')}) are not these "
                 f"({config.controller_digest()}): pass the run's --controller-config")
    return config


def replay(item) -> dict:
    """Run one episode again; the per-cycle collision-free fractions and the outcome."""
    controller = episode_controller(item)
    cycles = []
    command = controller.command

    def recording(*args, **kwargs):
        res = command(*args, **kwargs)
        init_free = None if res.init_rollouts is None else float(1.0 - res.cost(res.init_rollouts.states).collided.mean())
        cycles.append({"speed_mps": float(args[0]), "batch_free": res.collision_free_fraction, "init_free": init_free,
                       "plan_collides_at": res.collision_step})
        return res

    controller.command = recording
    res = run_item_episode(item, controller)
    free = [c["batch_free"] > 0 or (c["init_free"] or 0) > 0 for c in cycles]
    k = len(free)
    while k > 0 and not free[k - 1]:
        k -= 1
    dt = item.config.controller.dt_s
    return {"key": item.key, "controller": item.controller, "suite": item.task.suite, "outcome": res.outcome,
            "path_length_m": round(res.path_length_m, 3), "trapped_s": round((len(free) - k) * dt, 2), "speed_at_crash_mps": cycles[-1]["speed_mps"] if cycles else None,
            "last_cycles": cycles[-5:]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path, help="the run's results folder (with navigation/rows.jsonl and summary.json)")
    p.add_argument("--budget", type=int, required=True, help="the budget whose collisions are replayed")
    p.add_argument("--perception", default="lidar", choices=("lidar", "oracle"))
    p.add_argument("--controllers", default="cfu-mppi,cu-mppi", help="comma-separated controllers (default: cfu-mppi,cu-mppi)")
    p.add_argument("--controller-config", type=Path, default=None, help="the run's --controller-config, if it had one")
    p.add_argument("--model", default=None, help="the run's CFU model (default: the shipped one)")
    p.add_argument("--out", type=Path, default=None, help="write every replayed episode here (JSON)")
    args = p.parse_args()
    folder = args.results / "navigation"
    meta = json.loads((folder / "summary.json").read_text())["meta"]
    config = nav_config(meta, args.controller_config)
    model = resolve_model(args.model)
    wanted = set(args.controllers.split(","))
    rows = {r["key"]: r for r in ResultStore(folder / "rows.jsonl").select(None) if "rejected" not in r}
    digest = model.digest if model else None
    items = [i for i in episode_items(plan_navigation(config), config, model)
             if i.budget == args.budget and i.perception == args.perception and i.controller in wanted
             and rows.get(i.key, {}).get("outcome") == "collision" and rows[i.key].get("model") == (digest if i.uses_model else None)]
    print(f"{len(items)} collision episodes to replay ({', '.join(sorted(wanted))}, budget {args.budget}, {args.perception})")
    results = [replay(i) for i in progress(items, desc="replay", total=len(items), disable=False)]
    per = defaultdict(list)
    for r in results:
        per[r["controller"]].append(r)
    summary = {}
    for c, rs in sorted(per.items()):
        crashed = [r for r in rs if r["outcome"] == "collision"]
        trapped = [r["trapped_s"] for r in crashed if r["trapped_s"] > 0]
        summary[c] = {"replayed": len(rs), "reproduced": len(crashed), "no_free_sample_at_crash": len(trapped),
                      "trapped_s_p10_median_p90": [round(float(np.percentile(trapped, q)), 2) for q in (10, 50, 90)] if trapped else None}
        print(f"{c}: {len(crashed)} of {len(rs)} collisions reproduced; {len(trapped)} with no collision-free sample in the last cycles, "
              f"trapped for {summary[c]['trapped_s_p10_median_p90']} s (p10 / median / p90) before the crash")
    if args.out:
        args.out.write_text(json.dumps({"summary": summary, "episodes": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
