"""``export-model``: a trained checkpoint -> verified ONNX graphs for onnxruntime and TensorRT."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="export-model",
        description="Export a CFU checkpoint to ONNX (policy, unrolled sampler, policy field, field table, field cells), "
        "check it for TensorRT and compare onnxruntime with PyTorch.",
    )
    p.add_argument("checkpoint", type=Path, nargs="?", help="a .pt checkpoint written by `cfu train`")
    p.add_argument("--random-init", metavar="PRESET", default=None,
                   help="export an untrained network of this preset instead (for latency measurements only, e.g. 'paper')")
    p.add_argument("--out", type=Path, required=True, help="output folder for the .onnx files and report.json")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset, 13 to 19 (17: TensorRT 8.6 / JetPack 6.0; 18: TensorRT 10)")
    p.add_argument("--steps", type=int, default=12, help="steps of the unrolled sampler (horizon / dt; default 12)")
    p.add_argument("--graphs", default="policy,sampler,field,encoder,head", help="comma-separated: policy, sampler, field, table, cells, encoder, head")
    p.add_argument("--exporter", choices=("auto", "torchscript", "dynamo"), default="auto")
    p.add_argument("--max-opset", type=int, default=18, help="highest opset the TensorRT check accepts")
    p.add_argument("--no-verify", action="store_true", help="skip the checks and the parity run")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from cfu.configuration import ConfigError, from_mapping

    from .onnx_export import ExportConfig, export_checkpoint, load_for_export
    from .verify import check_graph, parity

    graphs = tuple(g.strip() for g in args.graphs.split(",") if g.strip())
    try:
        cfg = from_mapping(ExportConfig, {"opset": args.opset, "steps": args.steps, "graphs": graphs, "exporter": args.exporter})
    except ConfigError as exc:
        print(f"export-model: {exc}", file=sys.stderr)
        return 2

    if args.random_init:
        from cfu.model import PRESETS, CFUSampler
        from cfu.supervision.config import SupervisionConfig

        if args.random_init not in PRESETS:
            print(f"export-model: unknown preset {args.random_init!r} ({sorted(PRESETS)})", file=sys.stderr)
            return 2
        model, supervision = CFUSampler(PRESETS[args.random_init]).eval(), SupervisionConfig()
    elif args.checkpoint is None:
        print("export-model: give a checkpoint (or --random-init PRESET)", file=sys.stderr)
        return 2
    else:
        try:
            model, supervision, _ckpt = load_for_export(args.checkpoint)
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            print(f"export-model: {args.checkpoint}: {exc}", file=sys.stderr)
            return 2
    paths = export_checkpoint(model, supervision, args.out, cfg)
    report: dict = {"files": {k: str(v) for k, v in paths.items()}, "opset": args.opset}
    ok = True
    if not args.no_verify:
        checks = {k: check_graph(v, max_opset=args.max_opset) for k, v in paths.items()}
        report["checks"] = {k: {"ok": c.ok, "problems": c.problems, "ops": c.ops, "inputs": c.inputs, "outputs": c.outputs} for k, c in checks.items()}
        report["parity"] = parity(model, supervision, paths)
        ok = all(c.ok for c in checks.values()) and all(p["ok"] for p in report["parity"].values())
    report["ok"] = ok
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({"ok": ok, "files": report["files"], "parity": report.get("parity"),
                      "problems": {k: v["problems"] for k, v in report.get("checks", {}).items()}}, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
