"""The C-Uniform and CFU initialisers' K x T sampling loop, compiled: one pass per sample, the state
in registers, each policy row's CDF found (C-Uniform: stored; CFU: decoded once per cycle).

Numpy references (what the tests compare with):

* :func:`table_steering` - :func:`cfu.samplers.sample_steering` over a
  :class:`cfu.samplers.TablePolicy` (the cell lookup of :meth:`cfu.supervision.policy.PolicyTable.lookup`,
  the stored CDF row, inverse CDF, jitter, clamp, :func:`cfu.dynamics.step_fixed_speed`);
* :class:`FieldTableKernel` - the same loop over a :class:`cfu.samplers.FieldPolicy` whose field is
  the decoded table (the nearest cell and heading bin of :meth:`FieldPolicy.rows`, the shared decoder
  ``rank -> A``, softmax CDF), in the exported sampler graph's step-major layout.

Tolerance (``tests/test_kernels_sampling.py``): the same float32 operations in the same order, so
the same action bin wherever a uniform is not within a few float32 ulps of a CDF edge (the
kernel's ``tan``/``cos``/``sin``/``exp`` are libm's, numpy's its own, up to 1 ulp apart, and a
pose that moves by an ulp can cross a cell border): at least 99.9 % of the sequences identical,
and their poses within 1e-5 m (C-Uniform) / 1e-4 m (CFU, 20 steps) and 1e-5 rad.

Both kernels run on one thread (no ``prange``): the controller shares its cores with the drivers.
Call :func:`warm_up` at start-up (the samplers' constructors do): numba compiles on first use.
"""

from __future__ import annotations

import math

import numpy as np

from cfu import jit

__all__ = ["table_steering", "FieldTableKernel", "warm_up"]

F32 = np.float32


@jit.njit
def _wrap(theta):
    """cfu.dynamics.wrap_angle in float32, ``(theta + pi) % (2 pi) - pi``, to the bit: within one
    period either side the remainder is one exact add or subtract (what numpy's float ``%``, an
    exact fmod and a sign fix, gives there); the general ``%`` (a libm call) only beyond."""
    pi = np.float32(math.pi)
    period = np.float32(2.0) * pi
    v = theta + pi
    if v < np.float32(0.0):
        if v >= -period:
            return (v + period) - pi
    elif v < period:
        return v - pi
    elif v < np.float32(2.0) * period:
        return (v - period) - pi
    return v % period - pi


@jit.njit
def _draw(cdf, row, u):
    """``min(count(cdf[row] < u), A - 1)``: the numpy reference's count, branch-free (a bisection's
    unpredictable branches cost more than the 31 comparisons, which vectorise)."""
    a = cdf.shape[1]
    n = 0
    for c in range(a):
        n += cdf[row, c] < u
    return min(n, a - 1)


@jit.njit
def _table_loop(row_of, cdf, cell_xy, cell_theta, n_headings, radius, bins, max_steer, speed, dt, wheelbase, uniforms, jitter, steer, poses):
    k, t = uniforms.shape
    side = 2 * radius + 1
    sentinel = cdf.shape[0] - 1
    shift = n_headings // 2 - 1
    turn = speed / wheelbase
    # Step-major: the K samples of a step are independent, so the CPU overlaps their lookups and
    # trigonometry (one sample's steps form a dependency chain ~3x slower to run alone).
    for i in range(k):
        poses[i, 0, 0] = 0.0
        poses[i, 0, 1] = 0.0
        poses[i, 0, 2] = 0.0
    for s in range(t):
        for i in range(k):
            x = poses[i, s, 0]
            y = poses[i, s, 1]
            th = poses[i, s, 2]
            # PolicyTable.lookup: rint(x / cell) in float32, the heading in float64, wrapped.
            ix = int(np.rint(x / cell_xy)) + radius
            iy = int(np.rint(y / cell_xy)) + radius
            ih = (int(np.rint(np.float64(th) / cell_theta)) + shift) % n_headings
            row = sentinel
            if 0 <= ix < side and 0 <= iy < side:
                r = row_of[(ix * side + iy) * n_headings + ih]
                if r >= 0:
                    row = r
            st = bins[_draw(cdf, row, uniforms[i, s])] + jitter[i, s]
            st = min(max(st, -max_steer), max_steer)
            steer[i, s] = st
            # cfu.dynamics.step_fixed_speed, operation for operation.
            th = _wrap(th + turn * np.tan(st) * dt)
            poses[i, s + 1, 0] = x + speed * np.cos(th) * dt
            poses[i, s + 1, 1] = y + speed * np.sin(th) * dt
            poses[i, s + 1, 2] = th


