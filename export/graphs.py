"""Export-friendly torch graphs around a trained :class:`cfu.model.CFUSampler`.

* :class:`PolicyGraph` - ``(sdf, states) -> probs``: the per-state policy (U-Net included).
* :class:`FieldGraph` - ``sdf -> logits (n, n, Hb, A)``: the whole policy field (field head only;
  for evaluation in map space, never on the robot's path).
* :class:`TableGraph` - ``sdf -> table (rows * cols * Hb, rank)``: the field head's embedding table
  (U-Net and table layer, what TensorRT accelerates); the robot's compiled kernel
  (:mod:`cfu.kernels.sampling`) decodes the rows it visits and samples, with the decoder, the
  action bins and the field's geometry read from the graph's metadata.
* :class:`CellsGraph` - ``sdf -> cells (rows * cols, C)``: the U-Net's features of the field's cells,
  what feeds the table layer; the robot's kernel computes the table rows it visits
  (``cells @ table_weight + table_bias``, the layer in the metadata with the decoder), so the
  graph skips the Gemm over all the field's cells and headings.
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

__all__ = ["EncoderGraph", "HeadGraph", "PolicyGraph", "FieldGraph", "TableGraph", "CellsGraph", "SamplerGraph", "wrap_pi"]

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


class TableGraph(nn.Module):
    """``sdf (1, H, W) -> table (rows * cols * Hb, rank)``: :meth:`CFUSampler.encode` of the field head."""

    def __init__(self, model: CFUSampler):
        super().__init__()
        if model.config.head != "field":
            raise ValueError("the table graph needs a model with the field head")
        self.model = model.eval()

    def forward(self, sdf: torch.Tensor) -> torch.Tensor:
        return self.model.encode(sdf)


class CellsGraph(nn.Module):
    """``sdf (1, H, W) -> cells (rows * cols, C)``: :meth:`CFUSampler.field_cells` of the field
    crop's features, the input of the table layer (:meth:`CFUSampler.encode` without its product)."""

    def __init__(self, model: CFUSampler):
        super().__init__()
        if model.config.head != "field":
            raise ValueError("the cells graph needs a model with the field head")
        self.model = model.eval()

    def forward(self, sdf: torch.Tensor) -> torch.Tensor:
        return self.model.field_cells(self.model.field_features(sdf)).reshape(-1, self.model.config.feature_channels)


