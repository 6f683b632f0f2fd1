"""End-to-end navigation (paper Tables IV and V): six controllers, budgets, LiDAR or oracle maps.

Polygon environments with the start/goal pair at the maximal link diameter, both directions,
several trials, initial heading along the A* path, no global path guidance. Any map a user
points at (ROS ``map.yaml`` with start and goal, BARN grids) runs the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..controllers import CONTROLLER_NAMES, ControllerConfig, make_controller
from ..dynamics import BicycleParams
from ..maps import MapTask, OccupancyGrid
from ..navigation import EpisodeConfig, run_episode
from ..samplers import cuniform_sampler
from .common import load_cfu_sampler

__all__ = ["NavEvalConfig", "nav_item", "run_nav_item"]


@dataclass(frozen=True)
class NavEvalConfig:
    controllers: tuple[str, ...] = CONTROLLER_NAMES
    budgets: tuple[int, ...] = (128, 256, 512, 1024, 2048, 4096)
    trials: int = field(default=3, metadata={"range": (1, 100)})
    perceptions: tuple[str, ...] = ("lidar", "oracle")
    max_time_s: float = 30.0


@lru_cache(maxsize=2)
def _samplers(model: str | None, vehicle: BicycleParams) -> dict:
    out = {"c-uniform": cuniform_sampler(vehicle)}
    if model:
        out["cfu"] = load_cfu_sampler(model, vehicle)
    return out


def nav_item(env_key: str, task_index: int, trial: int, controller: str, budget: int, perception: str) -> str:
    return f"{env_key}|t{task_index}|r{trial}|{controller}|{budget}|{perception}"


def run_nav_item(grid: OccupancyGrid, task: MapTask, key: str, controller: str, budget: int, perception: str, seed: int, model: str | None, cfg: NavEvalConfig) -> dict:
    ctrl_cfg = ControllerConfig(budget=budget)
    ctrl = make_controller(controller, ctrl_cfg, _samplers(model, ctrl_cfg.vehicle), seed=seed)
    ep = EpisodeConfig(perception=perception, max_time_s=cfg.max_time_s, record=True)
    res = run_episode(grid, task, ctrl, ep, np.random.default_rng(seed))
    traj = res.trajectory
    return {
        "key": key,
        "controller": controller,
        "budget": budget,
        "perception": perception,
        "outcome": res.outcome,
        "time_s": round(res.time_s, 2),
        "path_length_m": round(res.path_length_m, 3),
        "cycle_ms_median": round(res.cycle_ms_median, 2),
        "final_xy": [round(float(v), 3) for v in traj[-1][:2]] if traj is not None else None,
        "trajectory": np.round(traj[:, :3], 3).tolist() if traj is not None else None,
    }

