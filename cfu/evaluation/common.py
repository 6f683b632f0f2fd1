"""Shared pieces of the evaluation suite: evaluation maps and seeds, the LiDARs, the model's
identity and training data, sampler construction, collision checks, resumable result files."""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..dynamics import BicycleParams
from ..envs import Environment
from ..errors import EvaluationError
from ..perception import LidarSpec, LocalMap, LocalMapSpec, build_local_map
from ..samplers import (
    CallablePolicy,
    FieldPolicy,
    GaussianSampler,
    NLNSampler,
    PolicySampler,
    SampleRequest,
    TablePolicy,
    cuniform_sampler,
)
from ..supervision.config import SupervisionConfig

__all__ = [
    "EVAL_SEED",
    "FAMILIES",
    "LIDARS",
    "SAMPLERS",
    "SCENE_SAMPLERS",
    "SCENE_SUPERVISION",
    "ModelInfo",
    "model_info",
    "family_label",
    "family_environment",
    "barn_grid_indices",
    "SamplerSet",
    "load_cfu_sampler",
    "resolve_model",
    "torch_cfu_policy",
    "scene_local_map",
    "sample_poses",
    "ResultStore",
    "rollout_collides",
    "digest",
]

F32 = np.float32

#: Seed of every evaluation map and pose. Training data sets use seeds 0 and 1
#: (``environment(kind, index, seed)`` draws from ``default_rng([seed, index])``), so evaluation
#: environments are never training environments.
EVAL_SEED = 1000

#: Map families of the evaluation: the paper's polygons, BARN (generated, or the real grids with
#: ``--barn-dir``) and indoor floors (rooms, corridors, doors, furniture).
FAMILIES = ("polygon", "barn", "indoor")

#: The LiDARs a scene can be perceived with: the reference's training set-up and the one of the
#: reference's navigation experiments (and of this project's data sets and runtime).
LIDARS: dict[str, LidarSpec] = {
    "reference": LidarSpec(n_beams=180, max_range_m=3.0),
    "navigation": LidarSpec(n_beams=720, max_range_m=4.0),
}

#: Samplers that do not depend on the scene, and those built from each scene's own supervision:
#: ``targets`` is the CFU supervision table (what the network imitates) followed continuously
#: with the exact dynamics; the others the same with the supervision changed as named:
#: ``targets-max`` the reference's arbitrary max flow, ``targets-states`` graph arcs checked at
#: their states only (no swept-segment edge checks), ``targets-ref`` both (the reference's own).
SAMPLERS = ("cfu", "c-uniform", "mppi", "log-mppi")
SCENE_SUPERVISION: dict[str, dict[str, Any]] = {"targets": {}, "targets-max": {"flow": "max"}, "targets-states": {"check_edges": False},
                     "targets-ref": {"flow": "max", "check_edges": False}}
SCENE_SAMPLERS = tuple(SCENE_SUPERVISION)


def digest(*parts: object, n: int = 8) -> str:
    """A short stable hex digest of ``parts`` (bytes, arrays, or anything with a stable ``repr``)."""
    h = hashlib.sha1()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p).tobytes())
            h.update(str((p.dtype, p.shape)).encode())
        elif isinstance(p, bytes):
            h.update(p)
        else:
            h.update(repr(p).encode())
    return h.hexdigest()[:n]


# -- the model under evaluation ----------------------------------------------------------------


@dataclass(frozen=True)
class ModelInfo:
    """A CFU model (checkpoint or exported folder), a digest of its weights, and the settings of
    the data sets it was trained on (from its ``card.json``; empty when there is no card)."""

    path: str
    digest: str
    data_settings: tuple[dict, ...] = field(default=(), hash=False, compare=False)

    def check_eval_seed(self) -> None:
        """An :class:`EvaluationError` if the model was trained on the evaluation environments."""
        for s in self.data_settings:
            if s.get("seed") == EVAL_SEED and not s.get("barn_dir"):
                raise EvaluationError(f"{self.path} was trained on environments of seed {EVAL_SEED}, the evaluation seed")

    def real_barn_training(self) -> list[tuple[int, int]]:
        """``(n_envs, seed)`` of every training data set built from the real BARN grids; unknown
        (no card) counts as the default build, 300 grids with seed 0."""
        if not self.data_settings:
            return [(300, 0)]
        return [(int(s.get("n_envs", 300)), int(s.get("seed", 0))) for s in self.data_settings if s.get("barn_dir")]