def _float32_matrix(name: str, a, shape: tuple) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=F32)
    if arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, the sampler needs {shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has non-finite values")
    return arr


def table_steering(row_of: np.ndarray, cdf: np.ndarray, cell_xy_m: float, cell_theta_rad: float, n_headings: int, radius_cells: int,
                   bins: np.ndarray, max_steer_rad: float, speed_mps: float, dt_s: float, wheelbase_m: float,
                   uniforms: np.ndarray, jitter: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C-Uniform steering ``(K, T)`` and poses ``(K, T + 1, 3)`` (see the module docstring).

    Args:
        row_of: ``(side^2 * n_headings,)`` int32 row of each cell of the dense volume (-1: none), the
            :class:`cfu.supervision.config.Discretisation`'s layout.
        cdf: ``(N + 1, A)`` float32 CDF rows, the last the uniform sentinel.
        bins: ``(A,)`` steering angles [rad]; ``uniforms``, ``jitter``: ``(K, T)``.
    """
    a = cdf.shape[1] if np.ndim(cdf) == 2 else -1
    if a < 2 or len(bins) != a:
        raise ValueError(f"cdf has shape {np.shape(cdf)} and bins {np.shape(bins)}: the sampler needs (N + 1, A) and (A,)")
    side = 2 * int(radius_cells) + 1
    if np.shape(row_of) != (side * side * int(n_headings),):
        raise ValueError(f"row_of has shape {np.shape(row_of)}, the volume has {side * side * int(n_headings)} cells")
    k, t = np.shape(uniforms) if np.ndim(uniforms) == 2 else (-1, -1)
    if k < 1 or t < 1:
        raise ValueError(f"uniforms has shape {np.shape(uniforms)}, the sampler needs (K, T)")
    u = _float32_matrix("uniforms", uniforms, (k, t))
    j = _float32_matrix("jitter", jitter, (k, t))
    steer = np.empty((k, t), F32)
    poses = np.empty((k, t + 1, 3), F32)
    _table_loop(np.ascontiguousarray(row_of, dtype=np.int32), np.ascontiguousarray(cdf, dtype=F32), F32(cell_xy_m), float(cell_theta_rad),
                int(n_headings), int(radius_cells), np.ascontiguousarray(bins, dtype=F32), F32(max_steer_rad), F32(speed_mps), F32(dt_s),
                F32(wheelbase_m), u, j, steer, poses)
    return steer, poses


@jit.njit
def _field_loop(table, weight_t, bias, geo, bins, max_steer, speed, dt, wheelbase, uniforms, jitter, stamp, slot, cache, cycle, steer, poses):
    t, k = uniforms.shape
    rank, a = weight_t.shape
    sx, ox, sy, oy, sh, oh, wrap_h, period_h, hi_c, hi_r, hi_h, coef_c, coef_r = geo
    turn = speed / wheelbase
    used = 0
    logits = np.empty(a, np.float32)
    for i in range(k):
        poses[0, 0, i] = 0.0
        poses[1, 0, i] = 0.0
        poses[2, 0, i] = 0.0
    for s in range(t):
        for i in range(k):
            x = poses[0, s, i]
            y = poses[1, s, i]
            th = poses[2, s, i]
            # FieldPolicy.rows: the nearest cell (clamped to the crop) and heading bin, in float32.
            col = min(max(np.floor(x * sx + ox), np.float32(0.0)), hi_c)
            rw = min(max(np.floor(y * sy + oy), np.float32(0.0)), hi_r)
            v = th * sh + oh
            v = v - np.floor(v * wrap_h) * period_h
            h = min(max(np.floor(v), np.float32(0.0)), hi_h)
            row = int(rw * coef_r + (col * coef_c + h))
            if stamp[row] != cycle:
                # First visit this cycle: decode (rank -> A), softmax CDF as FieldPolicy.cdf does.
                stamp[row] = cycle
                slot[row] = used
                # Each logit summed bias first, then rank by rank; the loop over the actions
                # vectorises (the order of each sum is kept).
                logits[:] = bias
                for r in range(rank):
                    e = table[row, r]
                    for c in range(a):
                        logits[c] += weight_t[r, c] * e
                top = logits[0]
                for c in range(1, a):
                    top = max(top, logits[c])
                total = np.float32(0.0)
                for c in range(a):
                    total += np.exp(logits[c] - top)
                    cache[used, c] = total
                for c in range(a):
                    cache[used, c] = cache[used, c] / total
                used += 1
            st = bins[_draw(cache, slot[row], uniforms[s, i])] + jitter[s, i]
            st = min(max(st, -max_steer), max_steer)
            steer[s, i] = st
            th = _wrap(th + turn * np.tan(st) * dt)
            poses[0, s + 1, i] = x + speed * np.cos(th) * dt
            poses[1, s + 1, i] = y + speed * np.sin(th) * dt
            poses[2, s + 1, i] = th
    return used


class FieldTableKernel:
    """CFU sampling from a field table ``(rows * cols * Hb, rank)`` (the exported ``table`` graph's
    output), the decoder ``rank -> A`` and the field's geometry (:func:`cfu.modelconfig.field_constants`).

    Each table row visited in a cycle is decoded once (a stamp per row says whether this cycle has
    its CDF; the CDFs of the visited rows sit side by side). Not for concurrent calls: one kernel
    per sampler. ``sample`` takes and returns the unrolled sampler graph's layout:
    ``uniforms``, ``jitter`` ``(T, K)``; ``steer (T, K)``, ``poses (3, T + 1, K)``.
    """

    def __init__(self, decoder_weight: np.ndarray, decoder_bias: np.ndarray, constants: dict, n_rows: int, bins: np.ndarray,
                 max_steer_rad: float, wheelbase_m: float):
        w = np.ascontiguousarray(decoder_weight, dtype=F32)
        if w.ndim != 2 or w.shape[0] < 2:
            raise ValueError(f"decoder weight has shape {w.shape}, the sampler needs (A, rank)")
        self.n_actions, self.rank = w.shape
        self.weight_t = np.ascontiguousarray(_float32_matrix("decoder weight", w, w.shape).T)  # (rank, A)
        self.bias = _float32_matrix("decoder bias", decoder_bias, (self.n_actions,))
        self.bins = _float32_matrix("action bins", bins, (self.n_actions,))
        k = constants
        self.geo = tuple(F32(v) for v in (k["scale"][0], k["offset"][0], k["scale"][1], k["offset"][1], k["scale"][2], k["offset"][2],
                                          k["wrap"][2], k["period"][2], k["hi"][0], k["hi"][1], k["hi"][2], k["coef"][0], k["coef"][1]))
        reach = (k["hi"][0] + 1) * k["coef"][0]  # rows of one cell row of the crop, times the cell rows
        if int((k["hi"][1] + 1) * reach) != int(n_rows):
            raise ValueError(f"the field constants index {int((k['hi'][1] + 1) * reach)} table rows, the table has {n_rows}")
        self.n_rows = int(n_rows)
        self.max_steer = F32(max_steer_rad)
        self.wheelbase = F32(wheelbase_m)
        self.stamp = np.zeros(self.n_rows, np.int64)
        self.slot = np.zeros(self.n_rows, np.int64)
        self.cache = np.empty((0, self.n_actions), F32)
        self.cycle = 0
        self.rows_decoded = 0  # in the last call (a measure of how much the memo saves)

    def sample(self, table: np.ndarray, uniforms: np.ndarray, jitter: np.ndarray, speed_mps: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        t, k = np.shape(uniforms) if np.ndim(uniforms) == 2 else (-1, -1)
        if t < 1 or k < 1:
            raise ValueError(f"uniforms has shape {np.shape(uniforms)}, the sampler needs (T, K)")
        tab = _float32_matrix("field table", table, (self.n_rows, self.rank))
        u = _float32_matrix("uniforms", uniforms, (t, k))
        j = _float32_matrix("jitter", jitter, (t, k))
        need = min(self.n_rows, t * k)
        if len(self.cache) < need:
            self.cache = np.empty((need, self.n_actions), F32)
        self.cycle += 1
        steer = np.empty((t, k), F32)
        poses = np.empty((3, t + 1, k), F32)
        self.rows_decoded = _field_loop(tab, self.weight_t, self.bias, self.geo, self.bins, self.max_steer, F32(speed_mps), F32(dt_s),
                                        self.wheelbase, u, j, self.stamp, self.slot, self.cache, self.cycle, steer, poses)
        return steer, poses


def warm_up() -> None:
    """Compile both kernels (or load them from numba's cache) at a tiny size, with the argument
    types the samplers pass; a no-op when the compiled path is off."""
    if not jit.enabled():
        return
    u = np.full((2, 3), 0.5, F32)
    bins = np.linspace(-0.5, 0.5, 3, dtype=F32)
    cdf = np.tile(np.array([1 / 3, 2 / 3, 1.0], F32), (2, 1))
    table_steering(np.zeros(3 * 3 * 4, np.int32), cdf, 0.1, math.pi / 2, 4, 1, bins, 0.5, 1.0, 0.1, 0.3, u, np.zeros_like(u))
    consts = {"scale": [10.0, -10.0, 2 / math.pi], "offset": [1.0, 1.0, 2.5], "wrap": [0, 0, 0.25], "period": [0, 0, 4.0],
              "hi": [1, 1, 3], "coef": [4, 8, 1]}
    kernel = FieldTableKernel(np.zeros((3, 2), F32), np.zeros(3, F32), consts, 16, bins, 0.5, 0.3)
    kernel.sample(np.zeros((16, 2), F32), u.T, np.zeros_like(u.T), 1.0, 0.1)
