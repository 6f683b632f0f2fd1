"""The runtime in simulated time: the control core, the drivers' codecs and the fakes in lockstep.

No test here reads a clock: time is the simulation's, and a plan's compute time is modelled, so
each outcome is the same on a fast, a slow or a loaded machine.
"""

import importlib.util
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cfu.navigator import NavigatorConfig
from onboard.config import load_config
from onboard.lockstep import LockstepSim
from onboard.planner import build_controller
from onboard.replay import read_log, replay
from onboard.runlog import iter_messages
from onboard.runtime import RunLog
from onboard.sim import load_world, run_lockstep, sim_config

ROOT = Path(__file__).resolve().parents[1]


def _config(**sim):
    cfg = load_config(ROOT / "config" / "sim.yaml")
    return sim_config(replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), **sim)))


def _fault_config(**sim):
    """Plain MPPI at 1 m/s towards an open goal: the fault tests exercise the runtime, not the sampler."""
    cfg = _config(goal_xy_m=(3.0, 5.4), **sim)
    mpc = cfg.control.mpc
    mpc = replace(mpc, budget=1024, vehicle=replace(mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc))


def _sim(cfg, hooks=None, compute_time_s=0.02, run_log=None) -> LockstepSim:
    world = load_world(cfg)
    controller, _ = build_controller(cfg)
    return LockstepSim(cfg, controller, world.grid, world.mission, compute_time_s, run_log, hooks)


def _run(cfg, time_limit_s, hooks=None, compute_time_s=0.02):
    sim = _sim(cfg, hooks, compute_time_s)  # compute_time_s also calibrates the starting budget
    try:
        res = sim.run(time_limit_s, stop_on_arrival=False)
    finally:
        sim.close()
    return sim, res


@pytest.mark.slow
def test_lockstep_run_reaches_the_goal_is_deterministic_and_replays(tmp_path):
    res = run_lockstep(_config(), tmp_path / "a")
    assert res.success, res.to_dict()
    s = res.summary
    assert s.outcome == "arrived" and s.cycles > 20 and s.deadline_misses == 0
    rows = read_log(tmp_path / "a" / "run.mcap")
    assert {"config", "scan", "pose", "cycle", "summary"} <= {r["type"] for r in rows}
    if importlib.util.find_spec("matplotlib"):  # the viz extra (the robot install has none: no plot)
        assert (tmp_path / "a" / "report.png").stat().st_size > 10_000

    def strict(text):  # JSON as the standard has it: no NaN or Infinity
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in a JSON file"))

    assert strict((tmp_path / "a" / "summary.json").read_text())["success"] is True
    for _, _, data in iter_messages((tmp_path / "a" / "run.mcap").resolve(), {"/cfu/record"}):
        strict(data)
    report = replay(tmp_path / "a" / "run.mcap")
    assert report["cycles_compared"] > 20 and report["agreement"] >= 0.99
    # Each cycle says what its planner's time went to, and the replay times the same plans.
    planned = [r for r in rows if r["type"] == "cycle" and "planned" in r]
    parts = planned[-1]["parts_ms"]
    assert {"local_map", "cost_table", "init_sample", "init_cost", "mppi", "planner"} <= set(parts)
    assert 0.0 < parts["local_map"] + parts["init_sample"] + parts["mppi"] < parts["planner"]
    timing = report["timing"]
    assert timing["replayed_planner_ms"]["p50"] > 0.0 and timing["logged_planner_ms"]["p50"] > 0.0
    assert timing["ratio_p50"]["compute"] > 0.0
    # The same seed gives the same run, command for command.
    again = run_lockstep(_config(), tmp_path / "b")
    first = [r["cmd"] for r in rows if r["type"] == "cycle"]
    second = [r["cmd"] for r in read_log(tmp_path / "b" / "run.mcap") if r["type"] == "cycle"]
    assert first == second and again.time_s == res.time_s