@lru_cache(maxsize=4)
def model_info(model: str) -> ModelInfo:
    """Identity and training data of a model given as a ``.pt`` checkpoint or an exported folder."""
    path = Path(model)
    weights = [path / n for n in ("field.onnx", "policy.onnx") if (path / n).exists()][:1] if path.is_dir() else [path]
    if not weights or not weights[0].exists():
        raise EvaluationError(f"{model}: no CFU model there (a .pt checkpoint or a folder with field.onnx / policy.onnx)")
    card = (path if path.is_dir() else path.parent) / "card.json"
    settings: tuple[dict, ...] = ()
    if card.exists():
        data = json.loads(card.read_text()).get("data", {}).get("settings", [])
        settings = tuple(data if isinstance(data, list) else [data])
    return ModelInfo(str(model), digest(weights[0].read_bytes(), n=10), settings)


def resolve_model(model: str | Path | None) -> ModelInfo | None:
    """The model under evaluation: ``model`` (a checkpoint or an exported folder), else the
    shipped one when it is there (None when it is not); its evaluation seed is checked."""
    info: ModelInfo | None
    if model:
        info = model_info(str(model))
    else:
        from ..inference import default_model_dir

        d = default_model_dir()
        info = model_info(str(d)) if (d / "field.onnx").exists() or (d / "policy.onnx").exists() else None
    if info is not None:
        info.check_eval_seed()
    return info


# -- evaluation environments -------------------------------------------------------------------


def family_label(family: str, barn_dir: str | None) -> str:
    """The family's name in result keys and tables (``barn-real`` for the real BARN grids)."""
    if family not in FAMILIES:
        raise EvaluationError(f"unknown map family {family!r}; choose from {', '.join(FAMILIES)}")
    return "barn-real" if family == "barn" and barn_dir else family


def barn_grid_indices(barn_dir: str, model: ModelInfo | None) -> list[int]:
    """The real BARN grids (``grid_<i>.npy``) the model never saw in training: every grid of
    ``barn_dir`` except the train and validation splits of each real-BARN data set it was
    trained on (:func:`cfu.dataset.split_of`)."""
    from ..dataset import split_of

    folder = Path(barn_dir)
    found = sorted(int(p.stem.split("_", 1)[1]) for p in folder.glob("grid_*.npy") if p.stem.split("_", 1)[1].isdigit())
    if not found:
        raise EvaluationError(f"--barn-dir {barn_dir}: no grid_<i>.npy files there")
    trained = model.real_barn_training() if model is not None else []
    held_out = [i for i in found if all(i >= n or split_of(i, n, seed) == "test" for n, seed in trained)]
    if not held_out:
        assert model is not None  # without a model no grid was used
        raise EvaluationError(f"--barn-dir {barn_dir}: every grid was used to train {model.path}")
    return held_out


@lru_cache(maxsize=32)
def family_environment(family: str, index: int, barn_dir: str | None = None) -> Environment:
    """Evaluation environment ``index`` of a family (seed :data:`EVAL_SEED`); with ``barn_dir``,
    ``barn`` means the real grid ``grid_<index>.npy``."""
    from ..envs import barn_env_from_grid
    from ..envs_cli import environment

    if family == "barn" and barn_dir:
        path = Path(barn_dir) / f"grid_{index}.npy"
        if not path.exists():
            raise EvaluationError(f"{path}: no such BARN grid")
        return barn_env_from_grid(np.load(path, allow_pickle=False), f"barn_real_{index:03d}")
    return environment(family, index, EVAL_SEED)


# -- samplers ----------------------------------------------------------------------------------


