"""The bicycle rollout and the steering slew limit as compiled loops.

Numpy references: :func:`cfu.dynamics.rollout` and :func:`cfu.dynamics.limit_steer_rate` (they
call these when :func:`cfu.jit.enabled`; their ``_numpy`` twins stay the reference). The same
float32 arithmetic in the same order (heading first, then the chord, then the speed), so the
states agree with numpy to ~1e-5 over a 20-step horizon: the only difference is the last bit of
``tan``/``cos``/``sin`` (numpy's SIMD float32 routines against :func:`sincos`), which the 20 steps carry
on (``tests/test_kernels_cost.py`` checks 1e-5 absolute on positions of a few metres).

``sin``/``cos``/``tan`` come from :func:`sincos` (a polynomial the loop inlines; libm's are calls,
4x slower per state here), within 1 ulp as numpy's are. The loop runs step-major (one pass over the K samples per step) so every store is to a contiguous
row of the component-major ``(4, T + 1, K)`` layout that the costs read.
"""

from __future__ import annotations

import math

import numpy as np

from cfu import jit

__all__ = ["sincos", "wrap", "wrap_far", "rollout_into", "limit_steer_rate_inplace", "warm_up"]

F32 = np.float32


@jit.njit(inline="always", error_model="numpy")
def sincos(x):  # pragma: no cover - compiled
    """``(sin x, cos x)`` of a float32 angle as float32, from a quadrant reduction and cephes'
    minimax polynomials evaluated in float64: within 1 ulp of the rounded true value (like
    numpy's float32 routines; libm's ``sinf``/``cosf`` are no closer and several times slower
    here, being calls the loop cannot inline)."""
    xd = np.float64(x)
    # the nearest multiple of pi / 2 (adding and subtracting 1.5 * 2**52 rounds to an integer)
    q = (xd * 0.6366197723675814 + 6755399441055744.0) - 6755399441055744.0
    r = xd - q * 1.5707963267948966
    r -= q * 6.123233995736766e-17  # pi / 2 in two parts: the reduction stays exact for |x| of a few turns
    r2 = r * r
    sn = r + r * r2 * ((-1.9515295891e-4 * r2 + 8.3321608736e-3) * r2 - 1.6666654611e-1)
    cs = 1.0 - 0.5 * r2 + r2 * r2 * ((2.443315711809948e-5 * r2 - 1.388731625493765e-3) * r2 + 4.166664568298827e-2)
    # The quadrant's swap and signs as selects in float64, not branches or integer casts, so a
    # loop over K vectorises (AVX2 has no float64 -> int64 conversion).
    quadrant = q - 4.0 * np.floor(q * 0.25)  # 0, 1, 2 or 3 (np.floor: a float; math.floor is an int)
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    a = cs if odd else sn
    b = sn if odd else cs
    sign_s = -1.0 if quadrant >= 2.0 else 1.0
    sign_c = -1.0 if (quadrant == 1.0) | (quadrant == 2.0) else 1.0
    return np.float32(a * sign_s), np.float32(b * sign_c)


@jit.njit(inline="always", error_model="numpy")
def wrap(theta):  # pragma: no cover - compiled
    """``(theta + pi) % 2 pi - pi`` in float32 for an angle within a turn of [-pi, pi), bit for
    bit numpy's ``remainder`` there (fmod is then exact: ``y - 2 pi`` above, ``y + 2 pi`` below 0);
    selects, so a loop over K vectorises. Farther angles: :func:`wrap_far`."""
    pi = np.float32(math.pi)
    two_pi = np.float32(2.0 * math.pi)
    y = theta + pi
    y = y - two_pi if y >= two_pi else y
    y = y + two_pi if y < np.float32(0.0) else y
    return y - pi


@jit.njit(inline="always", error_model="numpy")
def wrap_far(theta):  # pragma: no cover - compiled
    """:func:`wrap` for any angle (fmod, then ``+ 2 pi`` for a negative remainder, as numpy)."""
    pi = np.float32(math.pi)
    two_pi = np.float32(2.0 * math.pi)
    y = np.float32(np.fmod(theta + pi, two_pi))
    if y < np.float32(0.0):
        y += two_pi
    return y - pi


