import math

import numpy as np
import pytest

from cfu.dynamics import (
    BicycleParams,
    inverse_steering,
    rollout,
    rollout_fixed_speed,
    steering_bins,
    step,
    step_fixed_speed,
    wrap_angle,
)

P = BicycleParams()


def test_straight_line_moves_v_dt_per_step():
    states = rollout(np.array([0.0, 0.0, 0.3, 2.0]), np.zeros((1, 10, 2)), 0.1, P)
    d = np.hypot(states[0, -1, 0], states[0, -1, 1])
    assert d == pytest.approx(2.0, rel=1e-5)
    assert states[0, -1, 2] == pytest.approx(0.3, abs=1e-6)
    assert math.atan2(states[0, -1, 1], states[0, -1, 0]) == pytest.approx(0.3, abs=1e-5)


def test_constant_steer_traces_circle_of_radius_L_over_tan_delta():
    delta, v, dt = 0.3, 1.0, 0.002
    n = 4000
    poses = rollout_fixed_speed(np.zeros(3), np.full((1, n), delta), v, dt, P.wheelbase_m)[0]
    radius = P.wheelbase_m / math.tan(delta)
    # Heading-first integration moves along chords of a circle whose centre is offset by half a step.
    xy = poses[:, :2].astype(np.float64)
    a = np.c_[2 * xy, np.ones(len(xy))]
    b = (xy**2).sum(axis=1)
    cx, cy, c = np.linalg.lstsq(a, b, rcond=None)[0]
    fitted = math.sqrt(c + cx**2 + cy**2)
    assert fitted == pytest.approx(radius, rel=2e-3)
    assert np.hypot(xy[:, 0] - cx, xy[:, 1] - cy).std() < 1e-3 * radius


def test_heading_wraps_to_minus_pi_pi():
    poses = rollout_fixed_speed(np.array([0.0, 0.0, 3.0]), np.full((1, 50), 0.5), 2.0, 0.1, P.wheelbase_m)
    assert np.all(poses[..., 2] >= -math.pi) and np.all(poses[..., 2] < math.pi)
    assert wrap_angle(np.float32(math.pi)) == pytest.approx(-math.pi)
    assert wrap_angle(np.array([7.0]))[0] == pytest.approx(7.0 - 2 * math.pi)


def test_full_model_with_zero_accel_equals_fixed_speed_form():
    rng = np.random.default_rng(0)
    steer = rng.uniform(-0.5, 0.5, size=(64, 12)).astype(np.float32)
    controls = np.stack([np.zeros_like(steer), steer], axis=-1)
    full = rollout(np.array([0.1, -0.2, 0.4, 1.7]), controls, 0.1, P)
    fixed = rollout_fixed_speed(np.array([0.1, -0.2, 0.4]), steer, 1.7, 0.1, P.wheelbase_m)
    np.testing.assert_allclose(full[..., :3], fixed, atol=1e-5)


def test_limits_clamp_steer_accel_and_speed():
    s = step(np.array([0.0, 0.0, 0.0, 2.4]), np.array([100.0, 10.0]), 0.1, P)
    assert s[3] == pytest.approx(P.max_speed_mps)
    ref = step(np.array([0.0, 0.0, 0.0, 2.4]), np.array([P.max_accel_mps2, P.max_steer_rad]), 0.1, P)
    np.testing.assert_allclose(s, ref)
    low = step(np.array([0.0, 0.0, 0.0, 0.1]), np.array([-100.0, 0.0]), 0.1, BicycleParams(min_speed_mps=0.5))
    assert low[3] == pytest.approx(0.5)


def test_inverse_dynamics_round_trip():
    bins = steering_bins(31, math.radians(30))
    rng = np.random.default_rng(1)
    poses = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(-math.pi, math.pi, 200)].astype(np.float32)
    deltas = rng.choice(bins, 200)
    nxt = step_fixed_speed(poses, deltas, 2.5, 0.2, P.wheelbase_m)
    speed, steer = inverse_steering(poses, nxt, 0.2, P.wheelbase_m)
    np.testing.assert_allclose(speed, 2.5, rtol=1e-4)
    np.testing.assert_allclose(steer, deltas, atol=1e-4)


def test_params_validate():
    with pytest.raises(ValueError, match="min_speed_mps"):
        BicycleParams(min_speed_mps=3.0, max_speed_mps=2.0)
