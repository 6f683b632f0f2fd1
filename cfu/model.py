"""The learned CFU sampler (torch): U-Net over the local SDF, then a policy head.

Two heads (``docs/method.md`` section 6):

* ``mlp`` - the paper's: the U-Net at the map's resolution, a bilinear feature lookup at the
  state's (x, y), a state embedding of ``(x, y, sin theta, cos theta)``, an MLP with BatchNorm,
  softmax over the steering bins. One MLP evaluation per state and step: the cost grows with
  K x T.
* ``field`` - beyond the paper: ONE forward pass per local map produces a policy field on the
  supervision's own cell grid (0.1 m in x and y). A stride-2 stem puts the U-Net on that grid
  (61 x 61 cells, 4x fewer pixels than the map), and a 1x1 layer gives every cell of the field's
  crop an embedding of rank ``field_rank`` for each of ``field_headings`` heading bins. A state's
  logits are the embedding of its nearest cell and nearest heading bin through one shared linear
  decoder (``rank -> A``): a low-rank logit field. Sampling K trajectories then costs one row
  gather and a ``(K, rank + 1) x (rank + 1, A)`` product per step, never a network and never the
  full ``cells x headings x A`` table.

Everything here exports to ONNX opset 17 without GridSample, Loop, If, Round or Mod: bilinear
lookups are four gathers and a weighted sum, rounding is ``floor(x + 0.5)``, wrapping floor-based.
The exported sampler graph (``export/graphs.py``) looks states up as :func:`field_rows` does and
decodes with the model's own decoder, so training and the robot see the same distributions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .modelconfig import PRESETS, ModelConfig, field_constants

__all__ = ["ModelConfig", "PRESETS", "CFUSampler", "bilinear_lookup", "field_rows", "field_constants"]


class _DoubleConv(nn.Sequential):
    def __init__(self, c_in: int, c_out: int):
        super().__init__(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


class UNet(nn.Module):
    """U-Net: ``depth`` max-pool downs and transposed-conv ups with skips, 1x1 conv to features."""

    def __init__(self, base: int, depth: int, out_channels: int, in_channels: int = 1):
        super().__init__()
        chans = [base * 2**i for i in range(depth + 1)]
        self.inc = _DoubleConv(in_channels, chans[0])
        self.downs = nn.ModuleList(_DoubleConv(chans[i], chans[i + 1]) for i in range(depth))
        self.ups = nn.ModuleList(nn.ConvTranspose2d(chans[i + 1], chans[i], 2, stride=2) for i in reversed(range(depth)))
        self.up_convs = nn.ModuleList(_DoubleConv(2 * chans[i], chans[i]) for i in reversed(range(depth)))
        self.out = nn.Conv2d(chans[0], out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.up_convs[-1](self._last_stage_input(x)))

    def cropped(self, x: torch.Tensor, rows: tuple[int, int], cols: tuple[int, int]) -> torch.Tensor:
        """``self(x)[:, :, r0:r1, c0:c1]`` with the last stage (a double 3x3 conv and the 1x1 out
        conv, at full resolution: ~30 % of the U-Net's time) run on the crop and its two-cell halo
        only. The halo's convolutions are unpadded; where it would leave the grid, they pad that
        side with zeros as the full-size ones do, so the result is the full U-Net's up to float
        summation order."""
        y = self._last_stage_input(x)
        h, w = y.shape[-2:]
        (r0, r1), (c0, c1) = rows, cols
        # Halo kept per side (0, 1 or 2 cells), and the zero padding each conv then needs there.
        keep = (min(2, c0), min(2, w - c1), min(2, r0), min(2, h - r1))
        y = y[:, :, r0 - keep[2] : r1 + keep[3], c0 - keep[0] : c1 + keep[1]]
        first = True
        for layer in self.up_convs[-1]:  # type: ignore[attr-defined]  # a _DoubleConv (nn.Sequential); ModuleList[-1] is typed Module
            if isinstance(layer, nn.Conv2d):
                pads = tuple(int(k < 2) if first else int(k == 0) for k in keep)
                y = F.conv2d(F.pad(y, pads) if any(pads) else y, layer.weight, layer.bias)
                first = False
            else:
                y = layer(y)
        return self.out(y)

    def _last_stage_input(self, x: torch.Tensor) -> torch.Tensor:
        """The full-resolution concatenation (upsampled features and the first skip) that the
        last double conv reads."""
        skips = [self.inc(x)]
        for down in self.downs:
            skips.append(down(F.max_pool2d(skips[-1], 2)))
        y = skips.pop()
        stages = list(zip(self.ups, self.up_convs))
        for up, conv in stages[:-1]:
            y = conv(torch.cat([up(y), skips.pop()], dim=1))
        return torch.cat([stages[-1][0](y), skips.pop()], dim=1)


def bilinear_lookup(features: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear feature lookup with four gathers (no GridSample), clamped at the border.

    Args:
        features: ``(B, C, H, W)``.
        rows, cols: ``(N,)`` continuous pixel coordinates (pixel centres at integers).
        batch: ``(N,)`` map index of each point (``None``: all points on map 0).
    Returns:
        ``(N, C)``.
    """
    b, c, h, w = features.shape
    flat = features.permute(0, 2, 3, 1).reshape(b * h * w, c)
    rows = rows.clamp(0, h - 1)
    cols = cols.clamp(0, w - 1)
    r0 = rows.floor().clamp(max=h - 2)
    c0 = cols.floor().clamp(max=w - 2)
    fr = (rows - r0).unsqueeze(1)
    fc = (cols - c0).unsqueeze(1)
    base = r0.long() * w + c0.long()
    if batch is not None:
        base = base + batch.long() * (h * w)
    v00 = flat[base]
    v01 = flat[base + 1]
    v10 = flat[base + w]
    v11 = flat[base + w + 1]
    top = v00 + (v01 - v00) * fc
    bottom = v10 + (v11 - v10) * fc
    return top + (bottom - top) * fr


def field_rows(x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor, config: ModelConfig, batch: torch.Tensor | None = None) -> torch.Tensor:
    """Where the field head looks a state up (``x, y, theta``: ``(N,)`` each): the row of its
    nearest cell (clamped to the cropped field) and nearest heading bin (bin ``j`` at
    ``-pi + 2 pi j / Hb``) in the ``(B * rows * cols * Hb, rank)`` table.

    Separate coordinates and floor-only arithmetic (ONNX Round and Mod are not TensorRT-safe).
    ``cfu.samplers.FieldPolicy`` is its numpy twin; the exported sampler graph computes the same
    rows incrementally (``export/graphs.py``).
    """
    k = field_constants(config)
    col = torch.clamp(torch.floor(x * k["scale"][0] + k["offset"][0]), 0, k["hi"][0])
    row = torch.clamp(torch.floor(y * k["scale"][1] + k["offset"][1]), 0, k["hi"][1])
    u = theta * k["scale"][2] + k["offset"][2]
    u = u - torch.floor(u * k["wrap"][2]) * k["period"][2]
    h = torch.clamp(torch.floor(u), 0, k["hi"][2])
    r = row * k["coef"][1] + (col * k["coef"][0] + h)
    if batch is not None:
        _, nr, _, nc = config.field_crop
        r = r + batch.to(r.dtype) * (nr * nc * config.field_headings)
    return r.long()


class CFUSampler(nn.Module):
    """``p(steering bin | state, local SDF)``.

    ``encode(sdf)`` runs once per map; ``probs(context, states)`` per set of states. For the
    field head the context is the embedding table ``(B * rows * cols * Hb, rank)``
    (:func:`field_rows` indexes it); for the MLP head the U-Net features ``(B, C, H, W)``.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        base = config.unet_base
        if config.stem_stride > 1:
            s = config.stem_stride
            self.stem: nn.Sequential | None = nn.Sequential(nn.Conv2d(1, base, 2 * s - 1, stride=s, padding=s - 1, bias=False), nn.BatchNorm2d(base), nn.ReLU(inplace=True))
            self.unet = UNet(base, config.unet_depth, config.feature_channels, in_channels=base)
        else:
            self.stem = None
            self.unet = UNet(base, config.unet_depth, config.feature_channels)
        if config.head == "mlp":
            self.embed = nn.Linear(4, config.state_embedding)
            layers: list[nn.Module] = []
            width_in = config.feature_channels + config.state_embedding
            for _ in range(config.mlp_layers):
                layers += [nn.Linear(width_in, config.mlp_width), nn.ReLU(inplace=True), nn.BatchNorm1d(config.mlp_width)]
                width_in = config.mlp_width
            layers.append(nn.Linear(width_in, config.n_actions))
            self.mlp = nn.Sequential(*layers)
        elif config.head == "field":
            # A 1x1 layer written as a matrix product on the (cells, channels) layout, so that the
            # table comes out with each (cell, heading) row contiguous: no transpose of the table.
            self.table_weight = nn.Parameter(torch.empty(config.feature_channels, config.field_headings * config.field_rank))
            self.table_bias = nn.Parameter(torch.zeros(config.field_headings * config.field_rank))
            nn.init.kaiming_uniform_(self.table_weight.T, a=math.sqrt(5))
            self.decoder = nn.Linear(config.field_rank, config.n_actions)
        else:
            raise ValueError(f"unknown head {config.head!r}")

    # -- map encoding ----------------------------------------------------------------------------

    def normalise(self, sdf: torch.Tensor) -> torch.Tensor:
        lo, hi = self.config.sdf_clip_m
        return (sdf.clamp(lo, hi) - lo) / (hi - lo) * 2.0 - 1.0

    def features(self, sdf: torch.Tensor) -> torch.Tensor:
        """``sdf (B, H, W)`` in metres -> U-Net features ``(B, C, n, n)`` on the cell grid (field
        head) or ``(B, C, H, W)`` on the map's pixels (MLP head)."""
        size = self.config.grid_size
        lo = (self.config.padded_size - size) // 2
        return self.unet(self.unet_input(sdf))[:, :, lo : lo + size, lo : lo + size]

    def unet_input(self, sdf: torch.Tensor) -> torch.Tensor:
        """``sdf (B, H, W)`` -> the U-Net's input ``(B, C, P, P)``: normalised, padded to the
        U-Net's multiple (the grid at offset ``(P - grid_size) // 2``), through the stem if any."""
        cfg = self.config
        x = self.normalise(sdf).unsqueeze(1)
        pad = cfg.padded_size - cfg.grid_size
        lo = pad // 2
        s = cfg.stem_stride
        # Pad with "free space" (the SDF's clip maximum), as lookups outside the map clamp to it;
        # with a stem, pad its input so that output cell j is centred on map pixel s * (j - lo).
        x = F.pad(x, (s * lo, s * (pad - lo), s * lo, s * (pad - lo)), value=1.0)
        return self.stem(x) if self.stem is not None else x

    def encode(self, sdf: torch.Tensor) -> torch.Tensor:
        """``sdf (B, H, W)`` in metres -> context for :meth:`probs`."""
        cfg = self.config
        if cfg.head == "mlp":
            return self.features(sdf)
        return (self.field_cells(self.field_features(sdf)) @ self.table_weight + self.table_bias).reshape(-1, cfg.field_rank)

    def field_features(self, sdf: torch.Tensor) -> torch.Tensor:
        """U-Net features on the field's crop only, ``(B, C, rows, cols)``: ``features(sdf)``
        cropped, with the full-resolution last stage computed on the crop (:meth:`UNet.cropped`)."""
        cfg = self.config
        r0, nr, c0, nc = cfg.field_crop
        lo = (cfg.padded_size - cfg.grid_size) // 2
        return self.unet.cropped(self.unet_input(sdf), (r0 + lo, r0 + lo + nr), (c0 + lo, c0 + lo + nc))

    def field_cells(self, feats: torch.Tensor) -> torch.Tensor:
        """The field crop's cell features ``(B, rows * cols, C)`` (after the ReLU) from
        :meth:`field_features`; the table is ``cells @ table_weight + table_bias``."""
        return F.relu(feats).flatten(2).transpose(1, 2)

    def select(self, context: torch.Tensor, b: int) -> torch.Tensor:
        """The context of map ``b`` of a batch encoded together."""
        if self.config.head == "mlp":
            return context[b : b + 1]
        return context.reshape(-1, self.rows_per_map, self.config.field_rank)[b]

    @property
    def rows_per_map(self) -> int:
        cfg = self.config
        _, nr, _, nc = cfg.field_crop
        return nr * nc * cfg.field_headings

    # -- per-state distributions -------------------------------------------------------------------

    def logits(self, context: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        """Logits ``(N, A)`` of states ``(N, 3)`` (x, y, theta) in the local frame."""
        if self.config.head == "mlp":
            return self._mlp_logits(context, states, batch)
        return self.field_logits(context, states, batch)

    def log_probs(self, context: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        return F.log_softmax(self.logits(context, states, batch), dim=-1)

    def probs(self, context: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        return F.softmax(self.logits(context, states, batch), dim=-1)

    def _mlp_logits(self, feats: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None) -> torch.Tensor:
        cfg = self.config
        half = (cfg.map_size - 1) / 2.0
        cols = half + states[:, 0] / cfg.map_resolution_m
        rows = half - states[:, 1] / cfg.map_resolution_m
        f = bilinear_lookup(feats, rows, cols, batch)
        s = torch.stack([states[:, 0], states[:, 1], torch.sin(states[:, 2]), torch.cos(states[:, 2])], dim=-1)
        return self.mlp(torch.cat([f, self.embed(s)], dim=-1))

    def field_logits(self, table: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        return self.field_logits_xyz(table, states[:, 0], states[:, 1], states[:, 2], batch)

    def field_logits_xyz(self, table: torch.Tensor, x: torch.Tensor, y: torch.Tensor, theta: torch.Tensor,
                         batch: torch.Tensor | None = None) -> torch.Tensor:
        """Logits ``(N, A)`` of states given as separate coordinates (the sampler graph's form)."""
        return self.decoder(table[field_rows(x, y, theta, self.config, batch)])

    def field_table(self, table: torch.Tensor) -> torch.Tensor:
        """Logits of every field cell and heading bin ``(B, rows, cols, Hb, A)`` (map-space
        evaluation only: the sampler never builds it)."""
        cfg = self.config
        _, nr, _, nc = cfg.field_crop
        return self.decoder(table.reshape(-1, nr, nc, cfg.field_headings, cfg.field_rank))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
