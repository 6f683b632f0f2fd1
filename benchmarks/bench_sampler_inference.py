#!/usr/bin/env python3
"""Sampler inference per control cycle: 2048 initial samples x 6 steps (the training horizon) and
x 12 steps (the runtime's 1.2 s at 0.1 s), for trained checkpoints and the paper-size network.

Each model is exported to ONNX (unrolled sampler graph) in a temporary folder and timed through
onnxruntime on the CPU; the MLP-head models also through torch per step, as the reference runs.

    python benchmarks/bench_sampler_inference.py runs/a/best.pt runs/b/best.pt [--paper] [--json out.json]
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats, timeit  # noqa: E402

from cfu.inference import SessionConfig, make_session  # noqa: E402


def onnx_time(model, sup, steps: int, k: int, threads: int, iters: int) -> dict:
    from export.onnx_export import ExportConfig, export_checkpoint

    with tempfile.TemporaryDirectory() as d:
        paths = export_checkpoint(model, sup, d, ExportConfig(steps=steps, graphs=("sampler",)))
        info = make_session(paths["sampler"], SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=threads, opt_k=k))
        rng = np.random.default_rng(0)
        occ = rng.random((121, 121)) < 0.03
        from cfu.maps import signed_distance

        feeds = {
            "sdf": signed_distance(occ, 0.05)[None].astype(np.float32),
            "uniforms": rng.random((steps, k), dtype=np.float32),
            "jitter": np.zeros((steps, k), np.float32),
            "speed": np.array([2.5], np.float32),
            "dt": np.array([0.2 if steps == 6 else 0.1], np.float32),
        }
        return stats(timeit(lambda: info.run(feeds), iters, warmup=5))


def torch_per_step_time(model, sup, steps: int, k: int, iters: int) -> dict:
    """The reference's loop: U-Net once, then the per-state head for all K states at every step."""
    import torch

    from cfu.dynamics import BicycleParams
    from cfu.samplers import CallablePolicy, sample_steering

    rng = np.random.default_rng(0)
    occ = rng.random((121, 121)) < 0.03
    from cfu.maps import signed_distance

    sdf = torch.from_numpy(signed_distance(occ, 0.05)[None].astype(np.float32))

    def run():
        with torch.no_grad():
            ctx = model.encode(sdf)
            policy = CallablePolicy(lambda _: ctx, lambda c, p: model.probs(c, torch.from_numpy(p)).numpy(), sup.n_actions)
            policy.prepare(type("M", (), {"sdf": None})())
            u = rng.random((k, steps), dtype=np.float32)
            return sample_steering(policy, k, steps, 2.5, 0.2, BicycleParams(), sup.actions_rad, u, np.zeros((k, steps), np.float32))

    return stats(timeit(run, iters, warmup=2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("checkpoints", nargs="*", type=Path)
    p.add_argument("--paper", action="store_true", help="also the paper-size network (random weights: latency only)")
    p.add_argument("--k", type=int, default=2048)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    import torch

    from cfu.model import PRESETS, CFUSampler, count_parameters
    from cfu.supervision.config import SupervisionConfig
    from cfu.train import load_checkpoint

    torch.set_num_threads(args.threads)
    models = []
    for c in args.checkpoints:
        m, ckpt = load_checkpoint(c)
        models.append((str(c), m, SupervisionConfig(**ckpt["supervision"])))
    if args.paper:
        models.append(("paper (random init)", CFUSampler(PRESETS["paper"]).eval(), SupervisionConfig()))
    out = {"machine": machine(), "k": args.k, "threads": args.threads, "models": []}
    for name, m, sup in models:
        row = {"model": name, "head": m.config.head, "parameters": count_parameters(m)}
        t0 = time.perf_counter()
        row["onnx_6_steps"] = onnx_time(m, sup, 6, args.k, args.threads, args.iters)
        row["onnx_12_steps"] = onnx_time(m, sup, 12, args.k, args.threads, args.iters)
        if m.config.head == "mlp":
            row["torch_per_step_6_steps"] = torch_per_step_time(m, sup, 6, args.k, max(5, args.iters // 5))
        row["seconds"] = round(time.perf_counter() - t0, 1)
        out["models"].append(row)
        print(name, row["onnx_6_steps"]["p50_ms"], "ms (6 steps)", file=sys.stderr)
    dump(out, args.json)


if __name__ == "__main__":
    main()
