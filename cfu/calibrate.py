"""``cfu calibrate``: choose the sampling temperature of a trained sampler for the trajectories it
draws, and fold it into the model.

Training fits each state's distribution by ``KL(target || q)``, which does not charge the mass ``q``
puts where its target puts none; the deployed objective is the paper's uniformity KL of whole
trajectories, which charges every sampled cell outside the safe level set ``ln(1 / 1e-9)`` nats and
compounds over the horizon. Sampling ``softmax(logits / tau)`` with ``tau < 1`` takes mass off the
network's least likely bins. This command rolls the model out on the data sets' **validation**
scenes (never the evaluation scenes: their maps are other seeds and the real BARN grids) at each
temperature of a grid (and the scenes' own supervision tables beside them, for reference), measures the paper's KL, collision-free ratio and entropy per level
(``cfu.evaluation.sampler_metrics``, the same code as ``cfu eval uniformity``), and keeps the
temperature of the lowest mean KL.

The chosen ``tau`` is folded into the last linear layer (the field head's decoder, or the MLP's
output layer): weights and bias divided by ``tau``. The calibrated checkpoint is therefore the same
network at another scale, and every consumer (``cfu eval``, the ONNX export, the robot's sampler
graph) samples the calibrated distribution with no change and no extra cost.

Outputs in ``--out``: ``best.pt`` (calibrated; a ``calibration`` entry records ``tau`` and the
grid's results), ``calibration.json`` / ``calibration.csv`` / ``calibration.png``, and the run's
``card.md`` / ``card.json`` / ``metrics.json`` / ``loss.png`` with the calibration added to the card,
so the folder can be shipped like a training run (``scripts/ship_model.py``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import time
from pathlib import Path

import numpy as np

from .errors import TrainingError
from .progress import progress

__all__ = ["calibrate", "fold_temperature", "add_arguments", "run"]

F32 = np.float32
DEFAULT_TEMPERATURES = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5)


def fold_temperature(state_dict: dict, head: str, tau: float) -> dict:
    """``state_dict`` with the output layer's weight and bias divided by ``tau``: logits / tau."""
    if not tau > 0:
        raise ValueError(f"temperature must be > 0, got {tau}")
    if head == "field":
        names = ("decoder.weight", "decoder.bias")
    else:  # the MLP's last Linear
        last = max(int(k.split(".")[1]) for k in state_dict if k.startswith("mlp.") and k.endswith(".weight"))
        names = (f"mlp.{last}.weight", f"mlp.{last}.bias")
    out = dict(state_dict)
    for n in names:
        out[n] = state_dict[n] / tau
    return out


def _scenes(data_dirs: list[Path], n: int) -> list:
    """Up to ``n`` validation records, taken in turn from each data set."""
    from .dataset import load_split

    per_dir = [load_split(d, "val") for d in data_dirs]
    out: list = []
    i = 0
    while len(out) < n and any(i < len(r) for r in per_dir):
        out += [r[i] for r in per_dir if i < len(r)]
        i += 1
    return out[:n]


