"""The compiled kernels (cfu.kernels) against their numpy references, on fixed and random inputs.

Tolerances (the kernels' docstrings say why):
- rollout: states within 1e-5 absolute (x, y of a few metres, 1 ulp of tan/cos/sin per step);
  the slew limit exactly (clips only);
- trajectory cost: totals and parts within a relative 1e-4 (float32 sums); ``collided``,
  ``reached`` and ``first_collision`` exactly, except on samples where some state lies within float
  eps of a discrete decision (:func:`_near_a_decision`: a costmap cell edge under a footprint disc,
  the occupancy or gap thresholds, the goal tolerance, two route segments equally near). A random
  test may land a handful of such samples among thousands; they are excluded from the comparison,
  counted, and must stay a small share (1 ulp of cos moves a pixel coordinate by ~1e-6 px);
- MPPI update: the new nominal within 1e-5 absolute.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cfu import jit
from cfu.controllers import ControllerConfig, make_controller, mppi_update_numpy
from cfu.costs import CostConfig, FootprintTable, TrajectoryCost
from cfu.critics import CRITICS, CriticBase, CriticConfig, CriticScore, register_critic
from cfu.dynamics import BicycleParams, limit_steer_rate, limit_steer_rate_numpy, rollout, rollout_numpy
from cfu.grid import GridGeometry
from cfu.kernels.rollout import sincos
from cfu.moving import MovingObstacles

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason=f"the compiled path is unavailable: {jit.REASON}")

F32 = np.float32
SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ALL_CRITICS = (
    CriticConfig("goal_distance", weight=1.0),
    CriticConfig("obstacle", weight=100.0, params={"threshold": 0.35, "penalty": 2000.0}),
    CriticConfig("terminal", weight=5.0),
    CriticConfig("dynamic_obstacle", weight=100.0, params={"margin_m": 0.5, "penalty": 2000.0}),
    CriticConfig("goal_angle", weight=1.5, params={"threshold_m": 1.0}),
    CriticConfig("path_follow", weight=2.0, params={"lookahead_m": 1.0}),
    CriticConfig("path_align", weight=5.0, params={"point_step": 4}),
    CriticConfig("path_angle", weight=2.0, params={"point_step": 3, "tolerance_rad": 0.2}),
)


_path = jit.use


@pytest.fixture
def compiled():
    with _path(True):
        yield


# ----------------------------------------------------------------------------------------------
# Rollout and slew limit
# ----------------------------------------------------------------------------------------------


# (allow_subnormal=False: an onnxruntime session made earlier in the process flushes subnormals, session.set_denormal_as_zero.)
@SETTINGS
@given(seed=st.integers(0, 2**31), k=st.integers(1, 40), t=st.integers(1, 25), clamped=st.booleans(),
       theta0=st.floats(-20.0, 20.0, allow_subnormal=False), wheelbase=st.floats(0.05, 1.0))
def test_the_rollout_kernel_is_the_numpy_rollout(seed, k, t, clamped, theta0, wheelbase):
    rng = np.random.default_rng(seed)
    params = BicycleParams(wheelbase_m=wheelbase, min_speed_mps=-0.5, max_speed_mps=2.5)
    controls = (rng.normal(size=(k, t, 2)) * [2.0, 0.6]).astype(F32)
    if clamped:
        controls[..., 0] = np.clip(controls[..., 0], -params.max_accel_mps2, params.max_accel_mps2)
        controls[..., 1] = np.clip(controls[..., 1], -params.max_steer_rad, params.max_steer_rad)
    state0 = np.stack([rng.normal(size=k), rng.normal(size=k), np.full(k, theta0), rng.uniform(-0.5, 2.5, k)], -1).astype(F32)
    with _path(True):
        got = rollout(state0, controls, 0.1, params, clamped)
    want = rollout_numpy(state0, controls, 0.1, params, clamped)
    assert got.shape == want.shape == (k, t + 1, 4) and got.dtype == F32
    assert got.transpose(2, 1, 0).flags.c_contiguous  # the component-major layout the costs read
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


@SETTINGS
@given(seed=st.integers(0, 2**31), k=st.integers(1, 30), t=st.integers(1, 25), step=st.floats(0.01, 0.5))
def test_the_slew_limit_kernel_is_the_numpy_one(seed, k, t, step):
    rng = np.random.default_rng(seed)
    controls = rng.normal(size=(k, t, 2)).astype(F32)
    want = controls.copy()
    with _path(True):
        limit_steer_rate(controls[..., 1], 0.1, step)  # a strided view, as the samplers pass it
    limit_steer_rate_numpy(want[..., 1], 0.1, step)
    np.testing.assert_array_equal(controls, want)


def test_sincos_is_within_one_ulp_of_the_rounded_value():
    from cfu.kernels.rollout import rollout_into

    x = np.concatenate([np.linspace(-7.0, 7.0, 100_001), [0.0, np.pi, -np.pi, np.pi / 2, 1e-20]]).astype(F32)
    got = np.array([sincos(v) for v in x[::97]], F32)  # the scalar dispatcher: a sample is enough
    want = np.stack([np.sin(x[::97].astype(np.float64)), np.cos(x[::97].astype(np.float64))], -1).astype(F32)
    ulp = np.abs(got.view(np.int32).astype(np.int64) - want.view(np.int32).astype(np.int64))
    assert ulp.max() <= 1 or np.abs(got - want).max() < 1e-7
    assert callable(rollout_into)


def test_the_rollout_refuses_bad_shapes():
    with pytest.raises(ValueError, match=r"\(K, T, 2\)"):
        rollout(np.zeros(4, F32), np.zeros((3, 5), F32), 0.1, BicycleParams())
    with pytest.raises(ValueError, match=r"\(K, T\)"):
        limit_steer_rate(np.zeros(5, F32), 0.0, 0.1)


# ----------------------------------------------------------------------------------------------
# The trajectory cost
# ----------------------------------------------------------------------------------------------


def _scene(rng: np.random.Generator, n_tracks: int, route: bool, goal_yaw: float | None, critics, early_exit=True,
           tolerance=0.3, tracks_from_m=-0.5):
    """A random costmap (rectangles), goal, tracks and route, and the cost over ``critics``."""
    geometry = GridGeometry((80, 100), 0.05, (-1.0, -2.0))
    occupied = np.zeros(geometry.shape, np.float32)
    for _ in range(rng.integers(2, 8)):
        r, c = rng.integers(0, 80), rng.integers(0, 100)
        occupied[r:r + rng.integers(2, 12), c:c + rng.integers(2, 12)] = 1.0
    config = CostConfig(critics=tuple(critics), goal_tolerance_m=tolerance, early_exit=early_exit)
    table = FootprintTable(occupied, geometry, config.footprint)
    goal = rng.uniform([0.5, -1.5], [4.0, 1.5]).astype(F32)
    moving = None
    if n_tracks:
        start = rng.uniform([tracks_from_m, -2.0], [4.0, 2.0], (n_tracks, 1, 2))
        walk = rng.normal(0, 0.6, (n_tracks, 1, 2)) * np.arange(26)[None, :, None] * 0.1
        moving = MovingObstacles((start + walk).astype(F32), rng.uniform(0.2, 0.5, (n_tracks, 26)).astype(F32), 0.1)
    path = None
    if route:
        path = np.cumsum(rng.uniform([0.2, -0.5], [1.0, 0.5], (int(rng.integers(2, 7)), 2)), axis=0).astype(F32)
        path[0] = rng.uniform(-0.3, 0.3, 2)
    return TrajectoryCost(config, table, goal, path, dt_s=0.1, goal_yaw=goal_yaw, moving=moving)


def _rollouts(rng: np.random.Generator, k: int, t: int) -> np.ndarray:
    params = BicycleParams(min_speed_mps=0.0, max_speed_mps=2.5)
    controls = (rng.normal(size=(k, t, 2)) * [1.0, 0.4] + [0.5, rng.normal(0, 0.2)]).astype(F32)
    speed = rng.uniform(0.2, 2.0, k)
    return rollout_numpy(np.stack([np.zeros(k), np.zeros(k), np.zeros(k), speed], -1).astype(F32), controls, 0.1, params)


@jit.njit(cache=False)
def _kernel_sincos(th):  # pragma: no cover - compiled
    out = np.empty((2,) + th.shape, np.float32)
    flat_s, flat_c, flat = out[0].reshape(-1), out[1].reshape(-1), th.reshape(-1)
    for i in range(flat.size):
        flat_s[i], flat_c[i] = sincos(flat[i])
    return out


def _near_a_decision(cost: TrajectoryCost, states: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """``(K,)`` samples where 1 ulp of ``cos``/``sin`` may flip a discrete decision.

    The kernel and the reference do the same float32 operations in the same order (the tests see
    bit-equal results on most samples), except ``sin``/``cos``: numpy's SIMD routines and
    :func:`cfu.kernels.rollout.sincos` may differ by 1 ulp. So a decision can flip only at a state
    whose ``sin`` or ``cos`` differs and whose footprint disc then lies within ``eps`` of a cell
    edge (``eps`` px; 1 ulp moves it by ~1e-6 px), or whose gap to a track lies within ``eps`` m of
    0 or of the start's gap less 1e-3 (the dynamic obstacle's collision tests). The goal distance,
    the route's nearest point and the headings' wraps are the same bits on both sides."""
    fp, g = cost.footprint, cost.footprint.geometry
    th = np.ascontiguousarray(states[..., 2])
    s32, c32 = _kernel_sincos(th)
    differs = (s32 != np.sin(th)) | (c32 != np.cos(th))
    x, y, th64 = (states[..., i].astype(np.float64) for i in range(3))
    inv = 1.0 / g.resolution_m
    h = g.shape[0]
    near_edge = np.zeros(th.shape, bool)
    for cx, cy in fp.centres.astype(np.float64):
        px = x + cx * np.cos(th64) - cy * np.sin(th64)
        py = y + cx * np.sin(th64) + cy * np.cos(th64)
        col = px * inv + 1.5 - g.origin_xy_m[0] * inv - 0.5
        row = -py * inv + (h - 1) + g.origin_xy_m[1] * inv + 0.5 + 1.5
        for v in (col, row):
            frac = v - np.floor(v)
            near_edge |= (frac < eps) | (frac > 1 - eps)
    near = near_edge & differs
    for c in cost.critics:
        if c.name == "dynamic_obstacle" and cost.context.moving is not None and len(cost.context.moving):
            gap = c.gaps(states, cost.context).astype(np.float64)
            near |= differs & ((np.abs(gap) < eps) | (np.abs(gap - (gap[:, :1] - 1e-3)) < eps))
    return near.any(axis=1)


def _assert_same_terms(cost: TrajectoryCost, states: np.ndarray, max_near_share: float = 0.02) -> None:
    with _path(True):
        assert cost.kernel_plan() is not None
        got = cost(states)
    want = cost.reference(states)
    near = _near_a_decision(cost, states)
    assert near.mean() <= max_near_share, f"{near.sum()} of {len(near)} samples near a decision"
    ok = ~near
    scale = np.maximum(np.abs(want.total), 1.0)
    np.testing.assert_array_less(np.abs(got.total - want.total)[ok], (1e-4 * scale)[ok] + 1e-12)
    assert got.parts.keys() == want.parts.keys()
    for name in want.parts:
        np.testing.assert_array_less(np.abs(got.parts[name] - want.parts[name])[ok], (1e-4 * scale)[ok] + 1e-12)
    np.testing.assert_array_equal(got.collided[ok], want.collided[ok])
    np.testing.assert_array_equal(got.reached[ok], want.reached[ok])
    np.testing.assert_array_equal(got.first_collision[ok], want.first_collision[ok])
    assert got.total.dtype == F32 and got.first_collision.dtype.kind == "i"


@SETTINGS
@given(seed=st.integers(0, 2**31), n_tracks=st.sampled_from([0, 1, 6]), route=st.booleans(),
       goal_yaw=st.one_of(st.none(), st.floats(-math.pi, math.pi, allow_subnormal=False)), early_exit=st.booleans(),
       subset=st.lists(st.integers(0, len(ALL_CRITICS) - 1), min_size=1, max_size=8),
       power=st.sampled_from([1.0, 1.0, 2.0, 0.5]))
def test_the_fused_cost_is_the_numpy_cost(seed, n_tracks, route, goal_yaw, early_exit, subset, power):
    rng = np.random.default_rng(seed)
    critics = [replace(ALL_CRITICS[i], power=power if j == 0 else 1.0) for j, i in enumerate(subset)]
    cost = _scene(rng, n_tracks, route, goal_yaw, critics, early_exit)
    _assert_same_terms(cost, _rollouts(rng, 300, 20))


def test_the_robot_and_route_critic_sets_match_on_many_samples():
    rng = np.random.default_rng(7)
    states = _rollouts(rng, 2048, 20)
    robot = ALL_CRITICS[:4]
    route = robot + ALL_CRITICS[6:8]
    for critics, n_tracks, has_route in ((robot, 0, False), (robot, 6, False), (route, 6, True)):
        cost = _scene(rng, n_tracks, has_route, None, critics, tracks_from_m=1.5)
        _assert_same_terms(cost, states)
        terms = cost.reference(states)
        assert terms.collided.any() and not terms.collided.all()  # both kinds of sample were compared


def test_held_critics_and_the_goal_stop_are_the_references():
    """A rollout into a wall holds its collision state; one through the goal stops there."""
    geometry = GridGeometry((60, 60), 0.05, (-0.5, -1.5))
    occupied = np.zeros(geometry.shape, np.float32)
    occupied[:, 40:] = 1.0  # a wall 1.5 m ahead
    config = CostConfig(critics=ALL_CRITICS[:3] + ALL_CRITICS[4:6], goal_tolerance_m=0.2)
    cost = TrajectoryCost(config, FootprintTable(occupied, geometry, config.footprint), np.array([1.0, 0.6], F32),
                          np.array([[0, 0], [2.0, 0.0]], F32), goal_yaw=0.4)
    t = np.linspace(0, 2.0, 21, dtype=F32)
    straight = np.stack([t, np.zeros_like(t), np.zeros_like(t), np.ones_like(t)], -1)
    to_goal = np.stack([t * 0.5, t * 0.3, np.full_like(t, 0.54), np.ones_like(t)], -1)
    states = np.ascontiguousarray(np.stack([straight, to_goal]).transpose(2, 1, 0)).transpose(2, 1, 0)
    want = cost.reference(states)
    assert want.collided[0] and want.reached[1]
    _assert_same_terms(cost, states, max_near_share=0.0)


def test_a_start_inside_a_prediction_collides_only_when_closing_in():
    """The dynamic obstacle's start rule (gap below the start's by more than 1e-3 m), at its edge."""
    geometry = GridGeometry((40, 40), 0.05, (-1.0, -1.0))
    config = CostConfig(critics=ALL_CRITICS[:4])
    t1 = 21
    person = MovingObstacles(np.tile(np.array([0.5, 0.0], F32), (1, t1, 1)), np.full((1, t1), 0.3, F32), 0.1)
    cost = TrajectoryCost(config, FootprintTable(np.zeros(geometry.shape, F32), geometry, config.footprint),
                          np.array([-2.0, 0.0], F32), moving=person)
    closing = np.array([0.0, 0.00004, 0.0002, 0.01], F32)  # metres towards the person per step (20 steps)
    x = closing[:, None] * np.arange(t1, dtype=F32)[None]
    states = np.stack([x, np.zeros_like(x), np.zeros_like(x), np.ones_like(x)], -1)
    states = np.ascontiguousarray(states.transpose(2, 1, 0)).transpose(2, 1, 0)
    want = cost.reference(states)
    assert want.collided.tolist() == [False, False, True, True]
    _assert_same_terms(cost, states, max_near_share=0.25)


def test_a_plugin_critic_falls_back_to_the_numpy_path(compiled):
    @register_critic
    class SpeedCritic(CriticBase):
        name = "test_kernels_speed"

        def score(self, states, context):
            return CriticScore(per_state=states[..., 3].astype(F32))

    try:
        rng = np.random.default_rng(3)
        cost = _scene(rng, 0, False, None, ALL_CRITICS[:3] + (CriticConfig("test_kernels_speed", weight=0.5),))
        assert cost.kernel_plan() is None
        states = _rollouts(rng, 64, 20)
        got, want = cost(states), cost.reference(states)
        np.testing.assert_array_equal(got.total, want.total)
        assert got.parts["test_kernels_speed"].any()
    finally:
        del CRITICS["test_kernels_speed"]


def test_the_numpy_path_runs_when_switched_off():
    rng = np.random.default_rng(4)
    cost = _scene(rng, 2, True, 0.3, ALL_CRITICS)
    states = _rollouts(rng, 64, 20)
    with _path(False):
        got = cost(states)
    np.testing.assert_array_equal(got.total, cost.reference(states).total)


def test_the_parallel_pass_gives_the_serial_numbers(compiled):
    rng = np.random.default_rng(5)
    cost = _scene(rng, 6, True, None, ALL_CRITICS)
    states = _rollouts(rng, 1000, 20)
    serial = cost(states)
    cost.threads = 2
    parallel = cost(states)
    np.testing.assert_array_equal(serial.total, parallel.total)
    np.testing.assert_array_equal(serial.first_collision, parallel.first_collision)


def test_the_cost_kernel_refuses_bad_input(compiled):
    from cfu.kernels.cost import evaluate

    rng = np.random.default_rng(6)
    cost = _scene(rng, 2, False, None, ALL_CRITICS[:4])
    plan = cost.kernel_plan()
    with pytest.raises(ValueError, match="float32"):
        evaluate(plan, np.zeros((3, 21, 4), np.float64))
    with pytest.raises(ValueError, match="predicted for 26 states"):
        evaluate(plan, np.zeros((3, 30, 4), F32))
    with pytest.raises(ValueError, match=r"\(K, T \+ 1, >= 3\)"):
        cost(np.zeros((4, 21), F32))


# ----------------------------------------------------------------------------------------------
# The MPPI update and the controller
# ----------------------------------------------------------------------------------------------


@SETTINGS
@given(seed=st.integers(0, 2**31), k=st.integers(2, 500), t=st.integers(1, 25), temperature=st.floats(0.01, 10.0))
def test_the_mppi_update_kernel_is_the_numpy_update(seed, k, t, temperature):
    from cfu.kernels.mppi import mppi_update

    rng = np.random.default_rng(seed)
    vehicle = BicycleParams()
    costs = rng.uniform(0, 100, k).astype(F32)
    noise = (rng.normal(size=(k, t, 2)) * [0.5, 0.3]).astype(F32)
    nominal = (rng.normal(size=(t, 2)) * [1.0, 0.3]).astype(F32)
    got = mppi_update(costs, temperature, noise, nominal, vehicle.max_accel_mps2, vehicle.max_steer_rad)
    want = mppi_update_numpy(costs, temperature, noise, nominal, vehicle)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_the_compiled_controller_commands_what_the_numpy_one_does():
    from cfu.perception import LocalMapSpec, build_local_map

    occupied = np.zeros((121, 121), bool)
    occupied[50:70, 80:90] = True
    lm = build_local_map(occupied, LocalMapSpec())
    cfg = ControllerConfig(budget=512, horizon_s=2.0, prefetch_noise=False, max_steer_rate_radps=4.0)
    results = {}
    for flag in (True, False):
        with _path(flag):
            ctrl = make_controller("mppi", cfg, seed=3)
            assert ctrl.compiled is flag
            for _ in range(3):
                res = ctrl.command(1.0, np.array([3.0, 0.4], F32), lm, steer_rad=0.0)
            results[flag] = res
    np.testing.assert_allclose(results[True].nominal, results[False].nominal, atol=1e-4)
    assert results[True].min_cost == pytest.approx(results[False].min_cost, rel=1e-4)


def test_building_a_controller_without_the_compiled_path_says_so(caplog, monkeypatch):
    monkeypatch.setattr(jit, "_warned", False)
    with _path(False), caplog.at_level(logging.WARNING, logger="cfu.jit"):
        make_controller("mppi", ControllerConfig(budget=16, prefetch_noise=False), seed=0)
    assert any("compiled kernels off" in r.getMessage() for r in caplog.records)


def test_warm_up_compiles_and_describes_the_path(compiled):
    from cfu.controllers import warm_up

    assert warm_up(ControllerConfig(kernel_threads=2)).startswith("numba")