def _goal_only(seed: int, **control):
    """Straight for the goal, no route: the paper's cost alone (the S-turn's first wall is a trap)."""
    from cfu.controllers import ControllerConfig

    cfg = _config()
    mpc = replace(cfg.control.mpc, cost=ControllerConfig().cost)
    return replace(cfg, control=replace(cfg.control, map="", seed=seed, mpc=mpc, **control))


@pytest.mark.slow
@pytest.mark.parametrize("guard", [False, True])
def test_when_even_the_best_plan_collides_the_robot_stops_short_of_the_wall(guard):
    # From (1.5, 1.5) facing the S-turn's first wall, seed 10 heads for the goal straight into it:
    # MPPI alone drives the best of its colliding plans into it; the collision-ahead cap and brake
    # stop the robot first. (From the world's start pose no goal-only seed 0-15 reaches that wall
    # any more since plans that speed up drive off at the VESC's slowest speed. From here seed 0 did
    # until plans kept to the steering rate; of seeds 0-7, 2 and 6 still did until the normals came
    # from cfu.kernels.noise, a new stream: of seeds 0-15, only 10 does now.)
    # The navigator's recoveries off: this is the collision guard alone (a blocked car would back up).
    no_recovery = NavigatorConfig(recovery=False)
    cfg = _goal_only(10, navigator=no_recovery, **({} if guard else {"collision_approach_decel_mps2": 0.0}))
    cfg = replace(cfg, sim=replace(cfg.sim, start_pose=(1.5, 1.5, 0.8)))
    sim, res = _run(cfg, 6.0)
    cycles = [r for r in res.records if r.get("collision_ahead_m") is not None]
    assert cycles, "the scenario no longer produces a colliding best plan"
    if not guard:
        assert res.collided
        return
    assert not res.collided and res.summary.outcome != "collision"
    assert any(r["reason"].startswith("collision ahead") for r in cycles)
    assert sim.core.counters.collision_brakes >= 1


@pytest.mark.slow
@pytest.mark.parametrize("within", [True, False])
def test_the_plan_keeps_to_the_safety_layers_steering_rate(within):
    # The S-turn at the shipped settings: with control.plan_steer_rate every planned steering is within
    # safety.max_steer_rate_radps * period of the steering last sent, so the safety layer sends the
    # plan as planned (the rollout is what the robot drives). Without it the plans swing further and
    # the safety layer cuts them.
    cfg = _config()
    cfg = replace(cfg, control=replace(cfg.control, plan_steer_rate=within))
    sim, res = _run(cfg, 12.0)
    assert res.success, res.to_dict()
    step = cfg.safety.max_steer_rate_radps * cfg.period_s
    rows = [r for r in res.records if "planned" in r and not r["brake"]]
    over = [r for r in rows if abs(r["planned"][0] - r["steer_last"]) > step + 1e-5]
    if within:
        assert not over and all(abs(r["cmd"][0] - r["planned"][0]) < 1e-5 for r in rows)
    else:
        assert over and any(abs(r["cmd"][0] - r["planned"][0]) > 1e-3 for r in over)


@pytest.mark.slow
def test_a_robot_stopped_by_a_wall_drives_off_again_at_the_smallest_budget(tmp_path):
    # Where a compute-overload brake left the real-time simulated robot on a slow machine, facing the
    # S-turn's first wall at a standstill. The plan's v + a dt was a few cm/s there, which the VESC
    # brakes (min_erpm): the robot never moved again (60 s). A plan that speeds up now commands at
    # least the slowest speed the VESC drives.
    cfg = _config(start_pose=(2.79, 2.75, 0.72))
    cfg = replace(cfg, control=replace(cfg.control, mpc=replace(cfg.control.mpc, budget=256)))
    res = run_lockstep(cfg, tmp_path, time_limit_s=20.0)
    assert res.success and not res.collided, res.to_dict()
    rows = [r for r in read_log(tmp_path / "run.mcap") if r["type"] == "cycle" and "planned" in r]
    # Planning within the steering rate, the first plans turn the wheels in place; the first that
    # speeds up drives off at the floor, not at v + a dt.
    first = next(r for r in rows if r["planned"][1] > max(r["speed"], 0.0))
    assert first["planned"][1] >= cfg.drive_floor_mps


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 4])
def test_the_office_floor_route_arrives(tmp_path, seed):
    # config/sim_route.yaml at its office speed; seed 4 collided at 2.5 m/s (docs/design.md).
    cfg = load_config(ROOT / "config" / "sim_route.yaml")
    cfg = sim_config(replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "office.yaml")),
                             control=replace(cfg.control, seed=seed, map=str(ROOT / "config" / "worlds" / "office.yaml"))))
    res = run_lockstep(cfg, tmp_path)
    assert res.success and not res.collided, res.to_dict()