def load_cfu_sampler(model: str | Path, params: BicycleParams, threads: int = 1, fast: bool = False) -> Any:
    """The CFU sampler from a checkpoint (``.pt``, torch) or an exported model folder
    (``field.onnx`` via onnxruntime; else ``policy.onnx``): a :class:`PolicySampler`. ``fast``
    (the navigation sweeps): where the folder has the field table graph and the compiled path runs,
    the robot's :class:`cfu.inference.TableSampler` instead (the same network and distribution;
    only ``sample`` is used)."""
    model = Path(model)
    if model.is_dir():
        from ..inference import SessionConfig, TableSampler, compiled_sampler_graph, make_session, onnx_field_sampler

        cfg = SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=threads)
        graph = compiled_sampler_graph(model) if fast else None
        if graph is not None:
            return TableSampler(make_session(graph, cfg), params, 0)
        if (model / "field.onnx").exists():
            return onnx_field_sampler(make_session(model / "field.onnx", cfg), params)
        info = make_session(model / "policy.onnx", cfg)
        meta = info.metadata
        assert meta is not None, f"{model / 'policy.onnx'}: no metadata"
        # (s: the encoded map, an array here; CallablePolicy keeps it opaque)
        policy = CallablePolicy(lambda sdf: np.ascontiguousarray(sdf, F32)[None], lambda s, poses: info.run({"sdf": s, "states": np.ascontiguousarray(poses, F32)})[0], len(meta.action_bins_rad))  # type: ignore[dict-item]
        return PolicySampler(policy, np.asarray(meta.action_bins_rad, F32), params, name="cfu")
    import torch

    from ..train import load_checkpoint

    torch.set_num_threads(threads)
    net, ckpt = load_checkpoint(model)
    return PolicySampler(torch_cfu_policy(net), SupervisionConfig(**ckpt["supervision"]).actions_rad, params, name="cfu")


