"""Slow configurations and the actuator's slowest speed, in lockstep: the VESC brakes any speed
below its minimum ERPM (0.225 m/s), so a plan that wants to move slowly must drive at that floor and
a plan that stops must stop, never alternating the two (onboard.planner.floor_command)."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lockstep_helpers import run_lockstep

from cfu.controllers import ControllerConfig, ControlResult
from cfu.maps import GridGeometry, OccupancyGrid, save_ros_map
from onboard.config import load_config
from onboard.planner import DRIVE_FLOOR_MARGIN, Planner, floor_command
from onboard.sim import sim_config

ROOT = Path(__file__).resolve().parents[1]
RES = 0.05
FLOOR = 0.225  # m/s: 900 ERPM at 4000 ERPM per m/s (config/sim.yaml)
DRIVE = DRIVE_FLOOR_MARGIN * FLOOR


def test_a_slow_plan_that_keeps_moving_drives_at_the_floor_and_one_that_stops_stops():
    moving = np.full(10, 0.15)  # the rollout keeps going at 0.15 m/s
    stopping = np.array([0.15, 0.1, 0.05] + [0.0] * 7)
    # Moving at the floor, v + a dt just below it: on at the floor, not a brake.
    assert floor_command(0.2, 0.23, moving, FLOOR, DRIVE) == DRIVE
    assert floor_command(0.2, 0.23, stopping, FLOOR, DRIVE) == 0.0
    # Fast enough: the plan's own target.
    assert floor_command(0.4, 0.35, moving, FLOOR, DRIVE) == 0.4
    # Hysteresis: 0.15 m/s planned keeps a moving robot going but does not start a stopped one.
    assert floor_command(0.02, 0.0, moving, FLOOR, DRIVE) == 0.0
    assert floor_command(0.02, 0.0, np.full(10, 0.3), FLOOR, DRIVE) == DRIVE
    # Reverse, where the controller plans it.
    assert floor_command(-0.1, -0.23, np.full(10, -0.2), FLOOR, DRIVE) == -DRIVE


class _FixedPlan:
    """A controller whose plan is given: the accelerations ``accel_mps2`` (T,) and the rollout's
    speeds ``speeds_mps`` (T,) after the state now."""

    def __init__(self, accel_mps2, speeds_mps):
        self.accel_mps2, self.speeds_mps = np.asarray(accel_mps2, np.float32), np.asarray(speeds_mps, np.float32)

    def command(self, speed_mps, goal_xy, local_map, *args, **kwargs) -> ControlResult:
        states = np.zeros((len(self.speeds_mps) + 1, 4), np.float32)
        states[0, 3], states[1:, 3] = speed_mps, self.speeds_mps
        states[1:, 0] = np.cumsum(self.speeds_mps) * 0.1
        nominal = np.stack([self.accel_mps2, np.zeros_like(self.accel_mps2)], axis=1)
        return ControlResult(float(nominal[0, 0]), 0.0, nominal, states, None, None, 0.0, 1.0, {})


GOES_ON, STOPS = np.full(20, 0.21), np.r_[0.21, 0.12, 0.04, np.zeros(17)]
AT_FLOOR = np.full(20, 0.5)  # the default planning floor (0.5 m/s): its rollouts cannot slow below it


@pytest.mark.parametrize("min_speed_mps, speed_mps, accel_mps2, speeds_mps, expected", [
    # Plans stops (min_speed_mps 0), moving at 0.23 m/s, a = -0.2 m/s^2 (v + a dt = 0.21 m/s, which
    # the VESC brakes): the rollout decides. Before, a < 0 meant a brake whatever the plan went on to do.
    (0.0, 0.23, np.full(20, -0.2), GOES_ON, DRIVE),
    (0.0, 0.23, np.full(20, -0.2), STOPS, 0.0),
    # The default planning floor, driving off: the first a is -0.9 (MPPI's noise) but the plan speeds
    # up over the next second: the floor, not a brake between two floor commands as before.
    (0.5, 0.01, np.r_[-0.9, np.full(19, 1.0)], AT_FLOOR, DRIVE),
    # ... and one that slows down all along (a goal inside the turning circle) stays braked.
    (0.5, 0.01, np.full(20, -0.4), AT_FLOOR, 0.0),
], ids=["plans stops, goes on", "plans stops, stops", "planning floor, drives off", "planning floor, slows down"])
def test_a_plan_below_the_floor_goes_on_at_the_floor_or_stops(min_speed_mps, speed_mps, accel_mps2, speeds_mps,
                                                              expected):
    cfg = load_config(ROOT / "config" / "sim.yaml")
    vehicle = replace(cfg.control.mpc.vehicle, min_speed_mps=min_speed_mps, max_speed_mps=1.0)
    cfg = replace(cfg, control=replace(cfg.control, mpc=replace(cfg.control.mpc, vehicle=vehicle)))
    res = Planner(cfg, _FixedPlan(accel_mps2, speeds_mps)).plan(None, speed_mps, np.array([5.0, 0.0]))
    if expected == 0.0:
        assert res.speed_mps < cfg.drive_floor_mps  # a brake (CycleIO.apply)
    else:
        assert res.speed_mps == pytest.approx(expected)


def _room(tmp_path: Path, size_m: float) -> Path:
    """An empty square room with a 0.15 m outer wall."""
    n = round(size_m / RES)
    occ = np.zeros((n, n), bool)
    occ[:3, :] = occ[-3:, :] = True
    occ[:, :3] = occ[:, -3:] = True
    return save_ros_map(tmp_path / "room.yaml", OccupancyGrid(occ, GridGeometry((n, n), RES, (0.0, 0.0))))


def _run(world: Path, max_speed_mps: float, min_speed_mps: float, start, goal, time_limit_s: float):
    """config/sim.yaml towards the goal alone (no map, the paper's cost), CFU-MPPI at K 2048, capped
    at ``max_speed_mps`` in the controller and the actuator."""
    cfg = load_config(ROOT / "config" / "sim.yaml")
    act = cfg.actuator.actuator
    vehicle = replace(cfg.control.mpc.vehicle, max_speed_mps=max_speed_mps, min_speed_mps=min_speed_mps)
    mpc = replace(cfg.control.mpc, cost=ControllerConfig().cost, vehicle=vehicle)
    cfg = sim_config(replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=start, goal_xy_m=goal),
                             actuator=replace(cfg.actuator, actuator=replace(act, max_speed_mps=max_speed_mps)),
                             control=replace(cfg.control, map="", seed=0, mpc=mpc)))
    return cfg, run_lockstep(cfg, time_limit_s)[1]


# 10-12 m across an empty room, in each direction. As shipped, at a 0.5 m/s cap (under the
# controller's default planning floor of 0.5 m/s, so every rollout drove 0.5 m/s and its a was
# noise) v + a dt dithered around the VESC's floor: braked, 0.23 m/s, braked, ... at a mean 0.2 m/s,
# the navigator's stall recovery backed it up again and again, and 7 of 16 such tasks arrived.
@pytest.mark.slow
@pytest.mark.parametrize("max_speed_mps, min_speed_mps, start, goal", [
    (0.5, 0.5, (2.0, 3.0, 0.3), (11.5, 6.0)),
    (0.3, 0.3, (11.5, 6.0, 3.4), (2.0, 3.0)),
], ids=["0.5 m/s, planning floor 0.5", "0.3 m/s, planning floor 0.3"])
def test_a_slow_configuration_arrives_without_alternating_brake_and_floor(tmp_path, max_speed_mps, min_speed_mps,
                                                                          start, goal):
    distance = math.hypot(goal[0] - start[0], goal[1] - start[1])
    cfg, res = _run(_room(tmp_path, 14.0), max_speed_mps, min_speed_mps, start, goal, 3.0 * distance / max_speed_mps)
    assert res.success and not res.collided, res.to_dict()
    # Smoothly: at least 70 % of the cap on average, and once it drives it never brakes and drives
    # off again on the way (a stop at the goal is no restart).
    assert distance / res.time_s >= 0.7 * max_speed_mps, res.to_dict()
    driving = [abs(r["cmd"][1]) >= cfg.drive_floor_mps for r in res.records if r.get("nav") == "drive"]
    restarts = [i for i in range(1, len(driving)) if driving[i] and not driving[i - 1] and any(driving[:i])]
    assert not restarts, f"braked and drove off again at cycles {restarts}"