def test_stopping_speed_stops_within_the_distance():
    from cfu.navigator import stopping_speed

    for d, a, tr in [(0.6, 2.0, 0.25), (2.0, 3.0, 0.1), (0.05, 2.0, 0.0)]:
        v = stopping_speed(d, a, tr)
        assert v * tr + v * v / (2 * a) == pytest.approx(d)
    assert stopping_speed(-0.3, 2.0, 0.25) == 0.0
    assert stopping_speed(1.0, 2.0, 0.0) == pytest.approx(2.0)  # sqrt(2 a d)


@pytest.mark.parametrize("source", ["pose", "lidar"])
def test_stale_source_brakes_within_one_control_period_and_rearms(source):
    cfg = _fault_config()
    t_fault = 2.5

    def hooks(sim, t):
        stale = t_fault <= t < 4.0
        if source == "pose":
            sim.faults.vicon_paused = stale
        else:
            sim.faults.lidar_stalled = stale

    sim, res = _run(cfg, 6.0, hooks)
    cycles = sim.records
    limit = cfg.pose.stale_after_s if source == "pose" else cfg.lidar.stale_after_s
    if source == "pose":
        last = max(p for p in (c.get("pose_stamp_s") for c in cycles) if p is not None and p < t_fault)
    else:
        last = max(s for s in (c.get("scan_stamp_s") for c in cycles) if s is not None and s < t_fault)
    t_stale = last + limit
    first = next(c for c in cycles if c["t"] > t_stale)
    assert first["brake"] and source in first["stale"]
    assert first["t"] - t_stale <= cfg.period_s + 1e-9
    assert any(not c["brake"] for c in cycles if c["t"] < t_fault)  # it drove before the fault
    assert any(not c["brake"] for c in cycles if c["t"] > 4.5)  # and again after fresh data (auto re-arm in the sim)
    assert res.summary.faults.get("fault:stale", 0) >= 1


def test_a_hung_loop_is_stopped_by_the_ecu_timeout_without_the_deadman():
    cfg = _fault_config()
    seen = {}

    def hooks(sim, t):
        if abs(t - 2.0) < 1e-6:
            sim.deadman.on_trip = lambda: None  # only the ECU's own timeout is left
            sim.faults.hang_s = 4.0
            seen["v0"] = sim.plant.v
        if abs(t - 5.3) < 1e-6:
            seen["ecu"] = sim.ecu.state
            seen["v"] = sim.plant.v

    _run(cfg, 6.5, hooks)
    assert seen["v0"] > 0.5
    assert seen["ecu"].throttle_released and seen["ecu"].releases >= 1
    assert seen["v"] < 0.05


def test_the_deadman_brakes_a_hung_loop_before_the_ecu_times_out():
    cfg = _fault_config()
    seen = {"released": False}

    def hooks(sim, t):
        if abs(t - 2.0) < 1e-6:
            sim.faults.hang_s = 2.0
        if 2.0 < t < 4.0:
            seen["released"] |= sim.ecu.state.throttle_released
        if abs(t - 2.0 - cfg.safety.deadman_timeout_s - 0.2) < 1e-6:
            seen["ecu"] = sim.ecu.state
            seen["trips"] = sim.deadman.trips

    sim, res = _run(cfg, 5.0, hooks)
    assert seen["trips"] == 1 and seen["ecu"].braking
    assert not seen["released"]  # the brake came before the motor controller's timeout: it never coasted
    assert res.summary.faults.get("fault:deadman") == 1


