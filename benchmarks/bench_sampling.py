#!/usr/bin/env python3
"""The initialisers' sampling (init_sample) before and after the compiled kernels, in one process:
C-Uniform (the numpy table lookup per step vs cfu.kernels.sampling.table_steering) and CFU (the
unrolled sampler graph in onnxruntime vs the field table graph + the memoised kernel vs the field
cells graph + the kernel computing the visited table rows). A
sampler's call includes drawing its uniforms and jitter; the "alone" rows are the kernels on
fixed draws (and the CFU table graph by itself). The variants alternate call by call, so machine
load hits them alike; medians and tails, never assertions.

    PYTHONPATH=. python benchmarks/bench_sampling.py [--k 1024] [--steps 20] [--iters 200] [--json out.json]

One thread: onnxruntime's intra-op threads 1; the kernels are single-threaded (no prange), whatever
numba's thread count says.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats  # noqa: E402

from cfu import jit  # noqa: E402
from cfu.dynamics import BicycleParams  # noqa: E402
from cfu.inference import (  # noqa: E402
    TABLE_FILE,
    SessionConfig,
    TableSampler,
    default_model_dir,
    load_sampler,
    make_session,
    sampler_file_name,
)
from cfu.samplers import SampleRequest, cuniform_sampler  # noqa: E402


def _scene_map():
    from cfu.envs import BarnSettings, generate_barn_env
    from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan

    env = generate_barn_env(np.random.default_rng(3), BarnSettings(0.3, 3))
    scan = simulate_scan(env.grid, np.array([2.5, 0.3, 0.2]), LidarSpec(n_beams=720, max_range_m=4.0))
    return local_map_from_scan(scan.ranges_m, scan.angles_rad, LocalMapSpec(), max_range_m=4.0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--k", type=int, default=1024, help="samples per cycle (default 1024)")
    p.add_argument("--steps", type=int, default=20, help="horizon in steps (a shipped sampler graph's; default 20)")
    p.add_argument("--dt", type=float, default=0.1, help="time step [s]")
    p.add_argument("--speed", type=float, default=1.5, help="start speed [m/s]")
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--json", default=None, help="also write the results here")
    args = p.parse_args()
    if not jit.AVAILABLE:
        sys.exit(f"bench_sampling: the compiled path is unavailable ({jit.REASON}): nothing to compare")

    params = BicycleParams()
    cfg = SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=1, opt_k=args.k)
    lm = _scene_map()
    request = SampleRequest(args.speed, args.dt, args.steps, lm)
    cu = cuniform_sampler(params)
    graph = load_sampler(args.steps, params, cfg, path=default_model_dir() / sampler_file_name(args.steps))
    table = TableSampler(make_session(default_model_dir() / TABLE_FILE, cfg), params, args.steps)
    cells = load_sampler(args.steps, params, cfg)  # the cells graph where shipped
    sdf = np.ascontiguousarray(lm.sdf, dtype=np.float32)[None]
    tab = table.info.run({"sdf": sdf})[0]
    feats = cells.info.run({"sdf": sdf})[0]
    rng = np.random.default_rng(0)
    u = rng.random((args.steps, args.k), dtype=np.float32)
    j = (rng.standard_normal((args.steps, args.k)) * 0.004).astype(np.float32)

    def cu_numpy():
        previous = jit.set_enabled(False)
        try:
            cu.sample(request, args.k, rng)
        finally:
            jit.set_enabled(previous)

    u_kt, j_kt = u.T.copy(), j.T.copy()

    def cu_kernel():
        cu.policy.steering(params, cu.bins, args.speed, args.dt, u_kt, j_kt)

    variants = {
        "c-uniform numpy (before)": cu_numpy,
        "c-uniform kernel (after)": lambda: cu.sample(request, args.k, rng),
        "  c-uniform kernel alone": cu_kernel,
        "cfu unrolled graph (before)": lambda: graph.sample(request, args.k, rng),
        "cfu table graph + kernel (after)": lambda: table.sample(request, args.k, rng),
        "  cfu table graph alone": lambda: table.info.run({"sdf": sdf}),
        "  cfu kernel alone": lambda: table.kernel.sample(tab, u, j, args.speed, args.dt),
        f"cfu {cells.info.path.stem} graph + kernel (after)": lambda: cells.sample(request, args.k, rng),
        f"  cfu {cells.info.path.stem} graph alone": lambda: cells.info.run({"sdf": sdf}),
        f"  cfu {cells.info.path.stem} kernel alone": lambda: cells.kernel.sample(feats, u, j, args.speed, args.dt),
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    for i in range(args.warmup + args.iters):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            if i >= args.warmup:
                times[name].append((time.perf_counter() - t0) * 1000.0)
    result = {
        "machine": machine(),
        "jit": jit.describe() + " (the kernels use one thread)",
        "onnxruntime": {"provider": table.info.provider, "intra_op_threads": 1},
        "k": args.k, "steps": args.steps, "dt_s": args.dt, "speed_mps": args.speed, "iters": args.iters,
        "cfu_rows_decoded": table.kernel.rows_decoded,
        "cfu_graph": cells.info.path.name,
        "init_sample": {name: stats(np.asarray(v)) for name, v in times.items()},
    }
    med = {name: s["p50_ms"] for name, s in result["init_sample"].items()}
    result["speedup_p50"] = {"c-uniform": round(med["c-uniform numpy (before)"] / med["c-uniform kernel (after)"], 2),
                             "cfu": round(med["cfu unrolled graph (before)"] / med["cfu table graph + kernel (after)"], 2),
                             f"cfu {cells.info.path.stem} vs table": round(med["cfu table graph + kernel (after)"]
                                                                     / med[f"cfu {cells.info.path.stem} graph + kernel (after)"], 2)}
    m = result["machine"]
    print(f"{m['cpu']}, {m['cores']} cores, load {m['load_avg']}; {result['jit']}; onnxruntime {result['onnxruntime']}")
    print(f"K = {args.k}, T = {args.steps}, {args.iters} calls each, interleaved")
    for name, s in result["init_sample"].items():
        print(f"{name:36s} p50 {s['p50_ms']:7.3f}  p90 {s['p90_ms']:7.3f}  p99 {s['p99_ms']:7.3f} ms")
    print(f"speed-up at p50: {result['speedup_p50']}; CFU rows decoded per cycle: {result['cfu_rows_decoded']}")
    dump(result, args.json)


if __name__ == "__main__":
    main()
