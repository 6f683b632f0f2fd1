"""Export-friendly torch graphs around a trained :class:`cfu.model.CFUSampler`.

* :class:`PolicyGraph` - ``(sdf, states) -> probs``: the per-state policy (U-Net included).
* :class:`FieldGraph` - ``sdf -> logits (n, n, Hb, A)``: the whole policy field (field head only;
  for evaluation in map space, never on the robot's path).
* :class:`SamplerGraph` - ``(sdf, uniforms, jitter, speed, dt) -> (steer, poses)``: the whole
  T-step sampler unrolled: inverse-CDF sampling from given uniforms and fixed-speed bicycle
  propagation in the graph, so a rollout is one engine call and every backend draws the same
  actions for the same uniforms. Per step it gathers two embedding rows per sample and decodes
  them: softmax and CDF only over the K rows it needs.

Only operators TensorRT parses are used (see ``export/verify.py``, ``docs/jetson.md``): no GridSample
(four gathers), no CumSum (a GEMM with a triangular matrix), no Multinomial/Random* (uniforms
are inputs), no Loop/If (Python unrolls the steps), no Round or Mod (floor-based formulas).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cfu.model import CFUSampler

__all__ = ["EncoderGraph", "HeadGraph", "PolicyGraph", "FieldGraph", "SamplerGraph", "wrap_pi"]

TWO_PI = 2.0 * math.pi


def wrap_pi(theta: torch.Tensor) -> torch.Tensor:
    """Wrap to [-pi, pi) with floor only (ONNX Mod is not TensorRT-friendly)."""
    shifted = theta + math.pi
    return shifted - torch.floor(shifted / TWO_PI) * TWO_PI - math.pi


class EncoderGraph(nn.Module):
    """``sdf -> U-Net features (1, C, H, W)``: the once-per-map part of either head."""

    def __init__(self, model: CFUSampler):
        super().__init__()
        self.model = model.eval()

    def forward(self, sdf: torch.Tensor) -> torch.Tensor:
        return self.model.features(sdf)


class HeadGraph(nn.Module):
    """``(features, states) -> probs``: one per-state policy step of the MLP head."""

    def __init__(self, model: CFUSampler):
        super().__init__()
        if model.config.head != "mlp":
            raise ValueError("the head graph is the MLP head's per-state step")
        self.model = model.eval()

    def forward(self, features: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        return self.model.probs(features, states)


class PolicyGraph(nn.Module):
    def __init__(self, model: CFUSampler):
        super().__init__()
        self.model = model.eval()

    def forward(self, sdf: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        return self.model.probs(self.model.encode(sdf), states)


class FieldGraph(nn.Module):
    def __init__(self, model: CFUSampler):
        super().__init__()
        if model.config.head != "field":
            raise ValueError("the field graph needs a model with the field head")
        self.model = model.eval()

    def forward(self, sdf: torch.Tensor) -> torch.Tensor:
        cfg = self.model.config
        _, nr, _, nc = cfg.field_crop
        return self.model.field_table(self.model.encode(sdf)).reshape(nr, nc, cfg.field_headings, cfg.n_actions)


class SamplerGraph(nn.Module):
    """The unrolled T-step CFU sampler (start pose: the local origin facing +x).

    Inputs: ``sdf (1, H, W)`` [m], ``uniforms (K, T)`` in [0, 1), ``jitter (K, T)`` [rad],
    ``speed (1,)`` [m/s], ``dt (1,)`` [s]. Outputs: ``steer (K, T)`` [rad] and ``poses
    (K, T + 1, 3)`` (heading wrapped to [-pi, pi)).
    """

    def __init__(self, model: CFUSampler, steps: int, bins: torch.Tensor, wheelbase_m: float, max_steer_rad: float):
        super().__init__()
        self.model = model.eval()
        self.steps = steps
        self.register_buffer("bins", bins.float().reshape(-1))
        self.wheelbase_m = float(wheelbase_m)
        self.max_steer_rad = float(max_steer_rad)
        a = len(self.bins)
        # The CDF as a GEMM with a triangular matrix; its last column is 2, not 1, so the last
        # "CDF" value exceeds any uniform in [0, 1) whatever the rounding: no clamp needed per step.
        tri = torch.triu(torch.ones(a, a))
        tri[:, -1] = 2.0
        self.register_buffer("tri", tri)

    @classmethod
    def for_supervision(cls, model: CFUSampler, steps: int, supervision) -> SamplerGraph:
        """The sampler over the action bins and vehicle that ``model`` was trained on."""
        return cls(model, steps, torch.from_numpy(supervision.actions_rad), supervision.wheelbase_m, supervision.max_steer_rad)

    def forward(self, sdf, uniforms, jitter, speed, dt):
        model = self.model
        ctx = model.encode(sdf)
        x = torch.zeros_like(uniforms[:, 0])
        y = torch.zeros_like(x)
        th = torch.zeros_like(x)
        step_len = speed * dt
        turn = step_len / self.wheelbase_m
        xs, ys, ths, steers = [x], [y], [th], []
        field = model.config.head == "field"
        for t in range(self.steps):
            logits = model.field_logits_xyz(ctx, x, y, th) if field else model.logits(ctx, torch.stack([x, y, th], dim=-1))
            cdf = torch.softmax(logits, dim=-1) @ self.tri
            idx = (cdf < uniforms[:, t : t + 1]).to(torch.float32).sum(dim=1).long()
            steer = torch.clamp(self.bins[idx] + jitter[:, t], -self.max_steer_rad, self.max_steer_rad)
            th = th + turn * torch.tan(steer)  # wrapped once at the end: the lookups wrap by themselves
            x = x + step_len * torch.cos(th)
            y = y + step_len * torch.sin(th)
            xs.append(x)
            ys.append(y)
            ths.append(th)
            steers.append(steer)
        poses = torch.stack([torch.stack(xs, dim=1), torch.stack(ys, dim=1), wrap_pi(torch.stack(ths, dim=1))], dim=-1)
        return torch.stack(steers, dim=1), poses
