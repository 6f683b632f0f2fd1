#!/usr/bin/env python3
"""Make a trained run the shipped default model (cfu/models/default): a weights-only checkpoint,
the ONNX graphs the runtime, the evaluation and the latency benchmark use, the training card,
metrics and loss curve, and the export report. Run from the repository root.

    python scripts/ship_model.py runs/field_small_h16 [--notes notes.md]   # notes: why this head and size
    python scripts/ship_model.py --reexport   # the shipped checkpoint's graphs again (after an export change)
"""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import torch

from cfu.inference import sampler_file_name

DEST = Path("cfu/models/default")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", type=Path, nargs="?", help="a training run folder (best.pt, card.md, ...)")
    p.add_argument("--notes", type=Path, default=None, help="Markdown appended to the card (why this head and size)")
    p.add_argument("--reexport", action="store_true", help="keep the shipped checkpoint and card; export its graphs again")
    args = p.parse_args()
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
    for steps, graphs in ((12, "sampler,field"), (20, "sampler")):
        out = subprocess.run(
            [sys.executable, "-m", "export.cli", str(DEST / "checkpoint.pt"), "--out", str(DEST), "--graphs", graphs, "--steps", str(steps)],
            capture_output=True, text=True,
        )
        if out.returncode != 0:
            sys.exit(f"export failed:\n{out.stdout}\n{out.stderr}")
        (DEST / "sampler.onnx").rename(DEST / sampler_file_name(steps))
        reports[f"T{steps}"] = json.loads((DEST / "report.json").read_text())
    (DEST / "report.json").write_text(json.dumps(reports, indent=1))
    for name in ("card.md", "card.json", "metrics.json", "loss.png") if args.run else ():
        shutil.copy(args.run / name, DEST / name)
    if args.notes:
        with open(DEST / "card.md", "a") as f:
            f.write("\n" + args.notes.read_text())
    print(json.dumps({"ok": all(r["ok"] for r in reports.values()), "parity": {k: r["parity"] for k, r in reports.items()}, "files": sorted(p.name for p in DEST.iterdir()),
                      "size_mb": round(sum(p.stat().st_size for p in DEST.iterdir()) / 1e6, 2)}, indent=1))


if __name__ == "__main__":
    main()