def _one_slow_plan(seconds: float, at_s: float = 2.0):
    """Hooks: the plan that starts at the first tick at or after ``at_s`` computes ``seconds``."""
    def hooks(sim, t):
        if at_s - 0.05 <= t < at_s + 0.05:
            sim.faults.compute_time_s = seconds
        elif at_s + 0.05 <= t < at_s + 0.06:
            sim.faults.compute_time_s = None
    return hooks


@pytest.mark.parametrize("hold", [True, False])
def test_a_tick_that_comes_during_a_slow_plan_sends_the_held_command(hold):
    """A plan of 1.5 periods while driving: the next tick's command holds the last plan's
    steering where that plan has it then (two steps after its own tick), and the deadman stays
    quiet. Without it the actuator heard nothing for 0.23 s, past the deadman's 0.2 s: a latched
    fault that stopped the robot."""
    cfg = _fault_config()
    cfg = replace(cfg, control=replace(cfg.control, overload=replace(cfg.control.overload, hold_late_plans=hold)))
    sim, res = _run(cfg, 4.0, _one_slow_plan(0.15))
    held = [c for c in sim.records if c.get("held")]
    if hold:
        assert len(held) == 1 and not held[0]["brake"] and held[0]["held_step"] == 2
        assert res.summary.held_ticks == 1
        assert res.summary.deadman_trips == 0 and "fault:deadman" not in res.summary.faults
        assert not any(c["brake"] for c in sim.records if 2.0 <= c["t"] <= 3.0)  # it drove on
    else:
        assert not held and res.summary.deadman_trips == 1 and res.summary.faults.get("fault:deadman") == 1


def test_a_plan_that_hangs_while_the_loop_lives_is_braked_by_the_loop_itself():
    """The plan's worker hangs (4 s), the event loop does not: the loop holds one tick, then
    brakes every tick until the plan is late enough to be dropped, and drives on after it. The
    deadman (the hung-loop layer) never trips."""
    cfg = _fault_config()
    sim, res = _run(cfg, 7.0, _one_slow_plan(4.0))
    held = [c for c in sim.records if c.get("held")]
    assert not held[0]["brake"] and all(c["brake"] for c in held[1:])
    assert "late plan" in held[1]["reason"] and held[1]["t"] - held[0]["t"] == pytest.approx(cfg.period_s)
    assert len(held) >= 35  # one a period for the 4 s
    assert res.summary.deadman_trips == 0
    assert res.summary.late_plans == 1
    assert any(not c["brake"] for c in sim.records if c["t"] > 6.5)  # driving again


def test_the_overload_policy_shrinks_the_budget_instead_of_braking_and_grows_it_back():
    """A computer 2.5x too slow for K = 1024 at 10 Hz: the budget shrinks until a plan fits the period,
    the robot keeps driving, and K grows back once the compute is fast again."""
    cfg = _fault_config()
    cfg = replace(cfg, control=replace(cfg.control, goal_xy_m=(9.0, 1.5)))  # far: it plans all the time
    per_sample_s = 0.25 / 1024  # 250 ms for the configured budget

    def slow(k):
        return 0.004 + per_sample_s * k

    def hooks(sim, t):
        sim.compute_time_s = slow if t < 4.0 else 0.01

    sim, res = _run(cfg, 10.0, hooks, compute_time_s=slow)
    g = res.summary.budget
    assert g["lowest"] <= 384  # ~ (0.8 x 100 ms) / 0.24 ms per sample
    assert g["lowest"] >= cfg.control.overload.min_budget
    slow = [c for c in sim.records if 1.0 < c["t"] < 4.0]
    assert all(c["compute_ms"] <= 100.0 for c in slow if "compute_ms" in c)  # every plan fits the period ...
    assert sum(not c["brake"] for c in slow) > 0.9 * len(slow)  # ... and the robot drives, degraded
    fast = [c.get("budget") for c in sim.records if c["t"] > 4.0 and "budget" in c]
    assert max(fast) == g["max_budget"]  # K grew back once the compute was fast again
    assert not res.summary.faults.get("fault:compute overload") and not res.summary.faults.get("fault:deadman")
    assert not any("stale" in c["reason"] for c in sim.records if c["t"] > 1.0)  # a slow computer is no dead LiDAR


