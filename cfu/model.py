"""The learned CFU sampler (torch): U-Net over the local SDF, then a policy head.

Two heads share the U-Net (``method.md`` section 6):

* ``mlp`` - the paper's: bilinear feature lookup at the state's (x, y), a state embedding of
  ``(x, y, sin theta, cos theta)``, an MLP with BatchNorm, softmax over the steering bins. One
  MLP evaluation per state and step: the cost grows with K x T.
* ``field`` - beyond the paper: ONE forward pass per local map produces a policy field on the
  supervision's own cell grid (0.1 m in x and y, ``field_headings`` heading bins). The action
  distribution of a state is a lookup: its (x, y) cell and a linear blend of the distributions of
  the two nearest heading bins. Sampling K trajectories then costs table lookups, not networks.

Everything here exports to ONNX opset 17 without GridSample, Loop or If: the bilinear feature
lookup is four gathers and a weighted sum.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ModelConfig", "PRESETS", "CFUSampler", "bilinear_lookup", "field_rows"]


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and the geometry it is tied to."""

    head: str = field(default="field", metadata={"choices": ("mlp", "field")})
    unet_base: int = field(default=16, metadata={"range": (1, 256)})
    unet_depth: int = field(default=4, metadata={"range": (1, 6)})
    feature_channels: int = field(default=64, metadata={"range": (1, 1024)})
    state_embedding: int = field(default=64, metadata={"range": (1, 4096)})
    mlp_width: int = field(default=2048, metadata={"range": (1, 16384)})
    mlp_layers: int = field(default=2, metadata={"range": (1, 8)})
    field_hidden: int = field(default=64, metadata={"range": (1, 1024)})
    field_headings: int = field(default=16, metadata={"range": (1, 360)})
    n_actions: int = field(default=31, metadata={"range": (2, 255)})
    map_size: int = field(default=121, metadata={"range": (3, 4001)})
    map_resolution_m: float = field(default=0.05, metadata={"range": (1e-3, 1.0)})
    cell_xy_m: float = field(default=0.1, metadata={"range": (1e-3, 1.0)})
    sdf_clip_m: tuple[float, float] = (-0.5, 2.0)

    @property
    def padded_size(self) -> int:
        m = 2**self.unet_depth
        return int(math.ceil(self.map_size / m) * m)

    @property
    def field_stride(self) -> int:
        stride = self.cell_xy_m / self.map_resolution_m
        if abs(stride - round(stride)) > 1e-6:
            raise ValueError("cell_xy_m must be a whole number of map pixels")
        return int(round(stride))

    @property
    def field_size(self) -> int:
        return (self.map_size - 1) // self.field_stride + 1

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sdf_clip_m"] = list(self.sdf_clip_m)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        if "sdf_clip_m" in d:
            d["sdf_clip_m"] = tuple(d["sdf_clip_m"])
        return cls(**d)


