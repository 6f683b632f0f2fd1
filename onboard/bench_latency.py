"""``cfu-bench-latency``: the Jetson owner's latency table (no torch needed to run it).

For each model (the shipped default and the paper-size network) and each K in
{128, 512, 1024, 2048, 4096}: p50/p90/p99/max over >= 1000 timed iterations after a warm-up of
perception (scan -> local SDF/costmap), the U-Net, one policy step, the full T-step rollout, the
MPPI refinement and the whole control cycle (perception + CFU-MPPI at budget K, split 50/50).
A component whose single iteration is slow gets fewer iterations within ``--max-seconds`` (the
table says how many). Versions, providers and thread counts are recorded; JSON and Markdown out.

    cfu-bench-latency [--model DIR] [--paper-model DIR] [--ks 128,512,...] [--out results/latency]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from cfu.controllers import ControllerConfig, make_controller
from cfu.envs import BarnSettings, generate_barn_env
from cfu.inference import OnnxSampler, SessionConfig, default_model_dir, make_session
from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan
from cfu.samplers import FieldPolicy

__all__ = ["main", "run_benchmark"]

F32 = np.float32
KS = (128, 512, 1024, 2048, 4096)


def _sampler_name(model_dir: Path) -> str:
    """The 12-step (1.2 s at 0.1 s) sampler graph of a model folder."""
    return "sampler_T12.onnx" if (model_dir / "sampler_T12.onnx").exists() else "sampler.onnx"


def _time(fn, iters: int, warmup: int, max_seconds: float) -> dict:
    t_warm = time.perf_counter() + 0.1 * max_seconds
    for i in range(warmup):
        fn()
        if i >= 2 and time.perf_counter() > t_warm:  # slow components: a shorter warm-up
            break
    times = []
    t_end = time.perf_counter() + max_seconds
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
        if time.perf_counter() > t_end and len(times) >= 20:
            break
    a = np.array(times)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": len(a)}


def _scene():
    rng = np.random.default_rng(0)
    env = generate_barn_env(rng, BarnSettings(0.25, 3))
    pose = np.array([2.5, 0.3, 0.2])
    scan = simulate_scan(env.grid, pose, LidarSpec(n_beams=3200, max_range_m=12.0))  # one S2 revolution
    return scan


def _encoder_path(model_dir: Path) -> Path | None:
    """The U-Net-only graph: shipped, or exported once from the folder's checkpoint (needs torch)."""
    if (model_dir / "encoder.onnx").exists():
        return model_dir / "encoder.onnx"
    import hashlib

    key = hashlib.sha256((model_dir / "checkpoint.pt").read_bytes()).hexdigest()[:16] if (model_dir / "checkpoint.pt").exists() else "none"
    cache = Path.home() / ".cache" / "cfu-onboard" / f"encoder-{key}"
    if (cache / "encoder.onnx").exists():
        return cache / "encoder.onnx"
    if not (model_dir / "checkpoint.pt").exists():
        return None
    try:
        from export.onnx_export import ExportConfig, export_checkpoint, load_for_export
    except ImportError:
        return None
    model, sup, _ = load_for_export(model_dir / "checkpoint.pt")
    export_checkpoint(model, sup, cache, ExportConfig(graphs=("encoder",)))
    return cache / "encoder.onnx"


def paper_model_dir(cache: Path) -> Path | None:
    """An exported, untrained paper-size network (latency only), made once if torch is present."""
    if (cache / _sampler_name(cache)).exists():
        return cache
    try:
        from cfu.model import PRESETS, CFUSampler
        from cfu.supervision.config import SupervisionConfig
        from export.onnx_export import ExportConfig, export_checkpoint
    except ImportError:
        return None
    export_checkpoint(CFUSampler(PRESETS["paper"]).eval(), SupervisionConfig(), cache, ExportConfig(graphs=("sampler", "encoder", "head")))
    return cache


