"""Worlds and runs for the lockstep tests (imported by them; pytest puts tests/ on the path)."""

from pathlib import Path

import numpy as np

from cfu.maps import GridGeometry, OccupancyGrid, save_ros_map
from onboard.lockstep import LockstepSim
from onboard.planner import build_controller
from onboard.sim import load_world

RES = 0.05


def box_world(tmp_path: Path, size_m: tuple[float, float], walls=(), name: str = "world") -> Path:
    """A ROS map of ``size_m`` with an outer wall (0.15 m) and boxes ``(x0, y0, x1, y1)`` [m] occupied."""
    w, h = size_m
    geom = GridGeometry((int(round(h / RES)), int(round(w / RES))), RES, (0.0, 0.0))
    occ = np.zeros(geom.shape, bool)
    occ[:3, :] = occ[-3:, :] = True
    occ[:, :3] = occ[:, -3:] = True
    ys, xs = np.mgrid[0 : geom.shape[0], 0 : geom.shape[1]]
    cx, cy = (xs + 0.5) * RES, (geom.shape[0] - 1 - ys + 0.5) * RES
    for x0, y0, x1, y1 in walls:
        occ |= (cx >= x0) & (cx <= x1) & (cy >= y0) & (cy <= y1)
    return save_ros_map(tmp_path / f"{name}.yaml", OccupancyGrid(occ, geom))


def run_lockstep(cfg, time_limit_s: float, replan: bool = False):
    """The configured sim world in lockstep (0.02 s modelled per plan) until arrival or the limit:
    ``(sim, result)``; ``replan``: with the world's global planner for re-plans."""
    w = load_world(cfg)
    controller, _ = build_controller(cfg)
    sim = LockstepSim(cfg, controller, w.grid, w.mission, 0.02, None, None, replanner=w.replanner() if replan else None)
    try:
        res = sim.run(time_limit_s, stop_on_arrival=True)
    finally:
        sim.close()
    return sim, res