PRESETS: dict[str, ModelConfig] = {
    # The paper's network: U-Net base 16, 2048-wide two-layer MLP (~4.5 M multiply-adds per state).
    "paper": ModelConfig(head="mlp", unet_base=16, mlp_width=2048),
    # A small MLP head, for comparisons at a CPU-friendly cost.
    "mlp-small": ModelConfig(head="mlp", unet_base=8, mlp_width=256),
    # Policy-field heads.
    "field": ModelConfig(head="field", unet_base=16, field_hidden=64, field_headings=16),
    "field-small": ModelConfig(head="field", unet_base=8, feature_channels=32, field_hidden=32, field_headings=16),
}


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

    def __init__(self, base: int, depth: int, out_channels: int):
        super().__init__()
        chans = [base * 2**i for i in range(depth + 1)]
        self.inc = _DoubleConv(1, chans[0])
        self.downs = nn.ModuleList(_DoubleConv(chans[i], chans[i + 1]) for i in range(depth))
        self.ups = nn.ModuleList(nn.ConvTranspose2d(chans[i + 1], chans[i], 2, stride=2) for i in reversed(range(depth)))
        self.up_convs = nn.ModuleList(_DoubleConv(2 * chans[i], chans[i]) for i in reversed(range(depth)))
        self.out = nn.Conv2d(chans[0], out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = [self.inc(x)]
        for down in self.downs:
            skips.append(down(F.max_pool2d(skips[-1], 2)))
        y = skips.pop()
        for up, conv in zip(self.ups, self.up_convs):
            y = conv(torch.cat([up(y), skips.pop()], dim=1))
        return self.out(y)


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


def _floor_mod(x: torch.Tensor, m: float) -> torch.Tensor:
    return x - torch.floor(x / m) * m


def field_rows(
    states: torch.Tensor, config: ModelConfig, batch: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where the field head looks a state up: rows of its ``(B * n * n * Hb, A)`` table.

    Returns the flat rows of the two heading bins around each state ``(N, 3)`` in its (clamped)
    cell, and the weight ``(N, 1)`` of the second. Floor-only arithmetic (round half up, wrap by
    floor), kept in float until the final index: the exported graphs run this very function, and
    ONNX Round and Mod are not TensorRT-safe.
    """
    n, hb = config.field_size, config.field_headings
    half = (n - 1) // 2
    col = torch.clamp(torch.floor(states[:, 0] / config.cell_xy_m + 0.5) + half, 0, n - 1)
    row = torch.clamp(half - torch.floor(states[:, 1] / config.cell_xy_m + 0.5), 0, n - 1)
    u = _floor_mod(states[:, 2], 2 * math.pi) * (hb / (2 * math.pi))
    h0 = torch.floor(u)
    w = (u - h0).unsqueeze(1)
    h0 = _floor_mod(h0, hb)  # u == hb after rounding
    h1 = _floor_mod(h0 + 1, hb)
    base = (row * n + col) * hb
    r0, r1 = (base + h0).long(), (base + h1).long()
    if batch is not None:
        offset = batch.long() * (n * n * hb)
        r0, r1 = r0 + offset, r1 + offset
    return r0, r1, w


class CFUSampler(nn.Module):
    """``p(steering bin | state, local SDF)``.

    ``encode(sdf)`` runs once per map; ``probs(context, states)`` per set of states. For the
    field head the context is the field's logits ``(B, H_bins, A, n, n)``; for the MLP head the
    U-Net features ``(B, C, H, W)``.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.unet = UNet(config.unet_base, config.unet_depth, config.feature_channels)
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
            stride = config.field_stride
            self.field_head = nn.Sequential(
                nn.Conv2d(config.feature_channels, config.field_hidden, 2 * stride - 1, stride=stride, padding=stride - 1),
                nn.ReLU(inplace=True),
                nn.Conv2d(config.field_hidden, config.field_headings * config.n_actions, 1),
            )
        else:
            raise ValueError(f"unknown head {config.head!r}")

    # -- map encoding ----------------------------------------------------------------------------

    def normalise(self, sdf: torch.Tensor) -> torch.Tensor:
        lo, hi = self.config.sdf_clip_m
        return (sdf.clamp(lo, hi) - lo) / (hi - lo) * 2.0 - 1.0

    def features(self, sdf: torch.Tensor) -> torch.Tensor:
        """``sdf (B, H, W)`` in metres -> U-Net features ``(B, C, H, W)``."""
        cfg = self.config
        x = self.normalise(sdf).unsqueeze(1)
        pad = cfg.padded_size - cfg.map_size
        lo = pad // 2
        # Pad with "free space" (the SDF's clip maximum), as lookups outside the map clamp to it.
        x = F.pad(x, (lo, pad - lo, lo, pad - lo), value=1.0)
        return self.unet(x)[:, :, lo : lo + cfg.map_size, lo : lo + cfg.map_size]

    def encode(self, sdf: torch.Tensor) -> torch.Tensor:
        """``sdf (B, H, W)`` in metres -> context for :meth:`probs`."""
        cfg = self.config
        feats = self.features(sdf)
        if cfg.head == "mlp":
            return feats
        logits = self.field_head(feats)  # (B, Hb*A, n, n)
        n = cfg.field_size  # static sizes keep the exported graph's shapes static
        return logits.reshape(-1, cfg.field_headings, cfg.n_actions, n, n)

    # -- per-state distributions -------------------------------------------------------------------

    def log_probs(self, context: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        """Log-probabilities ``(N, A)`` of states ``(N, 3)`` (x, y, theta) in the local frame."""
        if self.config.head == "mlp":
            return F.log_softmax(self._mlp_logits(context, states, batch), dim=-1)
        return torch.log(self._field_probs(context, states, batch).clamp_min(1e-12))

    def probs(self, context: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None = None) -> torch.Tensor:
        if self.config.head == "mlp":
            return F.softmax(self._mlp_logits(context, states, batch), dim=-1)
        return self._field_probs(context, states, batch)

    def _mlp_logits(self, feats: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None) -> torch.Tensor:
        cfg = self.config
        half = (cfg.map_size - 1) / 2.0
        cols = half + states[:, 0] / cfg.map_resolution_m
        rows = half - states[:, 1] / cfg.map_resolution_m
        f = bilinear_lookup(feats, rows, cols, batch)
        s = torch.stack([states[:, 0], states[:, 1], torch.sin(states[:, 2]), torch.cos(states[:, 2])], dim=-1)
        return self.mlp(torch.cat([f, self.embed(s)], dim=-1))

    def _field_probs(self, logits: torch.Tensor, states: torch.Tensor, batch: torch.Tensor | None) -> torch.Tensor:
        # (B, n, n, Hb, A) flattened so that one gather fetches a row of A logits.
        flat = logits.permute(0, 3, 4, 1, 2).reshape(-1, self.config.n_actions)
        r0, r1, w = field_rows(states, self.config, batch)
        p0 = F.softmax(flat[r0], dim=-1)
        p1 = F.softmax(flat[r1], dim=-1)
        return p0 + (p1 - p0) * w

    def field_table(self, logits: torch.Tensor) -> torch.Tensor:
        """Per-cell, per-heading-bin probabilities ``(B, n, n, Hb, A)`` (rows sum to 1)."""
        return F.softmax(logits.permute(0, 3, 4, 1, 2), dim=-1)

def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