def calibrate(model_path: Path, data_dirs: list[Path], temperatures=DEFAULT_TEMPERATURES, n_scenes: int = 24,
              samples: int = 20_000, seed: int = 0, threads: int = 1, log=print) -> dict:
    """Uniformity of the model's rollouts on validation scenes at each temperature; the best one."""
    import torch

    from .evaluation.common import SamplerSet, rollout_collides, sample_poses, torch_cfu_policy
    from .evaluation.sampler_metrics import uniformity_metrics
    from .perception import build_local_map
    from .samplers import PolicySampler, TablePolicy
    from .supervision.config import Discretisation, SupervisionConfig
    from .supervision.levelsets import open_space_level_sets
    from .supervision.policy import PolicyTable
    from .train import data_sources, load_checkpoint

    if not temperatures or any(not t > 0 for t in temperatures):
        raise TrainingError(f"--temperatures: positive values needed, got {list(temperatures)}")
    torch.set_num_threads(threads)
    net, ckpt = load_checkpoint(model_path)
    sup = SupervisionConfig(**ckpt["supervision"])
    dirs, data_sup, spec, _ = data_sources(data_dirs)
    if data_sup != sup:
        raise TrainingError(f"{model_path} was trained with other supervision settings than {dirs[0]}")
    records = _scenes(dirs, n_scenes)
    if not records:
        raise TrainingError(f"{', '.join(map(str, dirs))}: no validation scenes")
    params = SamplerSet(sup, None).params
    disc = Discretisation.for_config(sup)
    domain = open_space_level_sets(sup).cells
    results: dict[float, list[dict]] = {t: [] for t in temperatures}
    targets = []  # each scene's own supervision table followed continuously: what the network imitates
    t0 = time.perf_counter()
    for si, rec in enumerate(progress(records, desc="calibration scenes", disable=None)):
        lm = build_local_map(rec.occupancy, spec)
        safe = [rec.safe_cells[rec.safe_level == t].astype(np.int64) for t in range(sup.steps + 1)]
        table = PolicyTable(sup, rec.policy_cells.astype(np.int64), rec.policy_level, rec.policy_probs.astype(F32))
        poses = sample_poses(PolicySampler(TablePolicy(table), sup.actions_rad, params, name="targets"), lm, sup, samples, np.random.default_rng([seed, si]))
        targets.append(uniformity_metrics(poses, rollout_collides(lm, poses, "paper"), safe, domain, disc))
        for tau in temperatures:
            sampler = PolicySampler(torch_cfu_policy(net, tau), sup.actions_rad, params, name="cfu")
            rng = np.random.default_rng([seed, si])  # the same stream at every temperature
            poses = sample_poses(sampler, lm, sup, samples, rng)
            m = uniformity_metrics(poses, rollout_collides(lm, poses, "paper"), safe, domain, disc)
            results[tau].append(m)

    def summary(ms: list[dict]) -> dict:
        kl_levels = np.nanmean([m["kl_per_level"] for m in ms], axis=0)
        cf_levels = np.mean([m["collision_free_per_level"] for m in ms], axis=0)
        return {"kl": float(np.nanmean(kl_levels)), "kl_per_level": [round(float(v), 4) for v in kl_levels],
                "collision_free": float(cf_levels[-1]), "collision_free_per_level": [round(float(v), 4) for v in cf_levels],
                "entropy_ratio": float(np.nanmean([m["entropy_ratio"] for m in ms]))}

    rows = [{"temperature": tau, **summary(ms)} for tau, ms in results.items()]
    # The lowest mean KL; among equals (within 1e-3 nats), the temperature closest to 1.
    best_kl = min(r["kl"] for r in rows)
    best = min((r for r in rows if r["kl"] <= best_kl + 1e-3), key=lambda r: abs(math.log(r["temperature"])))
    log(f"calibration: tau {best['temperature']} (KL {best['kl']:.3f}, collision-free {100 * best['collision_free']:.1f} %) "
        f"on {len(records)} validation scenes in {time.perf_counter() - t0:.0f} s")
    return {"temperature": best["temperature"], "grid": rows, "targets": summary(targets), "scenes": [r.key for r in records], "samples": samples, "seed": seed,
            "data": [str(d) for d in dirs], "model": str(model_path), "conventions": "paper (cfu eval uniformity)"}


