#!/usr/bin/env python3
"""Supervision with the CFU training settings: the open-space table and 10 BARN-style local scenes.

Each scene runs in a fresh process so that its peak memory is its own. Prints cells per level,
flow ratio per transition, wall time per phase and peak RSS per scene.

    python benchmarks/bench_supervision.py [--scenes 10] [--json out.json]
"""

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine  # noqa: E402


def _scene(i: int) -> dict:
    from cfu.envs import barn_setting_for_world, generate_barn_env
    from cfu.scenes import SceneSpec, make_scene, sample_pose
    from cfu.supervision.config import SupervisionConfig
    from cfu.supervision.levelsets import open_space_level_sets
    from cfu.supervision.pipeline import SupervisionRejected, peak_rss_mb, supervise

    cfg = SupervisionConfig()
    t0 = time.perf_counter()
    open_space_level_sets(cfg)  # the open-space domain, once per process (cached in a worker)
    domain_s = time.perf_counter() - t0
    rss0 = peak_rss_mb()
    rng = np.random.default_rng([42, i])
    env = generate_barn_env(rng, barn_setting_for_world(int(rng.integers(300))), f"barn_{i}")
    spec = SceneSpec()
    for attempt in range(20):  # noqa: B007 (the count of attempts is reported after the loop)
        scene = make_scene(env, sample_pose(env, rng, spec), spec, rng)
        try:
            sup = supervise(cfg, scene.sdf, scene.geometry)
            break
        except SupervisionRejected:
            continue
    return {
        "scene": i,
        "attempts": attempt + 1,
        "cells_per_level": sup.counts,
        "cells_per_level_unpruned": sup.counts_unpruned,
        "flow_ratio": [round(r, 4) for r in sup.flow_ratio],
        "seconds": {k: round(v, 3) for k, v in sup.seconds.items()},
        "open_space_domain_s": round(domain_s, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "peak_rss_mb_before_scene": round(rss0, 1),
    }


def _open_space() -> dict:
    from cfu.supervision.config import SupervisionConfig
    from cfu.supervision.pipeline import peak_rss_mb, supervise

    t0 = time.perf_counter()
    sup = supervise(SupervisionConfig())
    return {"cells_per_level": sup.counts, "flow_ratio": [round(r, 4) for r in sup.flow_ratio], "seconds": {k: round(v, 3) for k, v in sup.seconds.items()}, "wall_s": round(time.perf_counter() - t0, 3), "peak_rss_mb": round(peak_rss_mb(), 1)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scenes", type=int, default=10)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    ctx = mp.get_context("spawn")
    with ctx.Pool(1, maxtasksperchild=1) as pool:
        open_space = pool.apply(_open_space)
        scenes = [pool.apply(_scene, (i,)) for i in range(args.scenes)]
    totals = np.array([s["seconds"]["total"] for s in scenes])
    result = {
        "machine": machine(),
        "open_space_table": open_space,
        "scenes": scenes,
        "scene_total_s": {"median": round(float(np.median(totals)), 3), "max": round(float(totals.max()), 3), "min": round(float(totals.min()), 3)},
        "scene_peak_rss_mb_max": max(s["peak_rss_mb"] for s in scenes),
        "flow_ratio_range": [min(min(s["flow_ratio"]) for s in scenes), max(max(s["flow_ratio"]) for s in scenes)],
        "reference_implementation_here": {"scene_s": "48-362 (median ~120)", "scene_peak_gb": "7.6-15", "open_space_s": 181, "flow_ratio": "0.73-0.97"},
    }
    dump(result, args.json)


if __name__ == "__main__":
    main()
