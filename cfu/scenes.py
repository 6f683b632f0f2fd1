"""Local scenes: a robot pose in a global environment and the local map it perceives there."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .envs import Environment
from .grid import GridGeometry, signed_distance
from .perception import LidarSpec, LocalMapSpec, local_map_from_scan, oracle_local_map, simulate_scan

__all__ = ["SceneSpec", "LocalScene", "sample_pose", "make_scene"]


@dataclass(frozen=True)
class SceneSpec:
    """How local scenes are drawn (paper Sec. "Local Perception Data Pipeline")."""

    clearance_m: float = field(default=0.2, metadata={"range": (0.0, None)})
    perception: str = field(default="lidar", metadata={"choices": ("lidar", "oracle")})
    lidar: LidarSpec = LidarSpec(n_beams=720, max_range_m=4.0)
    local_map: LocalMapSpec = LocalMapSpec()
    region: str = field(default="field", metadata={"choices": ("field", "map")})


@dataclass
class LocalScene:
    """A robot-centred local occupancy (robot at the centre facing +x) and where it was taken."""

    occupancy: np.ndarray
    pose: np.ndarray
    resolution_m: float = 0.05

    @property
    def geometry(self) -> GridGeometry:
        return GridGeometry.centred(self.occupancy.shape[0], self.resolution_m)

    @property
    def sdf(self) -> np.ndarray:
        return signed_distance(self.occupancy, self.resolution_m)


def sample_pose(env: Environment, rng: np.random.Generator, spec: SceneSpec) -> np.ndarray:
    """A uniformly random collision-free pose ``(x, y, theta)`` with ``clearance_m`` and random yaw.

    ``region="field"`` restricts positions to the environment's obstacle field when it has one
    (BARN maps pad 2 m of empty space on both sides, where a local map would hold little).
    """
    grid = env.grid
    ok = grid.sdf >= spec.clearance_m
    if spec.region == "field" and "field_bounds_m" in env.meta:
        x0, x1, y0, y1 = env.meta["field_bounds_m"]
        rr, cc = np.mgrid[0 : grid.occupied.shape[0], 0 : grid.occupied.shape[1]]
        xy = grid.geometry.pixel_to_world(rr, cc)
        ok &= (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)
    cells = np.argwhere(ok)
    if len(cells) == 0:
        raise ValueError(f"{env.name}: no free cell with clearance {spec.clearance_m} m")
    r, c = cells[rng.integers(len(cells))]
    jitter = rng.uniform(-0.5, 0.5, size=2) * grid.resolution_m
    xy = grid.geometry.pixel_to_world(np.array(r), np.array(c)) + jitter
    return np.array([xy[0], xy[1], rng.uniform(-np.pi, np.pi)])


def make_scene(env: Environment, pose: np.ndarray, spec: SceneSpec, rng: np.random.Generator | None = None) -> LocalScene:
    """Perceive the local map at ``pose`` with the simulated LiDAR (or the oracle)."""
    if spec.perception == "oracle":
        lm = oracle_local_map(env.grid, pose, spec.local_map)
    else:
        scan = simulate_scan(env.grid, pose, spec.lidar, rng)
        lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, spec.local_map)
    return LocalScene(lm.occupancy, np.asarray(pose, dtype=np.float64), spec.local_map.resolution_m)