def _write(out: Path, run_dir: Path, ckpt: dict, result: dict) -> None:
    import torch

    from .plotting import _plt

    out.mkdir(parents=True, exist_ok=True)
    prior = ckpt.get("calibration", {}).get("temperature", 1.0)
    tuned = dict(ckpt)
    tuned["state_dict"] = fold_temperature(ckpt["state_dict"], ckpt["model_config"]["head"], result["temperature"])
    tuned["calibration"] = {**result, "temperature_total": prior * result["temperature"]}
    torch.save(tuned, out / "best.pt")
    (out / "calibration.json").write_text(json.dumps(result, indent=1))
    with open(out / "calibration.csv", "w", newline="") as f:
        w = csv.writer(f)
        steps = len(result["grid"][0]["kl_per_level"])
        w.writerow(["temperature", "kl", "collision_free", "entropy_ratio"] + [f"kl_t{t + 1}" for t in range(steps)] + [f"cf_t{t + 1}" for t in range(steps)])
        for r in result["grid"] + [{"temperature": "targets", **result["targets"]}]:
            w.writerow([r["temperature"], round(r["kl"], 4), round(r["collision_free"], 4), round(r["entropy_ratio"], 4)] + r["kl_per_level"] + r["collision_free_per_level"])
    plt = _plt()
    if plt is not None:
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
        for r in result["grid"]:
            t = range(1, len(r["kl_per_level"]) + 1)
            ax[0].plot(t, r["kl_per_level"], marker="o", label=f"tau {r['temperature']:g}")
            ax[1].plot(t, [100 * v for v in r["collision_free_per_level"]], marker="o")
        tg = result["targets"]
        t = range(1, len(tg["kl_per_level"]) + 1)
        ax[0].plot(t, tg["kl_per_level"], "k--", marker="s", label="targets")
        ax[1].plot(t, [100 * v for v in tg["collision_free_per_level"]], "k--", marker="s")
        ax[0].set(xlabel="level t", ylabel="KL [nats] (paper convention)")
        ax[1].set(xlabel="level t", ylabel="collision-free %")
        ax[0].legend(fontsize=7)
        fig.suptitle(f"calibration on {len(result['scenes'])} validation scenes: tau = {result['temperature']:g}")
        fig.tight_layout()
        fig.savefig(out / "calibration.png", dpi=110)
        plt.close(fig)
    for name in ("card.md", "card.json", "metrics.json", "loss.png"):
        if (run_dir / name).exists() and run_dir.resolve() != out.resolve():
            shutil.copy(run_dir / name, out / name)
    card = out / "card.json"
    if card.exists():
        data = json.loads(card.read_text())
        data["calibration"] = {k: result[k] for k in ("temperature", "grid", "targets", "samples", "seed", "data")} | {"scenes": len(result["scenes"])}
        card.write_text(json.dumps(data, indent=1))
    if (out / "card.md").exists():
        best = next(r for r in result["grid"] if r["temperature"] == result["temperature"])
        one = next((r for r in result["grid"] if r["temperature"] == 1.0), None)
        lines = ["", "## Sampling temperature (`cfu calibrate`)", "",
                 f"tau = {result['temperature']:g}, folded into the output layer: on {len(result['scenes'])} validation scenes "
                 f"({result['samples']} trajectories each, the paper's conventions) mean KL {best['kl']:.3f} nats, collision-free "
                 f"{100 * best['collision_free']:.1f} %, entropy {100 * best['entropy_ratio']:.1f} %"
                 + (f"; at tau 1: {one['kl']:.3f}, {100 * one['collision_free']:.1f} %, {100 * one['entropy_ratio']:.1f} %" if one else "")
                 + f"; the scenes' own targets: {result['targets']['kl']:.3f}, {100 * result['targets']['collision_free']:.1f} %, "
                 f"{100 * result['targets']['entropy_ratio']:.1f} %.", ""]
        with open(out / "card.md", "a") as f:
            f.write("\n".join(lines))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", type=Path, required=True, help="a training run's checkpoint (e.g. runs/x/best.pt)")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="the data set folder(s) it was trained on (their validation scenes are used)")
    p.add_argument("--out", type=Path, required=True, help="folder for the calibrated checkpoint (best.pt), the results and the card")
    p.add_argument("--temperatures", default=",".join(f"{t:g}" for t in DEFAULT_TEMPERATURES), help="comma-separated grid (default: %(default)s)")
    p.add_argument("--scenes", type=int, default=24, help="validation scenes (default: %(default)s)")
    p.add_argument("--samples", type=int, default=20_000, help="trajectories per scene and temperature (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)


def run(args: argparse.Namespace) -> int:
    import torch

    try:
        temps = tuple(float(t) for t in args.temperatures.split(",") if t.strip())
    except ValueError as exc:
        raise TrainingError(f"--temperatures {args.temperatures!r}: not a comma-separated list of numbers") from exc
    if args.scenes < 1 or args.samples < 1:
        raise TrainingError("--scenes and --samples must be at least 1")
    result = calibrate(args.model, args.data, temps, args.scenes, args.samples, args.seed, args.threads)
    ckpt = torch.load(args.model, map_location="cpu", weights_only=True)
    _write(args.out, args.model.parent, ckpt, result)
    print(json.dumps({"temperature": result["temperature"], "grid": [{k: r[k] for k in ("temperature", "kl", "collision_free", "entropy_ratio")} for r in result["grid"]]}, indent=1))
    return 0
