"""Kinematic single-track (bicycle) model, batched over leading axes, float32.

States are ``(x_m, y_m, theta_rad, v_mps)`` and controls ``(accel_mps2, steer_rad)`` in the
REP-103 convention (x forward, y left, angles counter-clockwise). The supervision uses the
fixed-velocity form with pose ``(x, y, theta)`` and the steering angle as the only action.

Integration follows the reference implementation (``docs/method.md`` section 1): the heading is
updated FIRST and the position then moves along the new heading,

    theta' = wrap(theta + v / L * tan(delta) * dt)
    x'     = x + v * cos(theta') * dt
    y'     = y + v * sin(theta') * dt
    v'     = clip(v + a * dt, v_min, v_max)

so the full model with ``a = 0`` reproduces the fixed-velocity form exactly, which is what lets
CFU-MPPI hand sampled steering sequences to the MPPI refinement unchanged. Each step moves the
position along a straight chord, which is why a swept-segment check is exact for this model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import jit

__all__ = [
    "BicycleParams",
    "wrap_angle",
    "step",
    "step_fixed_speed",
    "rollout",
    "rollout_fixed_speed",
    "rollout_numpy",
    "limit_steer_rate_numpy",
    "limit_steer_rate",
    "inverse_steering",
    "steering_bins",
]

F32 = np.float32


@dataclass(frozen=True)
class BicycleParams:
    """Vehicle parameters in SI units (defaults: the F1TENTH-size car of the reference)."""

    wheelbase_m: float = field(default=0.324, metadata={"range": (1e-3, None)})  # front to rear axle
    max_steer_rad: float = field(default=math.radians(30.0), metadata={"range": (1e-3, 1.5)})  # steering limit at the wheels
    max_accel_mps2: float = field(default=3.0, metadata={"range": (0.0, None)})  # acceleration limit (both signs)
    min_speed_mps: float = field(default=0.0, metadata={"range": (None, None)})  # slowest speed the controller plans (negative: reverse)
    max_speed_mps: float = field(default=2.5, metadata={"range": (0.0, None)})  # fastest speed the controller plans

    def __post_init__(self) -> None:
        if self.min_speed_mps > self.max_speed_mps:
            raise ValueError(
                f"min_speed_mps ({self.min_speed_mps}) exceeds max_speed_mps ({self.max_speed_mps})"
            )


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    theta = np.asarray(theta)
    # pi in the angles' own type: numpy 1.x (the Jetson's) promotes float32 + a Python float to float64
    # by value, and float32 pi wrapped in float64 stays pi (numpy 2 keeps float32: -pi)
    pi = theta.dtype.type(np.pi) if theta.dtype.kind == "f" else np.pi
    return (theta + pi) % (2 * pi) - pi


def step(states: np.ndarray, controls: np.ndarray, dt_s: float, params: BicycleParams) -> np.ndarray:
    """One step of the full model.

    Args:
        states: ``(..., 4)`` ``(x, y, theta, v)``.
        controls: ``(..., 2)`` ``(accel, steer)``; clamped to the limits of ``params``.
        dt_s: time step.
    Returns:
        ``(..., 4)`` next states, float32.
    """
    states = np.asarray(states, dtype=F32)
    controls = np.asarray(controls, dtype=F32)
    accel = np.clip(controls[..., 0], -params.max_accel_mps2, params.max_accel_mps2)
    steer = np.clip(controls[..., 1], -params.max_steer_rad, params.max_steer_rad)
    v = states[..., 3]
    theta = wrap_angle(states[..., 2] + v / F32(params.wheelbase_m) * np.tan(steer) * F32(dt_s))
    out = np.empty(np.broadcast_shapes(states.shape, controls.shape[:-1] + (4,)), dtype=F32)
    out[..., 0] = states[..., 0] + v * np.cos(theta) * F32(dt_s)
    out[..., 1] = states[..., 1] + v * np.sin(theta) * F32(dt_s)
    out[..., 2] = theta
    out[..., 3] = np.clip(v + accel * F32(dt_s), params.min_speed_mps, params.max_speed_mps)
    return out


def step_fixed_speed(
    poses: np.ndarray, steer_rad: np.ndarray, speed_mps: float | np.ndarray, dt_s: float, wheelbase_m: float
) -> np.ndarray:
    """One step of the fixed-velocity form (no clamping: supervision uses in-range bins).

    Args:
        poses: ``(..., 3)`` ``(x, y, theta)``.
        steer_rad: steering angles broadcastable to ``poses.shape[:-1]``.
        speed_mps: scalar or broadcastable speed.
    Returns:
        ``(..., 3)`` next poses, float32.
    """
    poses = np.asarray(poses, dtype=F32)
    steer_rad = np.asarray(steer_rad, dtype=F32)
    speed = np.asarray(speed_mps, dtype=F32)
    theta = wrap_angle(poses[..., 2] + speed / F32(wheelbase_m) * np.tan(steer_rad) * F32(dt_s))
    shape = np.broadcast_shapes(poses.shape[:-1], steer_rad.shape, speed.shape)
    out = np.empty(shape + (3,), dtype=F32)
    out[..., 0] = poses[..., 0] + speed * np.cos(theta) * F32(dt_s)
    out[..., 1] = poses[..., 1] + speed * np.sin(theta) * F32(dt_s)
    out[..., 2] = theta
    return out


def rollout(state0: np.ndarray, controls: np.ndarray, dt_s: float, params: BicycleParams, clamped: bool = False) -> np.ndarray:
    """Roll out control sequences (the same arithmetic as :func:`step`, batched for speed).

    Args:
        state0: ``(4,)`` or ``(K, 4)`` start state(s).
        controls: ``(K, T, 2)`` control sequences; clamped to the limits of ``params`` unless the
            caller says they already are (``clamped=True``).
    Returns:
        ``(K, T + 1, 4)`` states including the start: a view of a ``(4, T + 1, K)`` array (one
        contiguous row per state component and step, which is how the loop and the cost read it).

    With :func:`cfu.jit.enabled` the compiled loop (:mod:`cfu.kernels.rollout`) runs; this
    function's numpy body is its reference (:func:`rollout_numpy`).
    """
    controls = np.asarray(controls, dtype=F32)
    if controls.ndim != 3 or controls.shape[2] != 2:
        raise ValueError(f"controls must be (K, T, 2), got {controls.shape}")
    if not jit.enabled():
        return rollout_numpy(state0, controls, dt_s, params, clamped)
    from .kernels.rollout import rollout_into

    s0 = np.ascontiguousarray(np.broadcast_to(np.asarray(state0, dtype=F32), (controls.shape[0], 4)))
    p = params
    out = rollout_into(s0, controls, dt_s, p.wheelbase_m, p.max_accel_mps2, p.max_steer_rad, p.min_speed_mps,
                       p.max_speed_mps, not clamped)
    return out.transpose(2, 1, 0)


def rollout_numpy(state0: np.ndarray, controls: np.ndarray, dt_s: float, params: BicycleParams, clamped: bool = False) -> np.ndarray:
    """:func:`rollout` in numpy (the compiled loop's reference and the path without numba)."""
    controls = np.asarray(controls, dtype=F32)
    k, t = controls.shape[:2]
    dt = F32(dt_s)
    # Whole-horizon control transforms first, then a per-step loop over contiguous (K,) rows.
    accel, steer = controls[..., 0], controls[..., 1]
    if not clamped:
        accel = np.clip(accel, -params.max_accel_mps2, params.max_accel_mps2)
        steer = np.clip(steer, -params.max_steer_rad, params.max_steer_rad)
    accel_dt = accel.T * dt
    turn = np.tan(steer.T) * F32(dt_s / params.wheelbase_m)
    s0 = np.broadcast_to(np.asarray(state0, dtype=F32), (k, 4))
    out = np.empty((4, t + 1, k), dtype=F32)
    x, y, th, v = (np.array(s0[:, i]) for i in range(4))
    out[:, 0] = s0.T
    two_pi, pi = F32(2 * np.pi), F32(np.pi)
    for i in range(t):
        th = th + v * turn[i]
        th += pi
        th %= two_pi
        th -= pi
        vdt = v * dt
        x = x + vdt * np.cos(th)
        y = y + vdt * np.sin(th)
        v = np.clip(v + accel_dt[i], params.min_speed_mps, params.max_speed_mps)
        out[0, i + 1], out[1, i + 1], out[2, i + 1], out[3, i + 1] = x, y, th, v
    return out.transpose(2, 1, 0)


def limit_steer_rate(steer_rad: np.ndarray, steer0_rad: float, max_step_rad: float) -> np.ndarray:
    """Steering sequences ``(K, T)`` held to a slew limit: each step within ``max_step_rad`` of the one
    before, the first within it of ``steer0_rad`` (the steering the actuator holds now). In place,
    and returned. The sequences that satisfy it form a convex set, so a weighted mean of them (the
    MPPI update) does too. Compiled (:mod:`cfu.kernels.rollout`) when :func:`cfu.jit.enabled`."""
    if steer_rad.ndim != 2:
        raise ValueError(f"steer_rad must be (K, T), got {steer_rad.shape}")
    if jit.enabled() and steer_rad.dtype == F32:
        from .kernels.rollout import limit_steer_rate_inplace

        limit_steer_rate_inplace(steer_rad, steer0_rad, max_step_rad)
        return steer_rad
    return limit_steer_rate_numpy(steer_rad, steer0_rad, max_step_rad)


def limit_steer_rate_numpy(steer_rad: np.ndarray, steer0_rad: float, max_step_rad: float) -> np.ndarray:
    """:func:`limit_steer_rate` in numpy (the compiled loop's reference)."""
    rows = np.ascontiguousarray(steer_rad.T)  # (T, K): one contiguous row per step
    prev = np.full(rows.shape[1], steer0_rad, dtype=rows.dtype)
    step = rows.dtype.type(max_step_rad)
    for i in range(rows.shape[0]):
        np.clip(rows[i], prev - step, prev + step, out=rows[i])
        prev = rows[i]
    steer_rad[...] = rows.T
    return steer_rad


def rollout_fixed_speed(
    pose0: np.ndarray, steer_rad: np.ndarray, speed_mps: float, dt_s: float, wheelbase_m: float
) -> np.ndarray:
    """Roll out steering sequences ``(K, T)`` at a fixed speed; returns ``(K, T + 1, 3)``."""
    steer_rad = np.asarray(steer_rad, dtype=F32)
    k, t = steer_rad.shape
    out = np.empty((k, t + 1, 3), dtype=F32)
    out[:, 0] = np.broadcast_to(np.asarray(pose0, dtype=F32), (k, 3))
    for i in range(t):
        out[:, i + 1] = step_fixed_speed(out[:, i], steer_rad[:, i], speed_mps, dt_s, wheelbase_m)
    return out


def inverse_steering(
    pose_from: np.ndarray, pose_to: np.ndarray, dt_s: float, wheelbase_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Speed and steering that carry ``pose_from`` to ``pose_to`` in one fixed-speed step.

    ``v = |p' - p| / dt`` and ``delta = atan(wrap(theta' - theta) * L / (v * dt))``, as the
    reference computes it between cell centres. Returns ``(speed_mps, steer_rad)``.
    """
    pose_from = np.asarray(pose_from, dtype=np.float64)
    pose_to = np.asarray(pose_to, dtype=np.float64)
    dist = np.hypot(pose_to[..., 0] - pose_from[..., 0], pose_to[..., 1] - pose_from[..., 1])
    dtheta = wrap_angle(pose_to[..., 2] - pose_from[..., 2])
    with np.errstate(divide="ignore", invalid="ignore"):
        steer = np.where(dist > 0, np.arctan(dtheta * wheelbase_m / np.maximum(dist, 1e-12)), 0.0)
    return (dist / dt_s).astype(F32), steer.astype(F32)


def steering_bins(n_actions: int, max_steer_rad: float) -> np.ndarray:
    """``n_actions`` steering angles evenly spaced in ``[-max, +max]`` (float32)."""
    if n_actions < 2:
        raise ValueError(f"n_actions must be >= 2, got {n_actions}")
    return np.linspace(-max_steer_rad, max_steer_rad, n_actions, dtype=F32)