def run_benchmark(model_dir: Path, ks=KS, iters: int = 1000, warmup: int = 50, threads: int = 2, providers=None, max_seconds: float = 60.0, log=print) -> dict:
    cfg_sess = SessionConfig(intra_op_threads=threads, **({"providers": tuple(providers)} if providers else {}))
    sampler_info = make_session(model_dir / _sampler_name(model_dir), cfg_sess)
    meta = sampler_info.metadata
    steps = meta.sampler_steps
    encoder = make_session(_encoder_path(model_dir), cfg_sess) if _encoder_path(model_dir) else None
    field = make_session(model_dir / "field.onnx", cfg_sess) if (model_dir / "field.onnx").exists() else None
    head = make_session(model_dir / "head.onnx", cfg_sess) if (model_dir / "head.onnx").exists() else None
    scan = _scene()
    spec = LocalMapSpec()
    lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, spec, max_range_m=12.0)
    sdf = np.ascontiguousarray(lm.sdf, F32)[None]
    goal = np.array([3.5, 0.8], F32)
    out: dict = {"model": str(model_dir), "head": meta.head, "sampler_steps": steps, "provider": sampler_info.provider, "components": {}}
    comp = out["components"]
    log(f"[{model_dir.name}] perception")
    comp["perception"] = {"all": _time(lambda: local_map_from_scan(scan.ranges_m, scan.angles_rad, spec, max_range_m=12.0), iters, warmup, max_seconds)}
    if encoder is not None:
        log(f"[{model_dir.name}] U-Net")
        comp["unet"] = {"all": _time(lambda: encoder.run({"sdf": sdf}), iters, warmup, max_seconds)}
    if field is not None:
        comp["unet_plus_field_head"] = {"all": _time(lambda: field.run({"sdf": sdf}), iters, warmup, max_seconds)}
    rng = np.random.default_rng(0)
    comp["policy_step"], comp["rollout"], comp["mppi_refinement"], comp["control_cycle"] = {}, {}, {}, {}
    cfu = OnnxSampler(sampler_info, ControllerConfig().vehicle)
    feats = encoder.run({"sdf": sdf})[0] if (encoder is not None and head is not None) else None
    fpolicy = None
    if field is not None:
        fpolicy = FieldPolicy(lambda s: field.run({"sdf": np.ascontiguousarray(s, F32)[None]})[0], meta.cell_thresholds[0], len(meta.action_bins_rad))
        fpolicy.prepare(lm)
    for k in ks:
        log(f"[{model_dir.name}] K = {k}")
        states = np.c_[rng.uniform(0, 2.5, k), rng.uniform(-1.5, 1.5, k), rng.uniform(-1.0, 1.0, k)].astype(F32)
        if fpolicy is not None:
            comp["policy_step"][str(k)] = _time(lambda: fpolicy.cdf(states, 0, False), iters, warmup, max_seconds)
        elif head is not None:
            comp["policy_step"][str(k)] = _time(lambda: head.run({"features": feats, "states": states}), iters, warmup, max_seconds)
        u = rng.random((k, steps), dtype=F32)
        j = np.zeros((k, steps), F32)
        feeds = {"sdf": sdf, "uniforms": u, "jitter": j, "speed": np.array([1.5], F32), "dt": np.array([0.1], F32)}
        comp["rollout"][str(k)] = _time(lambda: sampler_info.run(feeds), iters, warmup, max_seconds)
        half = max(2, k // 2)
        mppi = make_controller("mppi", ControllerConfig(budget=half), seed=0)
        comp["mppi_refinement"][str(k)] = _time(lambda: mppi.command(1.5, goal, lm), iters, warmup, max_seconds)
        ctrl = make_controller("cfu-mppi", ControllerConfig(budget=k), cfu_sampler=cfu, seed=0)

        def cycle():
            m = local_map_from_scan(scan.ranges_m, scan.angles_rad, spec, max_range_m=12.0)
            return ctrl.command(1.5, goal, m)

        comp["control_cycle"][str(k)] = _time(cycle, iters, warmup, max_seconds)
    return out


def _markdown(report: dict) -> str:
    lines = [f"# Control-cycle latency ({report['machine']['platform']})", "", f"- {report['machine']['cpu']}; onnxruntime {report['versions']['onnxruntime']}, numpy {report['versions']['numpy']}, Python {report['versions']['python']}",
             f"- intra-op threads {report['threads']}; iterations {report['iters']} (fewer where a component hit {report['max_seconds']} s; see n)", ""]
    for m in report["models"]:
        lines += [f"## {m['name']} ({m['head']} head, provider {m['provider']}, {m['sampler_steps']} steps)", "", "| component | " + " | ".join(f"K={k}" for k in report["ks"]) + " |", "|---|" + "---|" * len(report["ks"])]
        for name, per in m["components"].items():
            if "all" in per:
                s = per["all"]
                cell = f"{s['p50']:.2f} / {s['p90']:.2f} / {s['p99']:.2f} / {s['max']:.2f} (n={s['n']})"
                lines.append(f"| {name} (any K) | " + " | ".join([cell] + [""] * (len(report["ks"]) - 1)) + " |")
            else:
                cells = []
                for k in report["ks"]:
                    s = per.get(str(k))
                    cells.append("-" if s is None else f"{s['p50']:.2f} / {s['p99']:.2f} (n={s['n']})")
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", "Cells: p50 / p99 ms (any-K rows: p50 / p90 / p99 / max). policy_step: one step for K states (field head: a table lookup; MLP head: the MLP); rollout: the whole unrolled T-step sampler graph (incl. the U-Net) for K samples; mppi_refinement: one MPPI iteration with K/2 samples incl. costs; control_cycle: perception + CFU-MPPI at budget K (K/2 CFU samples + K/2 MPPI samples).", ""]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cfu-bench-latency", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=default_model_dir(), help="exported model folder (default: the shipped model)")
    p.add_argument("--paper-model", type=Path, default=None, help="exported paper-size model folder (default: generated once if torch is installed)")
    p.add_argument("--no-paper", action="store_true", help="skip the paper-size model")
    p.add_argument("--ks", default=",".join(map(str, KS)))
    p.add_argument("--iters", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--providers", default=None, help="comma-separated onnxruntime providers (default: TensorRT, CUDA, CPU as available)")
    p.add_argument("--max-seconds", type=float, default=60.0, help="time cap per component and K")
    p.add_argument("--out", type=Path, default=Path("results/latency"))
    args = p.parse_args(argv)
    import onnxruntime as ort

    ks = tuple(int(k) for k in args.ks.split(","))
    providers = args.providers.split(",") if args.providers else None
    from cfu.machine import cpu_name

    cpu = cpu_name()
    report = {
        "machine": {"platform": platform.platform(), "cpu": cpu, "machine": platform.machine()},
        "versions": {"onnxruntime": ort.__version__, "numpy": np.__version__, "python": platform.python_version(), "available_providers": ort.get_available_providers()},
        "threads": args.threads, "iters": args.iters, "warmup": args.warmup, "max_seconds": args.max_seconds, "ks": list(ks), "models": [],
    }
    models = [("default", args.model)]
    if not args.no_paper:
        paper = args.paper_model or paper_model_dir(Path.home() / ".cache" / "cfu-onboard" / "paper-model")
        if paper is None:
            print("paper-size model skipped: pass --paper-model (export it with `export-model --random-init paper`)", file=sys.stderr)
        else:
            models.append(("paper-size (untrained, latency only)", paper))
    for name, d in models:
        r = run_benchmark(Path(d), ks, args.iters, args.warmup, args.threads, providers, args.max_seconds, log=lambda m: print(m, file=sys.stderr))
        r["name"] = name
        report["models"].append(r)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latency.json").write_text(json.dumps(report, indent=1))
    md = _markdown(report)
    (args.out / "latency.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
