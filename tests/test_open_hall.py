"""An open hall is not a blind LiDAR: the blind check counts returns out to the S2's reach (30 m in
DenseBoost), beyond the local map's range, and the fake S2 reports what it does (walls to 30 m,
distance 0 beyond); a covered window (no return at all, or every beam a few centimetres away) is
still blind (onboard.plausibility.LidarPlausibility, drivers.rplidar.fake.FakeS2Device.cover)."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cfu.maps import GridGeometry, OccupancyGrid, save_ros_map
from onboard.config import load_config
from onboard.lockstep import LockstepSim
from onboard.planner import build_controller
from onboard.plausibility import LidarPlausibility
from onboard.sim import load_world, sim_config

ROOT = Path(__file__).resolve().parents[1]
RES = 0.05


def test_far_returns_count_as_seen_and_a_cover_or_nothing_is_blind():
    check = LidarPlausibility(0.05, 3, 0.05, min_range_m=0.15, max_range_m=12.0)
    n = 1600
    hall = np.full(n, np.inf, np.float32)
    hall[: n // 2] = np.linspace(12.5, 29.0, n // 2)  # walls 12.5-29 m away on one side, nothing in reach on the other
    assert check.check(hall, None) is None
    assert check.valid_fraction == pytest.approx(0.5) and check.in_range_fraction == 0.0
    assert check.check(np.full(n, 0.03, np.float32), None) == "lidar blind"  # a hand over the window
    assert check.near_fraction == 1.0
    assert check.check(np.full(n, np.inf, np.float32), None) == "lidar blind"  # covered: no return at all


def _hall(tmp_path: Path, size_m: float) -> Path:
    n = round(size_m / RES)
    occ = np.zeros((n, n), bool)
    occ[:3, :] = occ[-3:, :] = True
    occ[:, :3] = occ[:, -3:] = True
    return save_ros_map(tmp_path / "hall.yaml", OccupancyGrid(occ, GridGeometry((n, n), RES, (0.0, 0.0))))


def _sim(world: Path, start, goal, hooks=None) -> LockstepSim:
    """config/sim.yaml as shipped (CFU-MPPI, K 2048, its fake S2), towards the goal alone."""
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = sim_config(replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=start, goal_xy_m=goal),
                             control=replace(cfg.control, map="")))
    w = load_world(cfg)
    controller, _ = build_controller(cfg)
    return LockstepSim(cfg, controller, w.grid, w.mission, 0.02, None, hooks)


@pytest.mark.slow
def test_a_25_m_open_hall_raises_no_blind_fault(tmp_path):
    # From the middle of a 25 m hall every wall is 12.5 m or more away: beyond the local map's
    # 12 m, and beyond the fake's 8 m as it shipped (30 of 49 such runs latched "lidar blind").
    sim = _sim(_hall(tmp_path, 25.0), (12.5, 12.5, 0.3), (20.0, 16.0))
    try:
        res = sim.run(3.0, stop_on_arrival=True)
    finally:
        sim.close()
    assert "fault:lidar blind" not in res.summary.faults, res.summary.faults
    assert sim.core.lidar_check.valid_fraction > 0.9
    assert any(not r["brake"] and r["cmd"][1] > 0.5 for r in res.records), "it never drove"


@pytest.mark.slow
@pytest.mark.parametrize("cover_m", [None, 0.03], ids=["no return", "returns at 3 cm"])
def test_a_covered_lidar_in_the_hall_is_blind_brakes_and_drives_again_uncovered(tmp_path, cover_m):
    def hooks(sim, t):
        if math.isclose(t, 1.5):
            sim.lidar.device.cover(cover_m)
        elif math.isclose(t, 2.5):
            sim.lidar.device.uncover()

    sim = _sim(_hall(tmp_path, 25.0), (12.5, 12.5, 0.3), (20.0, 16.0), hooks)
    try:
        res = sim.run(4.0, stop_on_arrival=False)
    finally:
        sim.close()
    assert res.summary.faults.get("fault:lidar blind", 0) >= 1
    # Covered scans are not used: braked at the latest when the last clear one is stale (the
    # simulator re-arms itself while that one is fresh; the robot waits for a person).
    braked_by = 1.5 + 0.1 + sim.config.lidar.stale_after_s + sim.config.period_s  # a revolution, stale, a tick
    covered = [r for r in res.records if braked_by <= r["t"] < 2.5]
    assert covered and all(r["brake"] for r in covered)
    assert any(not r["brake"] for r in res.records if r["t"] > 3.2)  # fresh scans, re-armed (the sim re-arms itself)
