#!/usr/bin/env python3
"""Make a trained run the shipped default model (cfu/models/default): a weights-only checkpoint,
the ONNX graphs the runtime, the evaluation and the latency benchmark use, the training card,
metrics and loss curve, and the export report. Run from the repository root.

    python scripts/ship_model.py runs/field_small_h16 [--notes notes.md]   # notes: why this head and size
    python scripts/ship_model.py --reexport   # the shipped checkpoint's graphs again (after an export change)
    python scripts/ship_model.py --add cells  # one graph of the shipped checkpoint, the others' files untouched
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from cfu.inference import sampler_file_name

DEST = Path("cfu/models/default")
#: The horizon-free graphs, exported with the 12-step sampler: the policy field (evaluation), the
#: field table and the field cells (the robot's compiled sampler, cfu.inference.TableSampler).
SHARED_GRAPHS = ("field", "table", "cells")
CARD_SECTION = "## Exported graphs"
GRAPH_NOTES = ("`table.onnx` is the U-Net and the field table, `sdf (1, 121, 121) -> table (rows * cols * Hb, rank)`, with the "
               "decoder, action bins and field geometry in its metadata: the robot's CFU sampler runs it in onnxruntime (or "
               "TensorRT) and samples K x T from it in a compiled kernel (cfu.inference.TableSampler). `cells.onnx` stops before the "
               "table layer, `sdf (1, 121, 121) -> cells (rows * cols, C)`, the layer's weight and bias in its metadata with the "
               "decoder: the kernel computes only the table rows the samples visit; the runtime prefers it to `table.onnx`. "
               "Without numba the unrolled `sampler_T<steps>.onnx` runs.")


def export(graphs: str, steps: int, out: Path) -> dict:
    """``export-model`` of the shipped checkpoint into ``out``; its report."""
    run = subprocess.run(
        [sys.executable, "-m", "export.cli", str(DEST / "checkpoint.pt"), "--out", str(out), "--graphs", graphs, "--steps", str(steps)],
        capture_output=True, text=True,
    )
    if run.returncode != 0:
        sys.exit(f"export failed:\n{run.stdout}\n{run.stderr}")
    return json.loads((out / "report.json").read_text())


def record(graph: str, report: dict) -> None:
    """The graph's entry in card.json (``graphs``: its file, opset, checks and parity) and the card's
    "Exported graphs" section (written again from card.json, the card's last section)."""
    card_path = DEST / "card.json"
    card = json.loads(card_path.read_text())
    card.setdefault("graphs", {})[graph] = {"file": f"{graph}.onnx", "opset": report["opset"], "checks_ok": report["checks"][graph]["ok"],
                                            "parity": report["parity"][graph]}
    card_path.write_text(json.dumps(card, indent=1))
    md = (DEST / "card.md").read_text().split(CARD_SECTION)[0].rstrip("\n")
    lines = [f"- `{g['file']}` (opset {g['opset']}): TensorRT checks {'passed' if g['checks_ok'] else 'FAILED'}; "
             f"onnxruntime vs PyTorch {json.dumps(g['parity'])}" for g in card["graphs"].values()]
    (DEST / "card.md").write_text(md + "\n\n" + CARD_SECTION + "\n\n" + GRAPH_NOTES + "\n\n" + "\n".join(lines) + "\n")


def add_graph(graph: str) -> None:
    """Export one horizon-free graph of the shipped checkpoint next to the others (their files stay
    byte for byte) and record it in report.json and card.json."""
    if graph not in SHARED_GRAPHS:
        sys.exit(f"--add: one of {SHARED_GRAPHS} (the samplers are per horizon: --reexport)")
    with tempfile.TemporaryDirectory() as tmp:
        report = export(graph, 12, Path(tmp))
        shutil.copy(Path(tmp) / f"{graph}.onnx", DEST / f"{graph}.onnx")
    report["files"] = {graph: str(DEST / f"{graph}.onnx")}
    reports = json.loads((DEST / "report.json").read_text())
    reports[graph] = report
    (DEST / "report.json").write_text(json.dumps(reports, indent=1))
    record(graph, report)
    print(json.dumps({"ok": report["ok"], "parity": report["parity"], "size_mb": round((DEST / f"{graph}.onnx").stat().st_size / 1e6, 2)}, indent=1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", type=Path, nargs="?", help="a training run folder (best.pt, card.md, ...)")
    p.add_argument("--notes", type=Path, default=None, help="Markdown appended to the card (why this head and size)")
    p.add_argument("--reexport", action="store_true", help="keep the shipped checkpoint and card; export its graphs again")
    p.add_argument("--add", metavar="GRAPH", default=None, help=f"export only this graph ({', '.join(SHARED_GRAPHS)}) of the shipped checkpoint")
    args = p.parse_args()
    if args.add:
        add_graph(args.add)
        return
    if args.reexport == (args.run is not None):
        p.error("give a run folder, or --reexport")
    if not args.reexport:
        ckpt = torch.load(args.run / "best.pt", map_location="cpu", weights_only=True)
        if DEST.exists():
            shutil.rmtree(DEST)
        DEST.mkdir(parents=True)
        slim = {k: ckpt[k] for k in ("model_config", "state_dict", "train_config", "supervision", "data", "metrics")}
        torch.save(slim, DEST / "checkpoint.pt")
    # One unrolled sampler per horizon the configurations use: 12 steps (the paper's 1.2 s at
    # 0.1 s) and 20 steps (2.0 s, the default of config/robot.yaml and config/sim.yaml).
    reports = {}
    # (The U-Net-only encoder graph is left out to stay under 10 MB; cfu-bench-latency exports it
    # from checkpoint.pt when torch is there, else times the field graph.)
    for steps, graphs in ((12, ",".join(("sampler",) + SHARED_GRAPHS)), (20, "sampler")):
        reports[f"T{steps}"] = export(graphs, steps, DEST)
        (DEST / "sampler.onnx").rename(DEST / sampler_file_name(steps))
    (DEST / "report.json").write_text(json.dumps(reports, indent=1))
    for name in ("card.md", "card.json", "metrics.json", "loss.png") if args.run else ():
        shutil.copy(args.run / name, DEST / name)
    for graph in ("table", "cells"):
        record(graph, reports["T12"])
    if args.notes:
        with open(DEST / "card.md", "a") as f:
            f.write("\n" + args.notes.read_text())
    print(json.dumps({"ok": all(r["ok"] for r in reports.values()), "parity": {k: r["parity"] for k, r in reports.items()}, "files": sorted(p.name for p in DEST.iterdir()),
                      "size_mb": round(sum(p.stat().st_size for p in DEST.iterdir()) / 1e6, 2)}, indent=1))


if __name__ == "__main__":
    main()
