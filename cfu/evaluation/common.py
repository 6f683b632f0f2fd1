"""Shared pieces of the evaluation suite: sampler construction, scenes, resumable result files."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..dynamics import BicycleParams
from ..perception import LocalMap, LocalMapSpec, build_local_map
from ..samplers import CallablePolicy, FieldPolicy, GaussianSampler, NLNSampler, PolicySampler, SampleRequest, cuniform_sampler
from ..supervision.config import SupervisionConfig

__all__ = [
    "SAMPLERS",
    "SamplerSet",
    "load_cfu_sampler",
    "scene_local_map",
    "ResultStore",
    "rollout_collides",
]

SAMPLERS = ("cfu", "c-uniform", "mppi", "log-mppi")
F32 = np.float32


def load_cfu_sampler(model: str | Path, params: BicycleParams, threads: int = 1) -> PolicySampler:
    """The CFU sampler from a checkpoint (``.pt``, torch) or an exported model folder
    (``field.onnx`` via onnxruntime; else ``policy.onnx``)."""
    model = Path(model)
    if model.is_dir():
        from ..inference import SessionConfig, make_session, onnx_field_sampler

        cfg = SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=threads)
        if (model / "field.onnx").exists():
            return onnx_field_sampler(make_session(model / "field.onnx", cfg), params)
        info = make_session(model / "policy.onnx", cfg)
        meta = info.metadata
        policy = CallablePolicy(lambda sdf: np.ascontiguousarray(sdf, F32)[None], lambda s, poses: info.run({"sdf": s, "states": np.ascontiguousarray(poses, F32)})[0], len(meta.action_bins_rad))
        return PolicySampler(policy, np.asarray(meta.action_bins_rad, F32), params, name="cfu")
    import torch

    from ..train import load_checkpoint

    torch.set_num_threads(threads)
    net, ckpt = load_checkpoint(model)
    sup = SupervisionConfig(**ckpt["supervision"])
    if net.config.head == "field":

        def field_fn(sdf: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return net.field_table(net.encode(torch.from_numpy(np.ascontiguousarray(sdf, F32))[None]))[0].numpy()  # logits

        policy = FieldPolicy(field_fn, net.config)
    else:

        def encode(sdf: np.ndarray):
            with torch.no_grad():
                return net.encode(torch.from_numpy(np.ascontiguousarray(sdf, F32))[None])

        def probs(ctx, poses: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                return net.probs(ctx, torch.from_numpy(np.ascontiguousarray(poses, F32))).numpy()

        policy = CallablePolicy(encode, probs, sup.n_actions)
    return PolicySampler(policy, sup.actions_rad, params, name="cfu")


@dataclass
class SamplerSet:
    """The four samplers of the paper's sampler experiments, at one dynamics configuration."""

    config: SupervisionConfig
    cfu_model: str | Path | None
    sigma_steer_rad: float = 0.1
    threads: int = 1

    def build(self, names: Iterable[str]) -> dict[str, object]:
        params = BicycleParams(wheelbase_m=self.config.wheelbase_m, max_steer_rad=self.config.max_steer_rad, max_speed_mps=max(5.0, self.config.speed_mps))
        out: dict[str, object] = {}
        for name in names:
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
                raise ValueError(f"unknown sampler {name!r}")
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
    from ..maps import bilinear, nearest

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
    """Append-only JSON-lines results keyed by ``key``: a rerun skips what is done."""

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

    def add(self, row: dict) -> None:
        self.rows[row["key"]] = row
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def __iter__(self) -> Iterator[dict]:
        return iter(self.rows.values())

