"""Arriving like a robot, in lockstep: the runtime with the fakes backs out of a wall and a dead end,
and re-plans around a door that is closed in the world (cfu.navigator through onboard.core)."""

import math
from dataclasses import replace
from pathlib import Path

import pytest
from lockstep_helpers import box_world, run_lockstep

from onboard.config import load_config
from onboard.sim import sim_config

ROOT = Path(__file__).resolve().parents[1]


def _run(world: Path, start, goal, time_limit_s: float = 40.0, seed: int = 0, **control):
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = replace(cfg, sim=replace(cfg.sim, world=str(world), start_pose=tuple(start), goal_xy_m=tuple(goal)),
                  control=replace(cfg.control, controller="mppi", seed=seed,
                                  mpc=replace(cfg.control.mpc, budget=512, vehicle=replace(cfg.control.mpc.vehicle, max_speed_mps=1.0)),
                                  **{"map": str(world), **control}))
    return run_lockstep(sim_config(cfg), time_limit_s, replan=True)


def _events(sim) -> list[str]:
    return [e for _, e in sim.core.navigator.events] if sim.core.navigator is not None else []


@pytest.mark.slow
def test_a_car_facing_a_wall_40_cm_away_backs_out_and_arrives(tmp_path):
    # A 6 x 3 m room; the car's nose (0.4 m ahead of the rear axle) 0.4 m from the left wall, the goal behind it.
    world = box_world(tmp_path, (6.0, 3.0), [])
    x0 = 0.15 + 0.4 + 0.4
    sim, res = _run(world, (x0, 1.5, math.pi), (5.0, 1.5))
    assert res.success and not res.collided, (res.summary.outcome, _events(sim))
    assert sim.core.navigator.recoveries_total >= 1
    backups = [r for r in res.records if r.get("nav") == "backup"]
    assert backups and min(r["cmd"][1] for r in backups) < 0.0  # it really drove backwards


@pytest.mark.slow
def test_a_car_in_a_dead_end_backs_out_and_arrives(tmp_path):
    # A 1.0 m wide, 3 m deep dead-end corridor off a 4 m room; the car inside facing its closed end.
    walls = [(2.0, 0.0, 5.0, 1.5), (2.0, 2.5, 5.0, 4.0)]  # the corridor y in [1.5, 2.5], x from 2 to the end wall
    world = box_world(tmp_path, (5.0, 4.0), walls)
    sim, res = _run(world, (4.1, 2.0, 0.0), (0.8, 3.2), time_limit_s=60.0)
    assert res.success and not res.collided, (res.summary.outcome, _events(sim))
    assert sim.core.navigator.recoveries_total >= 1


@pytest.mark.slow
def test_a_door_closed_in_the_world_makes_the_car_replan_through_the_other_and_arrive(tmp_path):
    # Two rooms side by side along y, joined by two doors; the robot's map has both open, so the
    # route goes through the near one (x 2-3), which is closed in the world: the car re-plans and
    # takes the far door (x 8-9).
    wall = [(0.0, 1.8, 2.0, 2.2), (3.0, 1.8, 8.0, 2.2), (9.0, 1.8, 10.0, 2.2)]
    prior = box_world(tmp_path, (10.0, 4.0), wall, "prior")
    world = box_world(tmp_path, (10.0, 4.0), wall + [(2.0, 1.8, 3.0, 2.2)], "world")
    sim, res = _run(world, (0.8, 0.9, 0.0), (2.5, 3.1), time_limit_s=90.0, map=str(prior))
    assert res.success and not res.collided, (res.summary.outcome, _events(sim))
    assert sim.core.replans >= 1
