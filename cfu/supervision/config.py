"""Supervision settings and the cell discretisation of ``(x, y, theta)``."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..dynamics import steering_bins

__all__ = ["SupervisionConfig", "Discretisation", "POLYGON_GROUND_TRUTH"]


@dataclass(frozen=True)
class SupervisionConfig:
    """Dynamics, discretisation and checks of C-Uniform / CFU supervision.

    Defaults are the CFU training settings of ``docs/method.md`` sections 2-5: 2.5 m/s, 0.2 s,
    6 steps, 31 steering bins in +-30 deg, cells of 0.1 m x 0.1 m x 6 deg.
    """

    speed_mps: float = field(default=2.5, metadata={"range": (1e-3, None)})
    dt_s: float = field(default=0.2, metadata={"range": (1e-4, None)})
    steps: int = field(default=6, metadata={"range": (1, 100)})
    n_actions: int = field(default=31, metadata={"range": (2, 255)})
    max_steer_rad: float = field(default=math.radians(30.0), metadata={"range": (1e-3, 1.5)})
    wheelbase_m: float = field(default=0.324, metadata={"range": (1e-3, None)})
    cell_xy_m: float = field(default=0.1, metadata={"range": (1e-3, None)})
    n_headings: int = field(default=60, metadata={"range": (4, 3600)})
    inflation_m: float = field(default=0.0, metadata={"range": (0.0, None)})
    segment_points: int = field(default=8, metadata={"range": (0, 1000)})
    check_segments: bool = True
    check_cell_centre: bool = True
    # Graph arcs are collision-checked along the swept segment from each perturbed start point
    # (stricter than the reference, which checks the level-set states only; docs/design.md).
    check_edges: bool = True
    # Which maximum flow becomes the policy: "spread" (the maximally spread one, this project's
    # default) or "max" (whichever the max-flow solver returns, the reference's); maxflow.py.
    flow: str = field(default="spread", metadata={"choices": ("spread", "max")})
    perturbation_divisor: float = field(default=2.01, metadata={"range": (2.0, None)})
    reps_per_cell: int = field(default=16, metadata={"range": (1, 100_000)})
    rep_subdivisions: int = field(default=4, metadata={"range": (1, 64)})

    @property
    def cell_theta_rad(self) -> float:
        return 2.0 * math.pi / self.n_headings

    @property
    def thresholds(self) -> tuple[float, float, float]:
        return (self.cell_xy_m, self.cell_xy_m, self.cell_theta_rad)

    @property
    def step_m(self) -> float:
        return self.speed_mps * self.dt_s

    @property
    def horizon_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def actions_rad(self) -> np.ndarray:
        return steering_bins(self.n_actions, self.max_steer_rad)

    @property
    def heading_increments_rad(self) -> np.ndarray:
        """Heading change of each action in one step (float64)."""
        return self.speed_mps / self.wheelbase_m * np.tan(self.actions_rad.astype(np.float64)) * self.dt_s

    def dynamics_key(self) -> str:
        """Hash of everything that shapes the open-space level sets and policy."""
        d = asdict(self)
        d.pop("inflation_m")  # no obstacle in open space
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


POLYGON_GROUND_TRUTH = SupervisionConfig(speed_mps=1.25, dt_s=0.1, steps=24)


@dataclass(frozen=True)
class Discretisation:
    """``index = round(state / threshold)``; cell centres at integer multiples (origin is a centre).

    Heading indices wrap into ``[-(n/2 - 1), n/2]`` (``-n/2`` merged into ``+n/2``). A dense
    volume of ``(2R + 1)^2 * n_headings`` cells covers every reachable cell and serves as a
    perfect hash for lookups.
    """

    cell_xy_m: float
    n_headings: int
    radius_cells: int

    @classmethod
    def for_config(cls, config: SupervisionConfig) -> Discretisation:
        reach = config.steps * config.step_m
        return cls(config.cell_xy_m, config.n_headings, int(math.ceil(reach / config.cell_xy_m)) + 2)

    @property
    def cell_theta_rad(self) -> float:
        return 2.0 * math.pi / self.n_headings

    @property
    def side(self) -> int:
        return 2 * self.radius_cells + 1

    @property
    def volume_size(self) -> int:
        return self.side * self.side * self.n_headings

    def heading_index(self, theta: np.ndarray) -> np.ndarray:
        half = self.n_headings // 2
        k = np.rint(np.asarray(theta, dtype=np.float64) / self.cell_theta_rad).astype(np.int64)
        return (k + (half - 1)) % self.n_headings - (half - 1)

    def index(self, states: np.ndarray) -> np.ndarray:
        """Integer cell ``(ix, iy, ith)`` of states ``(..., 3)``."""
        states = np.asarray(states)
        out = np.empty(states.shape[:-1] + (3,), dtype=np.int64)
        out[..., 0] = np.rint(states[..., 0] / self.cell_xy_m)
        out[..., 1] = np.rint(states[..., 1] / self.cell_xy_m)
        out[..., 2] = self.heading_index(states[..., 2])
        return out

    def centre(self, cells: np.ndarray) -> np.ndarray:
        """World ``(x, y, theta)`` of cell centres (float32)."""
        cells = np.asarray(cells)
        out = np.empty(cells.shape[:-1] + (3,), dtype=np.float32)
        out[..., 0] = cells[..., 0] * self.cell_xy_m
        out[..., 1] = cells[..., 1] * self.cell_xy_m
        out[..., 2] = cells[..., 2] * self.cell_theta_rad
        return out

    def flat(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat index into the dense volume, and whether each cell lies inside it."""
        cells = np.asarray(cells, dtype=np.int64)
        r = self.radius_cells
        ix = cells[..., 0] + r
        iy = cells[..., 1] + r
        ih = cells[..., 2] + (self.n_headings // 2 - 1)
        inside = (ix >= 0) & (ix < self.side) & (iy >= 0) & (iy < self.side)
        flat = (np.clip(ix, 0, self.side - 1) * self.side + np.clip(iy, 0, self.side - 1)) * self.n_headings + ih
        return flat, inside

    def unflat(self, flat: np.ndarray) -> np.ndarray:
        flat = np.asarray(flat, dtype=np.int64)
        ih = flat % self.n_headings
        rest = flat // self.n_headings
        iy = rest % self.side
        ix = rest // self.side
        return np.stack([ix - self.radius_cells, iy - self.radius_cells, ih - (self.n_headings // 2 - 1)], axis=-1)