class SamplerGraph(nn.Module):
    """The unrolled T-step CFU sampler (start pose: the local origin facing +x).

    Inputs: ``sdf (1, H, W)`` [m], ``uniforms (T, K)`` in [0, 1), ``jitter (T, K)`` [rad],
    ``speed (1,)`` [m/s], ``dt (1,)`` [s]. Outputs: ``steer (T, K)`` [rad] and ``poses
    (3, T + 1, K)`` (x, y, heading wrapped to [-pi, pi)). Step- and component-major, the layout
    ``cfu.dynamics.rollout`` and the costs work in: no transpose per step or after the graph (one
    of the positions at its end).

    The field head's loop is written for a CPU, where onnxruntime pays per node and per pass
    over an ``(A, K)`` array, and where a reduction over the leading axis or a broadcast of a
    ``(K, 1)`` column across a row is slow. The table is the model's own (:meth:`CFUSampler.encode`,
    the U-Net's last full-resolution stage on the field's crop only). The position is one
    ``(2, K)`` array in the field's cell units: one floor, one clamp and one product give the
    cell's row, one ``sin`` of ``theta + (pi/2, pi)`` gives both increments (``cos``, ``-sin``: the
    row axis is ``-y``). The heading bin wraps through a small lookup table (no modulo). The
    inverse CDF runs on ``(A, K)`` in row-broadcasts only: ``exp(centred logits)`` from one Gemm
    (the decoder centred over the actions, its bias a broadcast column: the softmax's shift
    without a max; a constant shift and a clip keep ``exp`` and the sums within float16's range,
    so a TensorRT fp16 engine samples as fp32 does), a triangular product whose last row is the
    total, a comparison with ``u * total``, and one product with a row of bin steps for the
    steering. The rows looked up
    are :func:`cfu.model.field_rows`' (the same floor arithmetic, so a state sits in the same cell
    up to float rounding at cell borders). ``docs/design.md`` has the measured A/B of each layout.
    """

    #: Headings the lookup table covers without clamping: +-TURNS turns from the start.
    TURNS = 4
    #: exp sees the centred logits minus this (folded into the bias, free): the largest, >= 0 as
    #: the mean is 0, gives exp >= e^-9 = 1.2e-4, above float16's smallest normal (6.1e-5), so a
    #: TensorRT fp16 engine never sees an all-zero row (a uniform policy field is common).
    EXP_SHIFT = 9.0
    #: fp16's largest value, with a margin: centred logits are clipped at
    #: ``EXP_SHIFT + ln(FP16_SUM_MAX / A)`` (16.6 for 31 actions), so no exp and no CDF sum
    #: overflows, in fp32 or fp16. A logit that high already holds > 99.9 % of its row unless
    #: another is near it; export reports the largest it sees (8.8 on its test map).
    FP16_SUM_MAX = 60000.0

    # The buffers registered in __init__ (torch types a module's attributes as Tensor | Module).
    bins: torch.Tensor
    tri: torch.Tensor
    tril: torch.Tensor
    wrap_table: torch.Tensor
    pos_offset: torch.Tensor
    pos_scale: torch.Tensor
    pos_hi: torch.Tensor
    pos_coef: torch.Tensor
    phase: torch.Tensor
    centred_decoder: torch.Tensor
    centred_bias: torch.Tensor
    shifted_bias: torch.Tensor
    step_row: torch.Tensor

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
        # (col, row) as one (2, K) array: one floor, one clamp, one product for the cell's row; the
        # row axis is the column axis mirrored (scale -1 / cell), so one step length moves both.
        self.x_scale = k["scale"][0]
        if k["scale"][1] != -self.x_scale:
            raise ValueError("the sampler graph needs square field cells")
        self.register_buffer("pos_offset", torch.tensor([[k["offset"][0]], [k["offset"][1]]]))
        self.register_buffer("pos_scale", torch.tensor([[[k["scale"][0]]], [[k["scale"][1]]]]))
        self.register_buffer("pos_hi", torch.tensor([[float(k["hi"][0])], [float(k["hi"][1])]]))
        self.register_buffer("pos_coef", torch.tensor([float(k["coef"][0]), float(k["coef"][1])]))
        self.register_buffer("phase", torch.tensor([[math.pi / 2], [math.pi]]))
        self.h_scale, self.h_offset = k["scale"][2], k["offset"][2] + hb * self.TURNS
        step = (bins[-1] - bins[0]) / (a - 1)
        # Evenly spaced bins (the supervision's) are an affine function of the index: no gather.
        self.uniform_bins = bool(torch.allclose(bins, bins[0] + step * torch.arange(a, dtype=torch.float64), atol=1e-6))
        self.bin0, self.bin_step = float(bins[0]), float(step)
        # The decoder and its bias centred over the actions: the logits minus their mean come out
        # of the one product (softmax does not see the shift), so no max over the actions is taken;
        # a constant shift and a clip keep exp and the CDF finite in fp32 and fp16 whatever a
        # network says (EXP_SHIFT, FP16_SUM_MAX; export.verify.parity reports the largest
        # centred logit on its test map).
        with torch.no_grad():
            dec, bias = model.decoder.weight, model.decoder.bias[:, None]  # (A, rank), (A, 1)
            self.register_buffer("centred_decoder", dec - dec.mean(dim=0, keepdim=True))
            self.register_buffer("centred_bias", bias - bias.mean())
            self.register_buffer("shifted_bias", self.centred_bias - self.EXP_SHIFT)
        self.logit_clip = self.EXP_SHIFT + math.log(self.FP16_SUM_MAX / a)
        self.register_buffer("step_row", torch.full((a,), self.bin_step))

    @classmethod
    def for_supervision(cls, model: CFUSampler, steps: int, supervision) -> SamplerGraph:
        """The sampler over the action bins and vehicle that ``model`` was trained on."""
        return cls(model, steps, torch.from_numpy(supervision.actions_rad), supervision.wheelbase_m, supervision.max_steer_rad)

    def forward(self, sdf, uniforms, jitter, speed, dt):
        if self.field:
            return self._field_forward(sdf, uniforms, jitter, speed, dt)
        return self._mlp_forward(sdf, uniforms, jitter, speed, dt)

    def _field_forward(self, sdf, uniforms, jitter, speed, dt):
        table = self.model.encode(sdf)  # (rows * cols * Hb, rank)
        decoder, bias = self.centred_decoder, self.shifted_bias
        j_t = jitter + self.bin0 if self.uniform_bins else jitter
        zero = torch.zeros_like(uniforms[0])
        pos = zero + self.pos_offset  # (2, K): (col, row) in fractional cell units
        th = zero
        h_f = zero + self.h_offset  # heading in bin units, offset by TURNS turns, +0.5 (nearest)
        step_len = speed * dt
        turn = step_len / self.wheelbase_m
        cell_step, h_turn = step_len * self.x_scale, turn * self.h_scale
        poses, ths, steers = [pos], [th], []
        for t in range(self.steps):
            # Floor before every Cast: ONNX leaves float -> int rounding to the backend.
            cell = torch.minimum(torch.relu(torch.floor(pos)), self.pos_hi)
            h = self.wrap_table[torch.floor(torch.clamp(h_f, 0.0, self.h_top)).long()]
            emb = table[(self.pos_coef @ cell + h).long()]  # (K, rank)
            logits = torch.addmm(bias, decoder, emb.t())  # (A, K): one Gemm, the bias a broadcast column
            below = self._below(logits, uniforms[t])
            if self.uniform_bins:
                steer = self.step_row @ below + j_t[t]  # bin_step * (bins below u)
            else:
                steer = self.bins[below.sum(dim=0).long()] + j_t[t]
            steer = torch.clamp(steer, -self.max_steer_rad, self.max_steer_rad)
            tan = torch.tan(steer)
            th = th + turn * tan  # wrapped once at the end: the lookup table wraps the bin
            if t + 1 < self.steps:
                h_f = h_f + h_turn * tan
            # (cos th, -sin th): the row axis points to -y.
            pos = pos + cell_step * torch.sin(th + self.phase)
            poses.append(pos)
            ths.append(th)
            steers.append(steer)
        # Pieces joined, then reshaped: no Unsqueeze per piece.
        n = self.steps + 1
        xy = (torch.cat(poses).reshape(n, 2, -1).transpose(0, 1) - self.pos_offset[:, :, None]) / self.pos_scale
        th_all = wrap_pi(torch.cat(ths).reshape(1, n, -1))
        return torch.cat(steers).reshape(self.steps, -1), torch.cat([xy, th_all])

    def _below(self, logits: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The inverse CDF's comparison: ``(A, K)``, 1 where the CDF of ``softmax(logits)`` lies
        below ``u * total`` (their count is the drawn bin). ``logits``: centred, minus EXP_SHIFT;
        in the dtype the engine runs (fp32, or fp16 as a TensorRT fp16 engine would)."""
        cdf = self.tril.to(logits.dtype) @ torch.exp(torch.clamp(logits, max=self.logit_clip - self.EXP_SHIFT))
        return (cdf < u * cdf[-1]).to(logits.dtype)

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