def torch_cfu_policy(net, temperature: float = 1.0):
    """The policy of a torch :class:`cfu.model.CFUSampler` (either head), sampling
    ``softmax(logits / temperature)``."""
    import torch

    def tensor(a: np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(a, F32))

    if net.config.head == "field":

        def field_fn(sdf: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return (net.field_table(net.encode(tensor(sdf)[None]))[0] / temperature).numpy()  # logits

        return FieldPolicy(field_fn, net.config)

    def encode(sdf: np.ndarray):
        with torch.no_grad():
            return net.encode(tensor(sdf)[None])

    def probs(ctx, poses: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return torch.softmax(net.logits(ctx, tensor(poses)) / temperature, dim=-1).numpy()

    return CallablePolicy(encode, probs, net.config.n_actions)


@dataclass
class SamplerSet:
    """The samplers of the sampler experiments, at one dynamics configuration."""

    config: SupervisionConfig
    cfu_model: str | Path | None
    sigma_steer_rad: float = 0.1
    threads: int = 1

    @property
    def params(self) -> BicycleParams:
        c = self.config
        return BicycleParams(wheelbase_m=c.wheelbase_m, max_steer_rad=c.max_steer_rad, max_speed_mps=max(5.0, c.speed_mps))

    def build(self, names: Iterable[str]) -> dict[str, object]:
        """The scene-independent samplers among ``names`` (``cfu`` only with a model)."""
        params = self.params
        out: dict[str, object] = {}
        for name in names:
            if name in SCENE_SAMPLERS:
                continue  # built per scene (for_scene)
            if name == "cfu":
                if self.cfu_model is None:
                    continue
                out[name] = load_cfu_sampler(self.cfu_model, params, self.threads)
            elif name == "c-uniform":
                # C-Uniform is recomputed for every dynamics configuration (as the paper retrains it).
                out[name] = cuniform_sampler(params, self.config)
            elif name == "mppi":
                out[name] = GaussianSampler(params, (0.0, self.sigma_steer_rad))
            elif name == "log-mppi":
                out[name] = NLNSampler(params, (0.0, self.sigma_steer_rad))
            else:
                raise EvaluationError(f"unknown sampler {name!r}; choose from {', '.join(SAMPLERS + SCENE_SAMPLERS)}")
        return out

    def for_scene(self, names: Iterable[str], table, local_map: LocalMap) -> dict[str, PolicySampler]:
        """The scene's own supervision samplers among ``names`` (:data:`SCENE_SUPERVISION`):
        ``targets`` follows ``table`` (this scene's CFU policy at :attr:`config`); the others
        supervise the scene again with the named changes (or reuse ``table`` when they change
        nothing of :attr:`config`)."""
        from dataclasses import replace

        from ..supervision.pipeline import supervise

        out: dict[str, PolicySampler] = {}
        for name in names:
            changes = SCENE_SUPERVISION.get(name)
            if changes is None:
                continue
            cfg = replace(self.config, **changes)
            t = table if cfg == self.config else supervise(cfg, local_map.sdf, local_map.geometry).table
            out[name] = PolicySampler(TablePolicy(t), self.config.actions_rad, self.params, name=name)
        return out


def scene_local_map(occupancy: np.ndarray, spec: LocalMapSpec = LocalMapSpec()) -> LocalMap:
    return build_local_map(occupancy, spec)


def sample_poses(sampler, local_map: LocalMap, config: SupervisionConfig, k: int, rng: np.random.Generator, speed: float | None = None, dt: float | None = None, steps: int | None = None) -> np.ndarray:
    """``(K, T + 1, 3)`` poses of ``k`` sampled trajectories at fixed speed (steering only)."""
    req = SampleRequest(speed if speed is not None else config.speed_mps, dt if dt is not None else config.dt_s, steps if steps is not None else config.steps, local_map, np.zeros((steps or config.steps, 2), F32))
    return sampler.sample(req, k, rng).states[..., :3]


#: The paper's collision test (the authors' uniformity script): a point collides when it is off
#: the local map or its nearest cell's SDF is below ``-(0.05 + 0.001)`` m.
PAPER_COLLISION_SDF_M = -(0.05 + 0.001)
COLLISION_CONVENTIONS = ("paper", "strict")


def rollout_collides(local_map: LocalMap, poses: np.ndarray, convention: str = "paper", points_per_segment: int = 10) -> np.ndarray:
    """``(K, T)`` whether each step's segment collides: its end state and ``points_per_segment``
    interpolated points (the start state counts with the first segment).

    ``"paper"``: off the local map, or nearest-cell SDF < -0.051 m (the authors' script).
    ``"strict"``: off the local map, or bilinear SDF <= 0 (the robot's point touches an obstacle).
    """
    from ..grid import bilinear, nearest

    if convention not in COLLISION_CONVENTIONS:
        raise ValueError(f"unknown collision convention {convention!r}; choose from {COLLISION_CONVENTIONS}")
    frac = (np.arange(0, points_per_segment + 1, dtype=F32) / F32(points_per_segment))[:, None]
    a = poses[:, :-1, None, :2]
    b = poses[:, 1:, None, :2]
    pts = a + (b - a) * frac  # (K, T, P + 1, 2): both ends and the points between
    x0, x1, y0, y1 = local_map.geometry.extent_m
    off = (pts[..., 0] < x0) | (pts[..., 0] >= x1) | (pts[..., 1] < y0) | (pts[..., 1] >= y1)
    if convention == "paper":
        bad = nearest(local_map.sdf, local_map.geometry, pts, outside=np.inf) < PAPER_COLLISION_SDF_M
    else:
        bad = bilinear(local_map.sdf, local_map.geometry, pts) <= 0.0
    return (off | bad).any(axis=-1)


class ResultStore:
    """Append-only JSON-lines results keyed by ``key``: a rerun skips what is done (the last row
    written for a key wins, so a row redone under other settings replaces the old one)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rows: dict[str, dict] = {}
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                if line.strip():
                    try:
                        row = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a torn last line from an interrupted run
                    self.rows[row["key"]] = row

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def done(self, key: str, expect: dict | None = None) -> bool:
        """Whether ``key`` has a row whose fields match ``expect`` (the settings it depends on)."""
        row = self.rows.get(key)
        return row is not None and all(row.get(k) == v for k, v in (expect or {}).items())

    def add(self, row: dict) -> None:
        self.rows[row["key"]] = row
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def select(self, keys: Iterable[str] | None) -> list[dict]:
        """The rows of ``keys`` that exist (all rows for ``None``)."""
        if keys is None:
            return list(self.rows.values())
        return [self.rows[k] for k in keys if k in self.rows]

    def __iter__(self) -> Iterator[dict]:
        return iter(self.rows.values())


def nan_to_none(value):
    """``value`` with NaN floats (also nested in lists and dicts) replaced by None, for JSON."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [nan_to_none(v) for v in value]
    return value