def _latching(cfg):
    """The robot's latching: no automatic re-arm (the run starts armed)."""
    return replace(cfg, safety=replace(cfg.safety, auto_rearm=False, arm_on_start=True))


def test_past_the_floor_a_lasting_compute_overload_brakes_then_latches_for_a_person():
    """Even the smallest budget overruns the period from 3 s on: the overload brakes while it
    lasts, and after overload.latch_after_s (5 s) of it the fault latches: a person decides."""
    cfg = _latching(_fault_config())
    ov = cfg.control.overload

    def hooks(sim, t):
        if t >= 3.0:
            sim.faults.compute_time_s = 0.15

    sim, res = _run(cfg, 10.0, hooks)
    assert res.summary.budget["lowest"] == ov.min_budget
    braking = [c for c in sim.records if "compute overload: braking while it lasts" in c["reason"]]
    assert braking, "the overload brakes while it lasts"
    t0 = braking[0]["t"]
    assert t0 < 4.5  # within the overload_after_cycles of overruns at the floor
    assert all(c["brake"] for c in sim.records if c["t"] > t0 + 0.2)
    assert res.summary.faults.get("fault:compute overload", 0) == 1
    latched = [c for c in sim.records if c["t"] > t0 and "not armed: compute overload" in c["reason"]]
    assert latched and latched[0]["t"] - t0 >= ov.latch_after_s - 0.3
    assert not any("stale" in c["reason"] for c in sim.records if c["t"] > 1.0)


def test_a_compute_overload_that_clears_is_a_stop_not_a_stop_for_good():
    """Another process takes the CPU for 1.5 s: the robot brakes while plans overrun, and drives on
    by itself once recover_after_cycles plans in a row fit the period. No fault latches."""
    cfg = _latching(_fault_config())
    cfg = replace(cfg, control=replace(cfg.control, goal_xy_m=(9.0, 1.5)))

    def hooks(sim, t):
        sim.faults.compute_time_s = 0.15 if 2.0 <= t < 3.5 else None

    sim, res = _run(cfg, 9.0, hooks)
    braking = [c for c in sim.records if "compute overload: braking while it lasts" in c["reason"]]
    assert braking and 2.0 < braking[0]["t"] < 3.5
    assert not res.summary.faults.get("fault:compute overload")
    assert sim.core.overload.episodes == 1 and not sim.core.overload.active
    resumed = [c for c in sim.records if c["t"] > 3.5 and not c["brake"]]
    assert resumed and resumed[0]["t"] < 3.5 + 0.1 * (cfg.control.overload.recover_after_cycles + 6)
    assert sim.core.safety.armed


def test_a_throttled_computer_that_alternates_late_and_on_time_plans_is_an_overload_too():
    """A CPU quota lets every other plan through on time: overruns never come in a strict row,
    but five of the last ten cycles at the floor overran the period: it brakes, and latches when
    it lasts."""
    cfg = _latching(_fault_config())

    def hooks(sim, t):
        if t >= 3.0:
            sim.faults.compute_time_s = 0.15 if round(t * 10) % 2 else 0.01

    sim, res = _run(cfg, 10.0, hooks)
    assert res.summary.budget["lowest"] == cfg.control.overload.min_budget
    assert any("compute overload" in c["reason"] for c in sim.records if 3.0 < c["t"] < 5.0)
    assert res.summary.faults.get("fault:compute overload", 0) == 1


