"""``cfu train``: fit the CFU sampler to the max-flow supervision.

Loss: ``KL(target || prediction)`` per supervised state. Adam (lr 3e-4, weight decay 1e-4),
ReduceLROnPlateau (factor 0.3, patience 2), early stopping (patience 5) on the validation KL
(on ``KL + lambda * leak`` with the leak term below),
up to 100 epochs or a wall-clock budget. A step draws ``scenes_per_batch`` scenes (one U-Net pass
each) and their supervised states: all of them for the field head, whose per-state cost is a
lookup, ``batch_states / scenes_per_batch`` of them for the MLP head (the paper's batch of 450
states). The start state carries ``start_copies`` extra copies (the reference adds 100 Gaussian
copies, sigma = threshold / 6): jittered inputs for the MLP head, an equivalent row weight for the
field head, whose lookup maps every such copy to the start cell.

``leak_weight`` (lambda, default 0 = the paper's loss) adds ``lambda * sum_{a: target(a) = 0} q(a)``
per state: the mass the prediction leaks onto steering bins its target gives none. Forward KL does
not charge that mass at all, yet the paper's uniformity KL charges every sampled cell outside the
safe level set at ``ln(1 / 1e-9)`` ~ 20.7 nats per unit mass, and such bins lead into dead ends.
With ``lambda > 0`` early stopping and the best checkpoint follow the validation objective
``KL + lambda * leak``.

Outputs in ``--out``: ``last.pt`` (resume point), ``best.pt``, ``metrics.json``, ``loss.png`` and
``card.md`` / ``card.json`` (data, seeds, configuration, metrics, commit).
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .configuration import from_mapping
from .errors import TrainingError
from .machine import describe, git_commit
from .progress import progress
from .supervision.config import Discretisation, SupervisionConfig
from .supervision.shards import SceneRecord

if TYPE_CHECKING:
    import torch

    from .model import CFUSampler, ModelConfig
    from .perception import LocalMapSpec

__all__ = ["TrainConfig", "SceneTensors", "train", "load_checkpoint", "add_arguments", "run"]


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "field-small"
    epochs: int = field(default=100, metadata={"range": (1, 10_000)})
    patience: int = field(default=5, metadata={"range": (1, 1000)})
    lr: float = field(default=3e-4, metadata={"range": (0.0, 1.0)})
    weight_decay: float = field(default=1e-4, metadata={"range": (0.0, 1.0)})
    plateau_factor: float = field(default=0.3, metadata={"range": (0.0, 1.0)})
    plateau_patience: int = field(default=2, metadata={"range": (0, 1000)})
    scenes_per_batch: int = field(default=4, metadata={"range": (1, 1024)})
    batch_states: int = field(default=450, metadata={"range": (2, 10**7)})
    start_copies: int = field(default=100, metadata={"range": (0, 10**6)})
    seed: int = 0
    threads: int = field(default=0, metadata={"range": (0, 1024)})  # 0 = all cores
    max_minutes: float = field(default=0.0, metadata={"range": (0.0, None)})  # 0 = no budget
    max_train_scenes: int = field(default=0, metadata={"range": (0, None)})  # 0 = all
    leak_weight: float = field(default=0.0, metadata={"range": (0.0, 1000.0)})  # lambda of the leak term (module doc)
    init: str = ""  # fine-tune: start from this checkpoint's weights (same model), fresh optimiser


class SceneTensors:
    """Supervised scenes as flat arrays: SDFs ``(S, H, W)``, states ``(N, 3)``, targets ``(N, A)``."""

    def __init__(self, records: list[SceneRecord], supervision: SupervisionConfig, resolution_m: float = 0.05):
        from .grid import signed_distance

        if not records:
            raise ValueError("no scenes")
        disc = Discretisation.for_config(supervision)
        self.keys = [r.key for r in records]
        self.sdf = np.stack([signed_distance(r.occupancy, resolution_m) for r in records]).astype(np.float32)
        self.offsets = np.concatenate([[0], np.cumsum([len(r.policy_cells) for r in records])]).astype(np.int64)
        self.states = disc.centre(np.concatenate([r.policy_cells for r in records]).astype(np.int64))
        self.level = np.concatenate([r.policy_level for r in records]).astype(np.int64)
        self.targets = np.concatenate([r.policy_probs for r in records]).astype(np.float16)
        self.start_row = np.array([self.offsets[i] + int(np.flatnonzero(r.policy_level == 0)[0]) for i, r in enumerate(records)])
        self.n_levels = int(self.level.max()) + 1

    def __len__(self) -> int:
        return len(self.keys)

    def rows(self, scene: int) -> slice:
        return slice(int(self.offsets[scene]), int(self.offsets[scene + 1]))


def _kl_rows(log_q, target):
    """Per-row KL(target || q) in nats."""
    import torch

    p = target
    return (torch.where(p > 0, p * (torch.log(p.clamp_min(1e-12)) - log_q), torch.zeros_like(p))).sum(dim=1)


def _leak_rows(log_q, target):
    """Per-row mass of q on the bins the target gives none."""
    import torch

    return torch.where(target > 0, torch.zeros_like(log_q), log_q.exp()).sum(dim=1)


def _batch(data: SceneTensors, scenes: np.ndarray, cfg: TrainConfig, head: str, thresholds, rng: np.random.Generator):
    """States, targets, weights and the scene index of each state for one step."""
    states, targets, weights, batch = [], [], [], []
    per_scene = max(2, cfg.batch_states // len(scenes))
    for b, s in enumerate(scenes):
        sl = data.rows(int(s))
        idx = np.arange(sl.start, sl.stop)
        w = np.ones(len(idx), np.float32)
        if head == "mlp":
            idx = rng.choice(idx, size=min(per_scene, len(idx)), replace=False)
            w = np.ones(len(idx), np.float32)
            if cfg.start_copies:
                start = data.start_row[s]
                jitter = rng.normal(0.0, 1.0, (cfg.start_copies, 3)) * (np.asarray(thresholds) / 6.0)
                states.append((data.states[start] + jitter).astype(np.float32))
                targets.append(np.repeat(data.targets[start : start + 1], cfg.start_copies, axis=0))
                weights.append(np.ones(cfg.start_copies, np.float32))
                batch.append(np.full(cfg.start_copies, b))
        else:
            w[data.start_row[s] - sl.start] += cfg.start_copies
        states.append(data.states[idx])
        targets.append(data.targets[idx])
        weights.append(w)
        batch.append(np.full(len(idx), b))
    return (np.concatenate(states), np.concatenate(targets).astype(np.float32), np.concatenate(weights), np.concatenate(batch))


def evaluate_kl(model, data: SceneTensors, scenes_per_pass: int = 8, leak_weight: float = 0.0) -> dict:
    """Validation KL and leak (:func:`_leak_rows`): means over all rows, and per level; with
    ``leak_weight``, ``objective = kl + leak_weight * leak``."""
    import torch

    model.eval()
    total = np.zeros(data.n_levels)
    leak = np.zeros(data.n_levels)
    count = np.zeros(data.n_levels)
    with torch.no_grad():
        for s0 in range(0, len(data), scenes_per_pass):
            scenes = np.arange(s0, min(len(data), s0 + scenes_per_pass))
            ctx = model.encode(torch.from_numpy(data.sdf[scenes]))
            for b, s in enumerate(scenes):
                sl = data.rows(int(s))
                st = torch.from_numpy(data.states[sl])
                logq = model.log_probs(model.select(ctx, b), st)
                target = torch.from_numpy(data.targets[sl].astype(np.float32))
                lv = data.level[sl]
                np.add.at(total, lv, _kl_rows(logq, target).numpy())
                np.add.at(leak, lv, _leak_rows(logq, target).numpy())
                np.add.at(count, lv, 1)
    n = np.maximum(count, 1)
    kl, mean_leak = float(total.sum() / n.sum()), float(leak.sum() / n.sum())
    return {"kl": kl, "kl_per_level": [round(v, 5) for v in (total / n).tolist()], "leak": round(mean_leak, 5),
            "leak_per_level": [round(v, 5) for v in (leak / n).tolist()], "objective": kl + leak_weight * mean_leak, "rows": int(count.sum())}


def machine() -> dict:
    import torch

    return {**describe(), "torch": torch.__version__}


def load_checkpoint(path: str | Path):
    """A trained sampler from a checkpoint: ``(model in eval mode, checkpoint dict)``."""
    import torch

    from .model import CFUSampler, ModelConfig

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)  # never runs code from a file
    except pickle.UnpicklingError as exc:
        raise ValueError(f"{path}: not a plain weights checkpoint (it holds objects torch refuses to load safely: {str(exc).splitlines()[-1][:200]})") from exc
    for key in ("model_config", "state_dict", "supervision"):
        if key not in ckpt:
            raise ValueError(f"{path}: not a CFU checkpoint (missing '{key}')")
    model = CFUSampler(ModelConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model, ckpt


def data_sources(data_dirs) -> tuple[list[Path], SupervisionConfig, LocalMapSpec, list[dict]]:
    """The data sets' folders, their (common) supervision settings and local-map spec, and their
    settings: one or more ``cfu dataset`` folders built with the same supervision and local map
    (their sources, LiDARs and maps may differ). The local map travels from the manifest into the
    model configuration and the export metadata, so a data set at another resolution trains and
    exports consistently."""
    from .configuration import from_mapping
    from .perception import LocalMapSpec

    dirs = [Path(d) for d in ([data_dirs] if isinstance(data_dirs, (str, Path)) else data_dirs)]
    if not dirs:
        raise TrainingError("no data set given")
    settings = []
    for d in dirs:
        try:
            settings.append(json.loads((d / "manifest.json").read_text())["settings"])
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise TrainingError(f"{d}: not a data set ({exc})") from exc
    sup = settings[0]["supervision"]
    spec = settings[0]["scene"]["local_map"]
    for d, st in zip(dirs[1:], settings[1:]):
        if st["supervision"] != sup:
            raise TrainingError(f"{d}: built with other supervision settings than {dirs[0]}")
        if st["scene"]["local_map"] != spec:
            raise TrainingError(f"{d}: built with another local map ({st['scene']['local_map']}) than {dirs[0]} ({spec})")
    return dirs, SupervisionConfig(**sup), from_mapping(LocalMapSpec, spec, "scene.local_map"), settings


def train(data_dir, out: Path, cfg: TrainConfig, model_overrides: dict | None = None, log=print) -> dict:
    """Train (or resume) into ``out`` on one or more data sets; returns the final metrics."""
    import torch

    out.mkdir(parents=True, exist_ok=True)
    dirs, supervision, local_map, settings = data_sources(data_dir)
    mcfg = _model_config(cfg, supervision, local_map, model_overrides)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    # Weights that decay into the subnormal range slow CPU kernels ~30x (export zeroes any left).
    torch.set_flush_denormal(True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    train_data, val_data = _load_scenes(dirs, cfg, supervision, local_map.resolution_m, log)
    run = _Run.start(cfg, mcfg, supervision, dirs, settings)
    last = out / "last.pt"
    if last.exists():
        rng = run.resume(last, log)
    elif cfg.init:
        run.init_weights(log)

    t_start = time.perf_counter() - run.state["seconds"]
    stop_reason = None
    while stop_reason is None and run.state["epoch"] < cfg.epochs:
        epoch = run.state["epoch"]
        train_loss = _train_epoch(run, train_data, rng)
        val = evaluate_kl(run.model, val_data, leak_weight=cfg.leak_weight)
        run.sched.step(val["objective"])
        run.state["seconds"] = time.perf_counter() - t_start
        record = {"epoch": epoch, "train_loss": train_loss, **val, "lr": run.opt.param_groups[0]["lr"],
                  "seconds": round(run.state["seconds"], 1)}
        run.state["history"].append(record)
        log(f"epoch {epoch}: train {record['train_loss']:.4f}  val KL {val['kl']:.4f}  leak {val['leak']:.4f}  "
            f"lr {record['lr']:.2e}  {record['seconds']:.0f} s")
        run.state["epoch"] = epoch + 1
        _keep_best(run, val["objective"], record, out / "best.pt")
        run.save(last, record)
        _write_metrics(out, run.state, mcfg, cfg)
        stop_reason = _stop_reason(run.state, cfg)
    summary = _summary(run, stop_reason or "epochs", train_data, val_data)
    _write_card(out, summary)
    return summary


def _model_config(cfg: TrainConfig, supervision: SupervisionConfig, local_map: LocalMapSpec, overrides: dict | None):
    """The preset's model configuration with the data's actions, cells and local map (and ``overrides``)."""
    from .model import PRESETS

    if cfg.preset not in PRESETS:
        raise TrainingError(f"unknown preset {cfg.preset!r}; choose from {sorted(PRESETS)}")
    return replace(PRESETS[cfg.preset], n_actions=supervision.n_actions, cell_xy_m=supervision.cell_xy_m,
                   map_size=local_map.size_cells, map_resolution_m=local_map.resolution_m, **(overrides or {}))


def _load_scenes(dirs: list[Path], cfg: TrainConfig, supervision: SupervisionConfig, resolution_m: float,
                 log) -> tuple[SceneTensors, SceneTensors]:
    """The training scenes (at most ``max_train_scenes``) and the validation scenes of all data sets."""
    from .dataset import load_split

    t_load = time.perf_counter()
    train_records = [r for d in dirs for r in load_split(d, "train")]
    if cfg.max_train_scenes:
        train_records = train_records[: cfg.max_train_scenes]
    val_records = [r for d in dirs for r in load_split(d, "val")]
    if not train_records or not val_records:
        raise TrainingError(f"{', '.join(map(str, dirs))}: {len(train_records)} training and {len(val_records)} validation scenes; "
                            "build more environments (the split is 80/10/10 by environment)")
    train_data = SceneTensors(train_records, supervision, resolution_m)
    val_data = SceneTensors(val_records, supervision, resolution_m)
    log(f"data: {len(train_data)} train / {len(val_data)} val scenes, {len(train_data.states)} train states "
        f"({time.perf_counter() - t_load:.1f} s)")
    return train_data, val_data


@dataclass
class _Run:
    """One training run's model, optimiser, schedule and progress (``state``), and what a
    checkpoint records with them: the steps of :func:`train` share it."""

    cfg: TrainConfig
    mcfg: ModelConfig
    supervision: SupervisionConfig
    dirs: list[Path]
    settings: list[dict]
    model: CFUSampler
    opt: torch.optim.Adam
    sched: torch.optim.lr_scheduler.ReduceLROnPlateau
    state: dict

    @staticmethod
    def start(cfg: TrainConfig, mcfg, supervision: SupervisionConfig, dirs: list[Path], settings: list[dict]) -> _Run:
        """A fresh model (initialised from torch's generator), Adam and ReduceLROnPlateau, at epoch 0."""
        import torch

        from .model import CFUSampler

        model = CFUSampler(mcfg)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        plateau = torch.optim.lr_scheduler.ReduceLROnPlateau
        sched = plateau(opt, factor=cfg.plateau_factor, patience=cfg.plateau_patience)
        state = {"epoch": 0, "best_kl": math.inf, "best_epoch": -1, "history": [], "seconds": 0.0, "bad_epochs": 0}
        return _Run(cfg, mcfg, supervision, dirs, settings, model, opt, sched, state)

    def resume(self, last: Path, log) -> np.random.Generator:
        """Continue from the checkpoint ``last`` of the same configuration (the budget aside);
        returns the batch generator of the epoch it resumes at (torch's is reseeded the same way)."""
        import torch

        cfg = self.cfg
        ckpt = torch.load(last, map_location="cpu", weights_only=True)
        budget = ("epochs", "max_minutes", "threads")  # may change between runs
        stored = {**asdict(TrainConfig()), **ckpt["train_config"]}  # fields added since take their defaults
        same = {k: v for k, v in asdict(cfg).items() if k not in budget} == {k: v for k, v in stored.items() if k not in budget}
        if ckpt["model_config"] != self.mcfg.to_dict() or not same:
            raise TrainingError(f"{last} was trained with another configuration; use another --out")
        self.model.load_state_dict(ckpt["state_dict"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        self.state = ckpt["state"]
        rng = np.random.default_rng(cfg.seed + 1000 * self.state["epoch"])
        torch.manual_seed(cfg.seed + 1000 * self.state["epoch"])
        log(f"resumed from {last} at epoch {self.state['epoch']}")
        return rng

    def init_weights(self, log) -> None:
        """Fine-tune: the weights of the checkpoint ``cfg.init`` (the same model); a fresh optimiser and schedule."""
        import torch

        cfg = self.cfg
        try:
            init = torch.load(cfg.init, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, pickle.UnpicklingError) as exc:
            raise TrainingError(f"--init {cfg.init}: not a readable checkpoint ({exc})") from exc
        if init.get("model_config") != self.mcfg.to_dict():
            raise TrainingError(f"--init {cfg.init}: its model configuration differs from this run's ({cfg.preset} with the data's settings)")
        self.model.load_state_dict(init["state_dict"])
        log(f"initialised from {cfg.init} (weights only; a fresh optimiser and schedule)")

    def save(self, path: Path, metrics: dict) -> None:
        """A checkpoint at ``path``, written beside it and renamed into place (never half a file)."""
        import torch

        torch.save(
            {
                "model_config": self.mcfg.to_dict(),
                "state_dict": self.model.state_dict(),
                "optimizer": self.opt.state_dict(),
                "scheduler": self.sched.state_dict(),
                "train_config": asdict(self.cfg),
                "supervision": asdict(self.supervision),
                "data": {"dirs": [str(d) for d in self.dirs], "settings": self.settings},
                "state": self.state,
                "metrics": metrics,
            },
            path.with_suffix(".tmp"),
        )
        path.with_suffix(".tmp").replace(path)


def _train_epoch(run: _Run, data: SceneTensors, rng: np.random.Generator) -> float:
    """One pass over the training scenes in a random order, ``scenes_per_batch`` per step; the mean
    step loss (the row-weighted KL, plus ``leak_weight`` x the leak)."""
    import torch

    cfg, model = run.cfg, run.model
    model.train()
    order = rng.permutation(len(data))
    batches = [order[i : i + cfg.scenes_per_batch] for i in range(0, len(order), cfg.scenes_per_batch)]
    losses = []
    for scenes in progress(batches, desc=f"epoch {run.state['epoch']}", disable=None):
        st, tg, w, b = _batch(data, scenes, cfg, run.mcfg.head, run.supervision.thresholds, rng)
        ctx = model.encode(torch.from_numpy(data.sdf[scenes]))
        logq = model.log_probs(ctx, torch.from_numpy(st), torch.from_numpy(b))
        wt = torch.from_numpy(w)
        target = torch.from_numpy(tg)
        per_row = _kl_rows(logq, target)
        if cfg.leak_weight:
            per_row = per_row + cfg.leak_weight * _leak_rows(logq, target)
        loss = (per_row * wt).sum() / wt.sum()
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        run.opt.step()
        losses.append(float(loss.detach()))
    return float(np.mean(losses))


def _keep_best(run: _Run, objective: float, record: dict, best_path: Path) -> None:
    """Save ``best_path`` when the validation objective improved on the best by more than 1e-5;
    otherwise count a bad epoch (for early stopping)."""
    state = run.state
    # (``best_kl`` holds the best objective: the KL itself when the leak weight is 0; the key is kept so runs resume.)
    if objective < state["best_kl"] - 1e-5:
        state["best_kl"], state["best_epoch"], state["bad_epochs"] = objective, record["epoch"], 0
        run.save(best_path, record)
    else:
        state["bad_epochs"] += 1


def _stop_reason(state: dict, cfg: TrainConfig) -> str | None:
    """Why training stops after this epoch (None: it goes on, up to ``cfg.epochs``)."""
    if state["bad_epochs"] >= cfg.patience:
        return "early stopping"
    if cfg.max_minutes and state["seconds"] > 60 * cfg.max_minutes:
        return "time budget"
    return None


def _summary(run: _Run, stop_reason: str, train_data: SceneTensors, val_data: SceneTensors) -> dict:
    """The run's card: how it stopped, its best validation metrics, its configuration, data, commit and machine."""
    from .model import count_parameters

    state = run.state
    best = state["history"][state["best_epoch"]] if state["best_epoch"] >= 0 else {}
    return {
        "stop_reason": stop_reason,
        "epochs": state["epoch"],
        "best_epoch": state["best_epoch"],
        "best_val": best,
        "train_seconds": round(state["seconds"], 1),
        "parameters": count_parameters(run.model),
        "model_config": run.mcfg.to_dict(),
        "train_config": asdict(run.cfg),
        "data": {"dirs": [str(d) for d in run.dirs], "train_scenes": len(train_data), "val_scenes": len(val_data),
                 "settings": run.settings},
        **git_commit(),
        "machine": machine(),
    }


def _write_metrics(out: Path, state: dict, mcfg, cfg: TrainConfig) -> None:
    (out / "metrics.json").write_text(json.dumps({"history": state["history"], "best_epoch": state["best_epoch"]}, indent=1))
    try:
        from .plotting import _plt
    except ImportError:  # pragma: no cover
        return
    plt = _plt()
    h = state["history"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot([r["epoch"] for r in h], [r["train_loss"] for r in h], label="train (weighted KL)")
    ax[0].plot([r["epoch"] for r in h], [r["kl"] for r in h], label="validation KL")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("KL [nats]")
    ax[0].legend()
    if h:
        per = np.array([r["kl_per_level"] for r in h])
        for t in range(per.shape[1]):
            ax[1].plot([r["epoch"] for r in h], per[:, t], label=f"level {t}")
        ax[1].set_xlabel("epoch")
        ax[1].set_ylabel("validation KL per level")
        ax[1].legend(fontsize=7)
    fig.suptitle(f"{cfg.preset} ({mcfg.head} head)")
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=90)
    plt.close(fig)


def _write_card(out: Path, summary: dict) -> None:
    (out / "card.json").write_text(json.dumps(summary, indent=1))
    best = summary["best_val"]
    lines = [
        f"# Training card: {summary['train_config']['preset']}",
        "",
        f"- commit: `{summary['commit']}`{' (uncommitted changes)' if summary['dirty'] else ''}",
        f"- machine: {summary['machine']['cpu']}, {summary['machine']['cores']} cores; torch {summary['machine']['torch']}",
        f"- data: {', '.join(f'`{d}`' for d in summary['data']['dirs'])} ({summary['data']['train_scenes']} train / {summary['data']['val_scenes']} val scenes; "
        f"sources {', '.join(sorted({st['source'] for st in summary['data']['settings']}))}; "
        f"LiDAR {', '.join(sorted({str(st['scene']['lidar']['n_beams']) + ' beams / ' + str(st['scene']['lidar']['max_range_m']) + ' m' for st in summary['data']['settings']}))})",
        f"- parameters: {summary['parameters']:,}",
        f"- stopped: {summary['stop_reason']} after {summary['epochs']} epochs, {summary['train_seconds'] / 60:.1f} min",
        f"- best epoch {summary['best_epoch']}: validation KL {best.get('kl', float('nan')):.4f} nats; per level {best.get('kl_per_level')}",
        "",
        "## Configuration",
        "```json",
        json.dumps({"model": summary["model_config"], "train": summary["train_config"]}, indent=1),
        "```",
    ]
    (out / "card.md").write_text("\n".join(lines) + "\n")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, nargs="+", required=True, help="data set folder(s) (cfu dataset --out), same supervision and local map")
    p.add_argument("--out", type=Path, required=True, help="run folder (re-run to resume)")
    p.add_argument("--preset", default="field-small", help="model preset: paper, mlp-small, field, field-small")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--max-minutes", type=float, default=0.0, help="stop after this wall time (0 = none)")
    p.add_argument("--scenes-per-batch", type=int, default=4)
    p.add_argument("--batch-states", type=int, default=450, help="states per step for the MLP head")
    p.add_argument("--max-train-scenes", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a model field, e.g. field_headings=8")
    p.add_argument("--start-copies", type=int, default=TrainConfig.start_copies, help="extra weight of each scene's start state, in copies (default: %(default)s, the reference's)")
    p.add_argument("--leak-weight", type=float, default=TrainConfig.leak_weight, metavar="LAMBDA",
                   help="add LAMBDA x the predicted mass on bins the target gives none (0 = the paper's KL only; see the module doc)")
    p.add_argument("--init", default="", metavar="CHECKPOINT", help="fine-tune: start from this checkpoint's weights (the same model), e.g. cfu/models/default/checkpoint.pt")


def run(args: argparse.Namespace) -> int:
    from .model import ModelConfig

    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = json.loads(value)
    if overrides:
        from_mapping(ModelConfig, overrides)  # validates names, types and ranges
    cfg = TrainConfig(
        preset=args.preset,
        epochs=args.epochs,
        max_minutes=args.max_minutes,
        scenes_per_batch=args.scenes_per_batch,
        batch_states=args.batch_states,
        max_train_scenes=args.max_train_scenes,
        seed=args.seed,
        threads=args.threads,
        init=str(args.init),
        leak_weight=args.leak_weight,
        start_copies=args.start_copies,
    )
    summary = train(args.data, args.out, cfg, overrides)
    print(json.dumps({k: summary[k] for k in ("stop_reason", "epochs", "best_epoch", "best_val", "train_seconds")}, indent=1))
    return 0
