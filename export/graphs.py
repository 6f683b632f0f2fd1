"""Export-friendly torch graphs around a trained :class:`cfu.model.CFUSampler`.

* :class:`PolicyGraph` - ``(sdf, states) -> probs``: the per-state policy (U-Net included).
* :class:`FieldGraph` - ``sdf -> logits (n, n, Hb, A)``: the whole policy field (field head only;
  for evaluation in map space, never on the robot's path).
* :class:`SamplerGraph` - ``(sdf, uniforms, jitter, speed, dt) -> (steer, poses)``: the whole
  T-step sampler unrolled: inverse-CDF sampling from given uniforms and fixed-speed bicycle
  propagation in the graph, so a rollout is one engine call and every backend draws the same
  actions for the same uniforms. Per step it gathers one embedding row per sample and decodes
  it: the inverse CDF only over the K rows it needs.

Only operators TensorRT parses are used (see ``export/verify.py``, ``docs/jetson.md``): no GridSample
(four gathers), no CumSum (a GEMM with a triangular matrix), no Multinomial/Random* (uniforms
are inputs), no Loop/If (Python unrolls the steps), no Round or Mod (floor-based formulas).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from cfu.model import CFUSampler
from cfu.modelconfig import field_constants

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

    Inputs: ``sdf (1, H, W)`` [m], ``uniforms (T, K)`` in [0, 1), ``jitter (T, K)`` [rad],
    ``speed (1,)`` [m/s], ``dt (1,)`` [s]. Outputs: ``steer (T, K)`` [rad] and ``poses
    (3, T + 1, K)`` (x, y, heading wrapped to [-pi, pi)). Step- and component-major, the layout
    ``cfu.dynamics.rollout`` and the costs work in: no transpose in the graph or after it.

    The field head's loop is written for a CPU, where onnxruntime spends ~2-3 us per node on
    (K,)-vectors whatever their length, and broadcasts of a ``(K, 1)`` column across a row are
    slow: the position is integrated in the field's cell units (``floor`` gives the cell, no
    rescale per step), the heading bin wraps through a small lookup table (no modulo), the
    decoder's bias rides in the table as a constant column (one product per step), and the
    inverse CDF runs on ``(A, K)``: ``exp(logits - max)`` (the softmax without its division),
    a triangular product whose last row is the total, and a comparison with ``u * total``, all
    row-broadcasts. The rows looked up are :func:`cfu.model.field_rows`' (the same floor
    arithmetic, so a state sits in the same cell up to float rounding at cell borders).
    """

    #: Headings the lookup table covers without clamping: +-TURNS turns from the start.
    TURNS = 4

    def __init__(self, model: CFUSampler, steps: int, bins: torch.Tensor, wheelbase_m: float, max_steer_rad: float):
        super().__init__()
        self.model = model.eval()
        self.steps = steps
        bins = bins.double().reshape(-1)
        self.register_buffer("bins", bins.float())
        self.wheelbase_m = float(wheelbase_m)
        self.max_steer_rad = float(max_steer_rad)
        a = len(bins)
        # MLP head: the CDF as a GEMM with a triangular matrix; its last column is 2, not 1, so the
        # last "CDF" value exceeds any uniform in [0, 1) whatever the rounding: no clamp per step.
        tri = torch.triu(torch.ones(a, a))
        tri[:, -1] = 2.0
        self.register_buffer("tri", tri)
        self.field = model.config.head == "field"
        if not self.field:
            return
        cfg = model.config
        hb = cfg.field_headings
        k = field_constants(cfg)
        # Field head: cdf (A, K) = tril @ z; its last row is the total, so u * total < last row.
        self.register_buffer("tril", torch.tril(torch.ones(a, a)))
        self.register_buffer("wrap_table", (torch.arange(hb * (2 * self.TURNS + 1)) % hb).float())
        self.h_top = float(hb * (2 * self.TURNS + 1)) - 0.5
        self.x_scale, self.x_offset, self.x_hi = k["scale"][0], k["offset"][0], float(k["hi"][0])
        self.y_scale, self.y_offset, self.y_hi = k["scale"][1], k["offset"][1], float(k["hi"][1])
        self.h_scale, self.h_offset = k["scale"][2], k["offset"][2] + hb * self.TURNS
        self.col_coef, self.row_coef = float(k["coef"][0]), float(k["coef"][1])
        step = (bins[-1] - bins[0]) / (a - 1)
        # Evenly spaced bins (the supervision's) are an affine function of the index: no gather.
        self.uniform_bins = bool(torch.allclose(bins, bins[0] + step * torch.arange(a, dtype=torch.float64), atol=1e-6))
        self.bin0, self.bin_step = float(bins[0]), float(step)

    @classmethod
    def for_supervision(cls, model: CFUSampler, steps: int, supervision) -> SamplerGraph:
        """The sampler over the action bins and vehicle that ``model`` was trained on."""
        return cls(model, steps, torch.from_numpy(supervision.actions_rad), supervision.wheelbase_m, supervision.max_steer_rad)

    def forward(self, sdf, uniforms, jitter, speed, dt):
        if self.field:
            return self._field_forward(sdf, uniforms, jitter, speed, dt)
        return self._mlp_forward(sdf, uniforms, jitter, speed, dt)

    def _table(self, sdf: torch.Tensor) -> torch.Tensor:
        """``(rows * cols * Hb, rank + 1)``: the model's embedding table with a constant-1 column."""
        m = self.model
        cfg = m.config
        hb, r, c = cfg.field_headings, cfg.field_rank, cfg.feature_channels
        w = m.table_weight.reshape(c, hb, r)
        w = torch.cat([w, torch.zeros_like(w[:, :, :1])], dim=2).reshape(c, hb * (r + 1))
        b = m.table_bias.reshape(hb, r)
        b = torch.cat([b, torch.ones_like(b[:, :1])], dim=1).reshape(-1)
        return (m.field_cells(m.features(sdf, crop=False), uncropped=True)[0] @ w + b).reshape(-1, r + 1)

    def _field_forward(self, sdf, uniforms, jitter, speed, dt):
        m = self.model
        table = self._table(sdf)
        decoder = torch.cat([m.decoder.weight, m.decoder.bias[:, None]], dim=1).t()  # (rank + 1, A)
        u_t = uniforms
        j_t = jitter + self.bin0 if self.uniform_bins else jitter
        zero = torch.zeros_like(uniforms[0])
        col_f = zero + self.x_offset  # position in (fractional) cell units
        row_f = zero + self.y_offset
        th = zero
        h_f = zero + self.h_offset  # heading in bin units, offset by TURNS turns, +0.5 (nearest)
        step_len = speed * dt
        turn = step_len / self.wheelbase_m
        col_step, row_step, h_turn = step_len * self.x_scale, step_len * self.y_scale, turn * self.h_scale
        cols, rows, ths, steers = [col_f], [row_f], [th], []
        for t in range(self.steps):
            col = torch.clamp(torch.floor(col_f), 0.0, self.x_hi)
            row = torch.clamp(torch.floor(row_f), 0.0, self.y_hi)
            h = self.wrap_table[torch.floor(torch.clamp(h_f, 0.0, self.h_top)).long()]
            idx_row = (row * self.row_coef + (col * self.col_coef + h)).long()
            logits = table[idx_row] @ decoder  # (K, A)
            z = torch.exp(logits.t() - logits.max(dim=1).values)  # (A, K)
            cdf = self.tril @ z
            idx = (cdf < u_t[t] * cdf[-1]).to(torch.float32).sum(dim=0)
            if self.uniform_bins:
                steer = idx * self.bin_step + j_t[t]
            else:
                steer = self.bins[idx.long()] + j_t[t]
            steer = torch.clamp(steer, -self.max_steer_rad, self.max_steer_rad)
            tan = torch.tan(steer)
            th = th + turn * tan  # wrapped once at the end: the lookup table wraps the bin
            h_f = h_f + h_turn * tan
            col_f = col_f + col_step * torch.cos(th)
            row_f = row_f + row_step * torch.sin(th)
            cols.append(col_f)
            rows.append(row_f)
            ths.append(th)
            steers.append(steer)
        x = (torch.stack(cols) - self.x_offset) / self.x_scale
        y = (torch.stack(rows) - self.y_offset) / self.y_scale
        return torch.stack(steers), torch.stack([x, y, wrap_pi(torch.stack(ths))])

    def _mlp_forward(self, sdf, uniforms, jitter, speed, dt):
        model = self.model
        ctx = model.encode(sdf)
        x = torch.zeros_like(uniforms[0])
        y = torch.zeros_like(x)
        th = torch.zeros_like(x)
        step_len = speed * dt
        turn = step_len / self.wheelbase_m
        xs, ys, ths, steers = [x], [y], [th], []
        for t in range(self.steps):
            logits = model.logits(ctx, torch.stack([x, y, th], dim=-1))
            cdf = torch.softmax(logits, dim=-1) @ self.tri
            idx = (cdf < uniforms[t].unsqueeze(1)).to(torch.float32).sum(dim=1).long()
            steer = torch.clamp(self.bins[idx] + jitter[t], -self.max_steer_rad, self.max_steer_rad)
            th = th + turn * torch.tan(steer)
            x = x + step_len * torch.cos(th)
            y = y + step_len * torch.sin(th)
            xs.append(x)
            ys.append(y)
            ths.append(th)
            steers.append(steer)
        return torch.stack(steers), torch.stack([torch.stack(xs), torch.stack(ys), wrap_pi(torch.stack(ths))])