def test_recurring_compute_overloads_latch_for_a_person():
    """Bursts of 1 s every 3 s: each brakes while it lasts and clears; the third within
    overload.episode_window_s latches."""
    cfg = _latching(_fault_config())
    cfg = replace(cfg, control=replace(cfg.control, goal_xy_m=(9.0, 1.5)))

    def hooks(sim, t):
        sim.faults.compute_time_s = 0.15 if t >= 1.5 and (t - 1.5) % 3.0 < 1.0 else None

    sim, res = _run(cfg, 10.5, hooks)
    assert sim.core.overload.episodes == cfg.control.overload.latch_after_episodes
    assert res.summary.faults.get("fault:compute overload", 0) == 1
    assert not sim.core.safety.armed


def test_the_overload_report_stops_with_the_first_plan_that_keeps_up():
    from onboard.config import OverloadConfig
    from onboard.core import BudgetGovernor

    g = BudgetGovernor(OverloadConfig(), max_budget=2048)
    seen = [g.observe(0.15, 0.1)[1] for _ in range(12)]  # overruns: down to the floor, then reported
    assert g.budget == 256 and seen[-1] and not seen[0]
    assert g.observe(0.02, 0.1)[1] is False  # the compute keeps up: no report, though the window is full
    assert g.observe(0.15, 0.1)[1] is True  # and the next overrun at the floor reports again


def test_the_run_log_keeps_the_previous_runs_and_rolls_over(tmp_path):
    """Each start writes its own files (run.mcap links to the current one), a part rolls over at
    max_bytes and begins with the config record again, and the folder keeps max_total_bytes."""
    import base64

    from onboard.config import RobotConfig
    from onboard.runlog import run_files

    path = tmp_path / "run.mcap"
    max_bytes = 1 << 16
    rng = np.random.default_rng(0)
    for i in range(3):
        log = RunLog(path, max_bytes=max_bytes, max_total_bytes=4 * max_bytes)
        log.header(RobotConfig(), None)
        log.write("marker", run=i)
        for j in range(100):
            log.write("filler", j=j, pad=base64.b64encode(rng.bytes(750)).decode())  # ~1 kB that zstd cannot shrink
        log.write("summary", outcome="stopped", faults={})
        log.close()
    files = run_files(tmp_path)
    assert path.is_symlink() and path.resolve() == files[-1].path
    parts = [f.part for f in files if f.run == 3]
    assert sorted({f.run for f in files})[-1] == 3 and len(parts) >= 2 and parts == list(range(len(parts)))
    assert all(f.size <= max_bytes for f in files)
    assert sum(f.size for f in files) <= 4 * max_bytes
    assert all(read_log(f.path)[0]["type"] == "config" for f in files)
    assert read_log(path)[-1]["type"] == "summary"


def test_a_logged_scan_reads_back_exactly_and_old_logs_still_read(tmp_path):
    """The run log keeps a scan bit for bit (no returns included), so a replay sees what the
    controller saw; a log written with JSON number lists still reads."""
    from types import SimpleNamespace

    from onboard.replay import read_log
    from onboard.runtime import scan_arrays

    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.05, 12.0, 1600).astype(np.float32)
    ranges[::9] = np.inf
    angles = np.sort(rng.uniform(0.0, 2 * np.pi, 1600)).astype(np.float32)
    log = RunLog(tmp_path / "run.mcap")
    assert log.scan(SimpleNamespace(stamp_s=1.0, duration_s=0.1, sequence=7, ranges_m=ranges, angles_rad=angles))
    log.close()
    (record,) = [r for r in read_log(tmp_path / "run.mcap") if r["type"] == "scan"]
    got_ranges, got_angles = scan_arrays(record)
    np.testing.assert_array_equal(got_ranges, ranges)
    np.testing.assert_array_equal(got_angles, angles)
    old = {"ranges_m": [1.5, None, 2.25], "angles_rad": [0.0, 0.1, 0.2]}
    np.testing.assert_array_equal(scan_arrays(old)[0], np.array([1.5, np.inf, 2.25], np.float32))