@jit.njit(error_model="numpy")
def _rollout(state0, controls, dt, inv_wheelbase_dt, max_accel, max_steer, v_min, v_max, clamp, out):  # pragma: no cover - compiled
    k, t = controls.shape[0], controls.shape[1]
    pi = np.float32(math.pi)
    # Controls first, as contiguous step-major rows: clamps, and the turn rate tan(steer) dt / L.
    accel_dt = np.empty((t, k), np.float32)
    turn = np.empty((t, k), np.float32)
    for j in range(k):
        for i in range(t):
            a = controls[j, i, 0]
            d = controls[j, i, 1]
            if clamp:
                a = min(max(a, -max_accel), max_accel)
                d = min(max(d, -max_steer), max_steer)
            accel_dt[i, j] = a * dt
            turn[i, j] = d
    for i in range(t):
        for j in range(k):
            sd, cd = sincos(turn[i, j])
            turn[i, j] = np.float32(sd / cd) * inv_wheelbase_dt
    for j in range(k):
        for c in range(4):
            out[c, 0, j] = state0[j, c]
    x, y, th, v = state0[:, 0].copy(), state0[:, 1].copy(), state0[:, 2].copy(), state0[:, 3].copy()
    far = False
    for j in range(k):
        far |= not (-pi <= th[j] < pi)
    # Step-major: the K samples of a step are independent, and the loops free of calls and
    # branches over a few separate rows (they vectorise; views of ``out`` would alias for the
    # compiler). A heading step of more than a turn (|v tan(steer) dt / L| > pi: not a car's)
    # or a start outside [-pi, pi) takes the general wrap.
    for i in range(t):
        tu, adt = turn[i], accel_dt[i]
        for j in range(k):
            th[j] = th[j] + v[j] * tu[j]
        for j in range(k):
            far |= not (-pi - pi <= th[j] < pi + pi)
        if far:
            for j in range(k):
                th[j] = wrap_far(th[j])
        else:
            for j in range(k):
                th[j] = wrap(th[j])
        for j in range(k):
            st, ct = sincos(th[j])
            vdt = v[j] * dt
            x[j] = x[j] + vdt * ct
            y[j] = y[j] + vdt * st
            v[j] = min(max(v[j] + adt[j], v_min), v_max)
        out[0, i + 1] = x
        out[1, i + 1] = y
        out[2, i + 1] = th
        out[3, i + 1] = v


@jit.njit(error_model="numpy")
def _limit_steer_rate(steer, steer0, max_step):  # pragma: no cover - compiled
    for j in range(steer.shape[0]):
        prev = steer0
        for i in range(steer.shape[1]):
            s = min(max(steer[j, i], prev - max_step), prev + max_step)
            steer[j, i] = s
            prev = s


def rollout_into(state0: np.ndarray, controls: np.ndarray, dt_s: float, wheelbase_m: float, max_accel_mps2: float,
                 max_steer_rad: float, min_speed_mps: float, max_speed_mps: float, clamp: bool) -> np.ndarray:
    """The compiled :func:`cfu.dynamics.rollout`: ``state0 (K, 4)``, ``controls (K, T, 2)`` float32
    -> states ``(4, T + 1, K)`` (component-major)."""
    k, t = controls.shape[:2]
    out = np.empty((4, t + 1, k), F32)
    # The scalars in float32 as numpy's expressions form them (``F32(dt_s / L)``, clip bounds).
    _rollout(state0, controls, F32(dt_s), F32(dt_s / wheelbase_m), F32(max_accel_mps2), F32(max_steer_rad),
             F32(min_speed_mps), F32(max_speed_mps), bool(clamp), out)
    return out


def limit_steer_rate_inplace(steer_rad: np.ndarray, steer0_rad: float, max_step_rad: float) -> None:
    """The compiled :func:`cfu.dynamics.limit_steer_rate` on a ``(K, T)`` float32 array or view."""
    _limit_steer_rate(steer_rad, steer_rad.dtype.type(steer0_rad), steer_rad.dtype.type(max_step_rad))


def warm_up() -> None:
    """Compile this module's kernels (for the layouts the controller passes: contiguous controls,
    and the strided steering view of a ``(K, T, 2)`` array)."""
    controls = np.zeros((2, 3, 2), F32)
    rollout_into(np.zeros((2, 4), F32), controls, 0.1, 0.3, 1.0, 0.5, 0.0, 1.0, True)
    limit_steer_rate_inplace(controls[..., 1], 0.0, 0.1)
    limit_steer_rate_inplace(np.zeros((1, 3), F32), 0.0, 0.1)
