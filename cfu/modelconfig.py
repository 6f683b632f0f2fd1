"""The learned sampler's architecture and geometry, without torch (the robot reads them from the
model's metadata): :class:`ModelConfig`, the presets, and the field lookup's constants."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

__all__ = ["ModelConfig", "PRESETS", "field_constants"]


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
    field_headings: int = field(default=32, metadata={"range": (1, 360)})
    field_rank: int = field(default=16, metadata={"range": (1, 1024)})
    # The policy field covers the cells the supervision reaches (robot-frame metres): a rollout
    # from the origin cannot get far behind the robot within the training horizon, and lookups
    # outside clamp to the field's edge. 1.2 s at 2.5 m/s reaches x >= -1.2 m, |y| <= 2.4 m.
    field_x_range_m: tuple[float, float] = (-1.4, 3.0)
    field_y_half_m: float = field(default=2.6, metadata={"range": (0.0, 100.0)})
    n_actions: int = field(default=31, metadata={"range": (2, 255)})
    map_size: int = field(default=121, metadata={"range": (3, 4001)})
    map_resolution_m: float = field(default=0.05, metadata={"range": (1e-3, 1.0)})
    cell_xy_m: float = field(default=0.1, metadata={"range": (1e-3, 1.0)})
    sdf_clip_m: tuple[float, float] = (-0.5, 2.0)

    @property
    def field_stride(self) -> int:
        """Map pixels per supervision cell (the field head's stem stride)."""
        stride = self.cell_xy_m / self.map_resolution_m
        if abs(stride - round(stride)) > 1e-6:
            raise ValueError("cell_xy_m must be a whole number of map pixels")
        return int(round(stride))

    @property
    def stem_stride(self) -> int:
        """The U-Net runs on the cell grid for the field head, on the map's pixels for the MLP head."""
        return self.field_stride if self.head == "field" else 1

    @property
    def field_size(self) -> int:
        """Cells per side of the (uncropped) cell grid the U-Net runs on."""
        return (self.map_size - 1) // self.field_stride + 1

    @property
    def field_crop(self) -> tuple[int, int, int, int]:
        """``(row0, rows, col0, cols)`` of the policy field inside the cell grid."""
        n = self.field_size
        half = (n - 1) // 2
        c0 = max(0, half + int(math.floor(self.field_x_range_m[0] / self.cell_xy_m + 1e-6)))
        c1 = min(n - 1, half + int(math.ceil(self.field_x_range_m[1] / self.cell_xy_m - 1e-6)))
        ny = int(math.ceil(self.field_y_half_m / self.cell_xy_m - 1e-6))
        r0, r1 = max(0, half - ny), min(n - 1, half + ny)
        return r0, r1 - r0 + 1, c0, c1 - c0 + 1

    @property
    def grid_size(self) -> int:
        """Side of the grid the U-Net sees before padding (cells or pixels)."""
        return self.field_size if self.head == "field" else self.map_size

    @property
    def padded_size(self) -> int:
        m = 2**self.unet_depth
        return int(math.ceil(self.grid_size / m) * m)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["sdf_clip_m"] = list(self.sdf_clip_m)
        d["field_x_range_m"] = list(self.field_x_range_m)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        d = dict(d)
        for key in ("sdf_clip_m", "field_x_range_m"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


PRESETS: dict[str, ModelConfig] = {
    # The paper's network: U-Net base 16, 2048-wide two-layer MLP (~4.5 M multiply-adds per state).
    "paper": ModelConfig(head="mlp", unet_base=16, unet_depth=4, mlp_width=2048),
    # A small MLP head, for comparisons at a CPU-friendly cost.
    "mlp-small": ModelConfig(head="mlp", unet_base=8, unet_depth=4, feature_channels=32, mlp_width=256),
    # Policy-field heads (U-Net on the 0.1 m cell grid, depth 3 there = depth 4 on the map).
    "field": ModelConfig(head="field", unet_base=16, unet_depth=3, feature_channels=64, field_headings=32, field_rank=24),
    # Rank 8 (plus the decoder's bias): the rank-r log-linear fit of the supervision's own tables
    # (free embeddings per state) leaves KL 0.084 nats at r = 8, 0.046 at 12, 0.025 at 16, and each
    # step of rank costs the sampler graph ~0.06 ms at K = 1024 (docs/design.md).
    "field-small": ModelConfig(head="field", unet_base=8, unet_depth=3, feature_channels=32, field_headings=32, field_rank=8),
}


def field_constants(config: ModelConfig) -> dict[str, list]:
    """The affine map from a state ``(x, y, theta)`` to its field row (see :func:`field_rows`):
    ``v = s * scale + offset``, the heading wrapped (``v - floor(v * wrap) * period``), floored,
    clamped to ``[0, hi]``, then ``row = f . coef``: the state's nearest cell and nearest heading
    bin (bin ``j`` at ``-pi + 2 pi j / Hb``; the heading offset carries the ``+ 0.5`` of rounding).
    Shared with ``cfu.samplers.FieldPolicy`` and the exported sampler graph."""
    n, hb = config.field_size, config.field_headings
    half = (n - 1) // 2
    r0, nr, c0, nc = config.field_crop
    inv = 1.0 / config.cell_xy_m
    return {
        "scale": [inv, -inv, hb / (2 * math.pi)],
        "offset": [half + 0.5 - c0, half + 0.5 - r0, hb / 2 + 0.5],
        "wrap": [0.0, 0.0, 1.0 / hb],
        "period": [0.0, 0.0, float(hb)],
        "hi": [nc - 1, nr - 1, hb - 1],
        "coef": [hb, nc * hb, 1],
    }


