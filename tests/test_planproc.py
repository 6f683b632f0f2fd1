"""The planner in its own process (``control.plan_process``): the same plans as in-process, and
what happens when the child dies or cannot start. Real child processes, real onnxruntime
sessions; nothing here waits on a duration except for a child to (re)start."""

import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cfu.envs import BarnSettings, generate_barn_env
from cfu.perception import LidarSpec, simulate_scan
from drivers.rplidar.scan import LidarScan
from onboard.config import load_config
from onboard.core import CycleInputs
from onboard.estimation import StampedPose
from onboard.planner import Planner, build_controller
from onboard.planproc import PlanProcess, PlanProcessError, start_planner

ROOT = Path(__file__).resolve().parents[1]


def _config(**control):
    cfg = load_config(ROOT / "config" / "robot.yaml")
    mpc = replace(cfg.control.mpc, budget=512)
    return replace(cfg, control=replace(cfg.control, mpc=mpc, plan_process=True, **control))


def _inputs(seed: int, budget: int = 512) -> CycleInputs:
    env = generate_barn_env(np.random.default_rng(seed), BarnSettings(0.25, 3))
    s = simulate_scan(env.grid, np.array([2.5, 0.3, 0.2]), LidarSpec(n_beams=720, max_range_m=8.0))
    scan = LidarScan(s.ranges_m.astype(np.float32), s.angles_rad.astype(np.float32), 10.0, 0.1, seed)
    pose = StampedPose(10.0, 2.5, 0.3, 0.2)
    path = np.stack([np.linspace(0.0, 3.0, 12), 0.2 * np.sin(np.linspace(0.0, 2.0, 12))], axis=1).astype(np.float32)
    return CycleInputs(10.0, scan, pose, pose, 0.8, np.array([3.0, 0.4], np.float32), path, 3.2, budget, {"t": 10.0})


def _same(a, b) -> None:
    assert (a.steer_rad, a.speed_mps, a.accel_mps2) == (b.steer_rad, b.speed_mps, b.accel_mps2)
    assert a.critics == b.critics and a.route_blocked == b.route_blocked and a.collision_ahead_m == b.collision_ahead_m
    np.testing.assert_array_equal(a.local_map.sdf, b.local_map.sdf)
    np.testing.assert_array_equal(a.local_map.occupancy, b.local_map.occupancy)


@pytest.fixture(scope="module")
def proc():
    p = PlanProcess(_config())
    yield p
    p.close()


@pytest.mark.parametrize("controller", ["cfu-mppi", "mppi"])  # MPPI's warm start shows a lost reset
def test_the_plan_process_plans_what_the_planner_in_this_process_plans(proc, controller):
    cfg = _config(controller=controller)
    if controller != "cfu-mppi":
        proc = PlanProcess(cfg)
    here = Planner(cfg, build_controller(cfg)[0])
    proc.reset()
    # A warm-started sequence, a reset (a new goal: forwarded to the child), and one more plan.
    for seed in (0, 1):
        _same(proc.compute(_inputs(seed)), here.compute(_inputs(seed)))
    proc.reset()
    here.reset()
    a, b = proc.compute(_inputs(2, budget=256)), here.compute(_inputs(2, budget=256))
    _same(a, b)
    assert a.control is None and b.control is not None  # the rollouts stay in the child
    assert proc.cpu_time_s() > 0.0
    if controller == "cfu-mppi":
        assert proc.provider == "CPUExecutionProvider"
    else:
        proc.close()


def test_a_dead_plan_process_fails_each_plan_at_once_and_a_new_one_takes_over(proc):
    proc.compute(_inputs(0))
    first = proc.pid
    os.kill(first, signal.SIGKILL)
    with pytest.raises(PlanProcessError, match="planner process"):
        proc.compute(_inputs(0))
    deadline = time.monotonic() + 180.0  # a child's start: seconds on a slow machine
    while True:
        try:
            res = proc.compute(_inputs(1))
            break
        except PlanProcessError:
            assert time.monotonic() < deadline, "no new planner process"
            time.sleep(0.2)
    assert proc.pid != first and proc.restarts == 1 and np.isfinite(res.steer_rad)


def test_a_plan_process_that_cannot_start_raises_what_the_child_raised(tmp_path):
    cfg = _config()
    cfg = replace(cfg, model=replace(cfg.model, path=str(tmp_path / "missing.onnx")))
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        start_planner(cfg)


def test_a_failing_plan_is_the_parents_exception_and_the_child_stays(proc):
    bad = _inputs(0)
    bad = replace(bad, scan=replace(bad.scan, angles_rad=bad.scan.angles_rad[:10]))  # 720 ranges, 10 angles
    pid = proc.pid
    with pytest.raises(ValueError):
        proc.compute(bad)
    assert proc.pid == pid and np.isfinite(proc.compute(_inputs(1)).steer_rad)


def test_busy_wait_needs_the_plan_process():
    from onboard.config import ConfigError

    cfg = load_config(ROOT / "config" / "robot.yaml")
    with pytest.raises(ConfigError, match="plan_busy_wait"):
        replace(cfg.control, plan_process=False, plan_busy_wait=True)


def test_a_busy_waiting_plan_process_plans_the_same_and_keeps_its_core_between_plans(proc):
    cfg = _config(plan_busy_wait=True)
    busy = PlanProcess(cfg)
    try:
        here = Planner(cfg, build_controller(cfg)[0])  # fresh, as the child: the same stream
        _same(busy.compute(_inputs(0)), here.compute(_inputs(0)))
        used = {}
        for name, p in (("busy", busy), ("sleeping", proc)):
            before = p.cpu_time_s()
            time.sleep(1.0)  # no plan asked: the busy child polls, the other sleeps in recv
            p.compute(_inputs(1))
            used[name] = p.cpu_time_s() - before
        # The busy child spent the second polling (a core's worth where one is free, at least a
        # third of one on a loaded machine); the sleeping one only its plan.
        assert used["busy"] > 0.3 and used["busy"] > used["sleeping"] + 0.2, used
    finally:
        busy.close()
