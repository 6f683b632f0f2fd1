"""The C-Uniform and CFU initialisers' K x T sampling loop, compiled, on one thread.

Each step runs in three passes over the K samples: a vectorised one that finds each state's
policy row (its cell and heading bin), a scalar one that looks the row's CDF up (C-Uniform: the
stored CDF; CFU: the table row, decoded once per cycle) and draws its bin, and a vectorised one
that propagates all K states (``tan``, wrap, ``sin``/``cos``: Cephes' float32 polynomials, which
the compiler vectorises where a libm call per sample cannot be).

Numpy references (what the tests compare with):

* :func:`table_steering` - :func:`cfu.samplers.sample_steering` over a
  :class:`cfu.samplers.TablePolicy` (the cell lookup of :meth:`cfu.supervision.policy.PolicyTable.lookup`,
  the stored CDF row, inverse CDF, jitter, clamp, :func:`cfu.dynamics.step_fixed_speed`);
* :class:`FieldTableKernel` - the same loop over a :class:`cfu.samplers.FieldPolicy` whose field is
  the decoded table (the nearest cell and heading bin of :meth:`FieldPolicy.rows`, the shared decoder
  ``rank -> A``, softmax CDF), in the exported sampler graph's step-major layout; given the table
  layer, the same loop over the table that ``cells @ weight + bias`` makes (each visited row
  computed on its first visit, its channel sums reassociated so that they vectorise: within ulps
  of onnxruntime's Gemm, whose order is its own, not bit for bit, so a bin can flip where a
  uniform is within ulps of a CDF edge: the same tolerance).

Tolerance (``tests/test_kernels_sampling.py``): the references' float32 operations in their
order, with ``tan``, ``sin``, ``cos`` and ``exp`` within 1 ulp of numpy's (not always the same
ulp; ``tan`` 2 ulps beyond pi / 4 of steering): the same bin wherever a uniform is not within ulps of a CDF edge and a pose not within ulps
of a cell border, which makes at least 99.9 % of the sequences identical, and their poses agree
within 1e-5 rad and 1e-5 m per 5 m of path (an ulp of heading per step grows with the distance;
1e-4 m against the unrolled graph, which propagates in cell units).

Call :func:`warm_up` at start-up (the samplers' constructors do): numba compiles on first use.
"""

from __future__ import annotations

import math

import numpy as np

from cfu import jit

__all__ = ["table_steering", "FieldTableKernel", "warm_up"]

F32 = np.float32
#: numba's numpy error model: no zero-division check per float division, which would keep the
#: propagation pass from vectorising (the divisors here are never zero).
_KW = {"error_model": "numpy"}
_INLINE = {"error_model": "numpy", "inline": "always"}
#: pi/2 in three parts (Cody-Waite), for the reductions of tan, sin and cos.
_PIO2 = (1.5703125, 4.837512969970703e-4, 7.549789954891882e-8)


@jit.njit(**_INLINE)
def _reduce(x):
    """``(q, r)``: ``x = q pi/2 + r``, ``|r| <= pi/4``."""
    q = np.rint(x * np.float32(2.0 / math.pi))
    r = ((x - q * np.float32(_PIO2[0])) - q * np.float32(_PIO2[1])) - q * np.float32(_PIO2[2])
    return q, r


@jit.njit(**_INLINE)
def _tan(x):
    """Cephes' tanf (|x| < 3 pi / 4; steering angles are within pi / 2): within 1 ulp of np.tan for
    |x| <= pi / 4 (the steering of every vehicle here), 2 ulps beyond."""
    q, r = _reduce(x)
    z = r * r
    t = (((((np.float32(9.38540185543e-3) * z + np.float32(3.11992232697e-3)) * z + np.float32(2.44301354525e-2)) * z
           + np.float32(5.34112807005e-2)) * z + np.float32(1.33387994085e-1)) * z + np.float32(3.33331568548e-1)) * z * r + r
    return -np.float32(1.0) / t if np.int32(q) & 1 else t


@jit.njit(**_INLINE)
def _sincos(x):
    """Cephes' sinf and cosf of one reduction (|x| <= 2 pi): within 1 ulp of np.sin, np.cos."""
    q, r = _reduce(x)
    z = r * r
    s = ((np.float32(-1.9515295891e-4) * z + np.float32(8.3321608736e-3)) * z - np.float32(1.6666654611e-1)) * z * r + r
    c = ((np.float32(2.443315711809948e-5) * z - np.float32(1.388731625493765e-3)) * z + np.float32(4.166664568298827e-2)) * z * z \
        - np.float32(0.5) * z + np.float32(1.0)
    n = np.int32(q)
    sv = c if n & 1 else s
    cv = s if n & 1 else c
    return (-sv if n & 2 else sv), (-cv if (n + 1) & 2 else cv)


@jit.njit(**_INLINE)
def _wrap(theta):
    """cfu.dynamics.wrap_angle in float32, ``(theta + pi) % (2 pi) - pi``, to the bit for
    ``|theta| < 2.9 pi`` (the callers check that a step turns less than pi): there numpy's float
    ``%`` (an exact fmod and a sign fix) is one exact add or subtract of the period."""
    pi = np.float32(math.pi)
    period = np.float32(2.0) * pi
    v = theta + pi
    v = v + period if v < np.float32(0.0) else v
    v = v - period if v >= period else v
    return v - pi


@jit.njit(**_INLINE)
def _draw(cdf, row, u):
    """``min(count(cdf[row] < u), A - 1)``: the numpy reference's count, branch-free (a bisection's
    unpredictable branches cost more than the 31 comparisons, which vectorise)."""
    a = cdf.shape[1]
    n = 0
    for c in range(a):
        n += cdf[row, c] < u
    return min(n, a - 1)


@jit.njit(**_KW)
def _propagate(steer, x0, y0, th0, x1, y1, th1, speed, dt, turn):
    """:func:`cfu.dynamics.step_fixed_speed` of K states, operation for operation (vectorised)."""
    for i in range(steer.shape[0]):
        th = _wrap(th0[i] + turn * _tan(steer[i]) * dt)
        s, c = _sincos(th)
        x1[i] = x0[i] + speed * c * dt
        y1[i] = y0[i] + speed * s * dt
        th1[i] = th


@jit.njit(**_KW)
def _table_loop(row_of, cdf, cell_xy, cell_theta, n_headings, radius, bins, max_steer, speed, dt, wheelbase, uniforms, jitter, steer, poses):
    k, t = uniforms.shape
    side = 2 * radius + 1
    sentinel = cdf.shape[0] - 1
    shift = n_headings // 2 - 1
    turn = speed / wheelbase
    flat = np.empty(k, np.int64)
    poses[:, 0] = 0.0
    for s in range(t):
        xs, ys, ths = poses[0, s], poses[1, s], poses[2, s]
        for i in range(k):  # vectorised: each state's cell in the dense volume (-1: outside it)
            # PolicyTable.lookup: rint(x / cell) in float32, the heading in float64, wrapped (the
            # index of a wrapped heading is within one period of the range: a select, not a modulo).
            ix = np.int64(np.rint(xs[i] / cell_xy)) + radius
            iy = np.int64(np.rint(ys[i] / cell_xy)) + radius
            ih = np.int64(np.rint(np.float64(ths[i]) / cell_theta)) + shift
            ih = ih + n_headings if ih < 0 else ih
            ih = ih - n_headings if ih >= n_headings else ih
            inside = (ix >= 0) & (ix < side) & (iy >= 0) & (iy < side)
            flat[i] = (ix * side + iy) * n_headings + ih if inside else -1
        st = steer[s]
        for i in range(k):
            row = sentinel
            if flat[i] >= 0:
                r = row_of[flat[i]]
                if r >= 0:
                    row = r
            v = bins[_draw(cdf, row, uniforms[i, s])] + jitter[i, s]
            st[i] = min(max(v, -max_steer), max_steer)
        _propagate(st, xs, ys, ths, poses[0, s + 1], poses[1, s + 1], poses[2, s + 1], speed, dt, turn)


def _check_turn(speed_mps: float, dt_s: float, wheelbase_m: float, max_steer_rad: float) -> None:
    """The kernels' wrap assumes a step turns by less than half a turn."""
    if not 0.0 < max_steer_rad < math.pi / 2 or wheelbase_m <= 0.0 or dt_s <= 0.0:
        raise ValueError(f"max_steer_rad {max_steer_rad} must be in (0, pi/2), wheelbase_m {wheelbase_m} and dt_s {dt_s} positive")
    if abs(speed_mps) / wheelbase_m * math.tan(max_steer_rad) * dt_s >= 0.99 * math.pi:
        raise ValueError(f"speed {speed_mps} m/s over dt {dt_s} s turns up to half a turn per step: the sampler needs less")


def _float32_matrix(name: str, a, shape: tuple) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=F32)
    if arr.shape != shape:
        raise ValueError(f"{name} has shape {arr.shape}, the sampler needs {shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} has non-finite values")
    return arr


def _outputs(out: tuple[np.ndarray, np.ndarray] | None, t: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The step-major ``steer (T, K)`` and ``poses (3, T + 1, K)`` a kernel writes: ``out``, checked, or new ones."""
    if out is None:
        return np.empty((t, k), F32), np.empty((3, t + 1, k), F32)
    for name, a, shape in zip(("steer", "poses"), out, ((t, k), (3, t + 1, k))):
        if a.shape != shape or a.dtype != F32 or not a.flags.c_contiguous:
            raise ValueError(f"out {name} is {a.dtype} {a.shape} (contiguous: {a.flags.c_contiguous}), the kernel writes float32 {shape}")
    return out


def table_steering(row_of: np.ndarray, cdf: np.ndarray, cell_xy_m: float, cell_theta_rad: float, n_headings: int, radius_cells: int,
                   bins: np.ndarray, max_steer_rad: float, speed_mps: float, dt_s: float, wheelbase_m: float,
                   uniforms: np.ndarray, jitter: np.ndarray, out: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """C-Uniform steering ``(K, T)`` and poses ``(K, T + 1, 3)`` (see the module docstring): views
    of the step-major arrays the kernel writes, ``steer (T, K)`` and ``poses (3, T + 1, K)``.

    Args:
        row_of: ``(side^2 * n_headings,)`` int32 row of each cell of the dense volume (-1: none), the
            :class:`cfu.supervision.config.Discretisation`'s layout.
        cdf: ``(N + 1, A)`` float32 CDF rows, the last the uniform sentinel.
        bins: ``(A,)`` steering angles [rad]; ``uniforms``, ``jitter``: ``(K, T)``.
        out: the step-major ``steer (T, K)`` and ``poses (3, T + 1, K)`` to write (C-contiguous
            float32; the rows of a :meth:`cfu.samplers.Rollouts.step_major` pair, so that the costs
            read them without a copy), or None for new ones.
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
    _check_turn(speed_mps, dt_s, wheelbase_m, max_steer_rad)
    u = _float32_matrix("uniforms", uniforms, (k, t))
    j = _float32_matrix("jitter", jitter, (k, t))
    steer, poses = _outputs(out, t, k)
    _table_loop(np.ascontiguousarray(row_of, dtype=np.int32), np.ascontiguousarray(cdf, dtype=F32), F32(cell_xy_m), float(cell_theta_rad),
                int(n_headings), int(radius_cells), np.ascontiguousarray(bins, dtype=F32), F32(max_steer_rad), F32(speed_mps), F32(dt_s),
                F32(wheelbase_m), u, j, steer, poses)
    return steer.T, poses.transpose(2, 1, 0)


#: Cephes' expf (range reduction by ln 2 in two parts, a degree-6 polynomial): within 1 ulp of
#: numpy's float32 exp, and written in arithmetic the compiler vectorises over the actions (a libm
#: call per action was a third of the kernel's time).
_EXP_LO = -87.33654  # below, exp is under float32's smallest normal: clamped (a CDF step < 1e-37)
_LOG2E = 1.44269504088896341
_LN2_HI = 0.693359375
_LN2_LO = -2.12194440e-4
_EXP_POLY = (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1)


@jit.njit(**_INLINE)
def _softmax_cdf(logits, scale_bits, out):
    """``out = cumsum(exp(logits - max)) / total`` in float32, as :meth:`cfu.samplers.FieldPolicy.cdf`."""
    a = logits.shape[0]
    top = logits[0]
    for c in range(1, a):
        top = max(top, logits[c])
    p0, p1, p2, p3, p4, p5 = _EXP_POLY
    for c in range(a):
        x = max(logits[c] - top, np.float32(_EXP_LO))
        n = np.floor(x * np.float32(_LOG2E) + np.float32(0.5))
        x = x - n * np.float32(_LN2_HI) - n * np.float32(_LN2_LO)
        z = x * x
        y = (((((np.float32(p0) * x + np.float32(p1)) * x + np.float32(p2)) * x + np.float32(p3)) * x + np.float32(p4)) * x + np.float32(p5)) * z + x + np.float32(1.0)
        out[c] = y
        scale_bits[c] = (np.int32(n) + np.int32(127)) << np.int32(23)
    scale = scale_bits.view(np.float32)  # 2^n
    total = np.float32(0.0)
    for c in range(a):
        total += out[c] * scale[c]
        out[c] = total
    for c in range(a):
        out[c] = out[c] / total


#: The table layer's dot products may be reassociated (and fused) so that they vectorise: with a
#: trip count of the rank (8) the compiler's vectorised loops ran the scalar remainder, ~140 ns a row.
_REASSOC = {"error_model": "numpy", "fastmath": {"reassoc", "contract"}}


@jit.njit(**_REASSOC)
def _layer_row(feats, block, bias, out):
    """``out = feats (C,) @ block (rank, C).T + bias``: one table row from its cell's features and
    its heading's block of the table layer, each channel sum in the order the compiler vectorises
    it (not inlined: the caller's arithmetic keeps numpy's order)."""
    for r in range(out.shape[0]):
        acc = np.float32(0.0)
        for c in range(feats.shape[0]):
            acc += feats[c] * block[r, c]
        out[r] = acc + bias[r]


@jit.njit(**_KW)
def _field_loop(source, layer_w, layer_b, weight_t, bias, geo, bins, max_steer, speed, dt, wheelbase, uniforms, jitter, slot, visited, cache,
                steer, poses):
    t, k = uniforms.shape
    rank, a = weight_t.shape
    hb = layer_w.shape[0]  # 0: ``source`` is the table itself
    emb = np.empty(rank, np.float32)
    sx, ox, sy, oy, sh, oh, wrap_h, period_h, hi_c, hi_r, hi_h, coef_c, coef_r = geo
    turn = speed / wheelbase
    used = 0
    logits = np.empty(a, np.float32)
    scale_bits = np.empty(a, np.int32)
    finite = True  # every visited table row (checked here: the whole table's check cost 0.08 ms)
    rows = np.empty(k, np.int32)
    poses[:, 0] = 0.0
    for s in range(t):
        xs, ys, ths = poses[0, s], poses[1, s], poses[2, s]
        for i in range(k):  # vectorised
            # FieldPolicy.rows: the nearest cell (clamped to the crop) and heading bin, in float32.
            col = min(max(np.floor(xs[i] * sx + ox), np.float32(0.0)), hi_c)
            rw = min(max(np.floor(ys[i] * sy + oy), np.float32(0.0)), hi_r)
            v = ths[i] * sh + oh
            v = v - np.floor(v * wrap_h) * period_h
            h = min(max(np.floor(v), np.float32(0.0)), hi_h)
            rows[i] = np.int32(rw * coef_r + (col * coef_c + h))
        for i in range(k):
            row = rows[i]
            at = slot[row]
            if at < 0:
                # First visit this cycle: decode (rank -> A), each logit summed bias first, then
                # rank by rank (the loop over the actions vectorises), and its softmax CDF.
                at = used
                slot[row] = at
                visited[at] = row
                used += 1
                if hb == 0:
                    emb[:] = source[row]
                else:
                    # The table layer's row of this cell and heading.
                    cell = row // hb
                    h = row - cell * hb
                    _layer_row(source[cell], layer_w[h], layer_b[h], emb)
                logits[:] = bias
                for r in range(rank):
                    e = emb[r]
                    finite &= np.isfinite(e)
                    for c in range(a):
                        logits[c] += weight_t[r, c] * e
                _softmax_cdf(logits, scale_bits, cache[at])
            v = bins[_draw(cache, at, uniforms[s, i])] + jitter[s, i]
            steer[s, i] = min(max(v, -max_steer), max_steer)
        _propagate(steer[s], poses[0, s], poses[1, s], poses[2, s], poses[0, s + 1], poses[1, s + 1], poses[2, s + 1], speed, dt, turn)
    for n in range(used):  # the next cycle's table is another map's: forget this one's rows
        slot[visited[n]] = -1
    return used if finite else -1


class FieldTableKernel:
    """CFU sampling from a field table ``(rows * cols * Hb, rank)`` (the exported ``table`` graph's
    output), the decoder ``rank -> A`` and the field's geometry (:func:`cfu.modelconfig.field_constants`);
    or, given the field head's table layer (``table_layer``: weight ``(C, Hb * rank)``, bias
    ``(Hb * rank,)``), from the cell features ``(rows * cols, C)`` that feed it (the ``cells``
    graph's output): then each visited row is ``cells[row // Hb] @ weight[:, h * rank:(h + 1) * rank]
    + bias[h * rank:(h + 1) * rank]`` with ``h = row % Hb``, computed here (a few thousand of the
    table's rows are visited per cycle; onnxruntime's Gemm for all of them was a quarter of the
    sampler's time).

    Each table row visited in a cycle is computed (from the cells) and decoded once: ``slot`` says
    where its CDF is (-1: not yet), the CDFs of the visited rows sit side by side, and the visited
    rows' slots are cleared at the end. Not for concurrent calls: one kernel per sampler. ``sample``
    takes and returns the unrolled sampler graph's layout: ``uniforms``, ``jitter`` ``(T, K)``;
    ``steer (T, K)``, ``poses (3, T + 1, K)``.
    """

    def __init__(self, decoder_weight: np.ndarray, decoder_bias: np.ndarray, constants: dict, n_rows: int, bins: np.ndarray,
                 max_steer_rad: float, wheelbase_m: float, table_layer: tuple[np.ndarray, np.ndarray] | None = None):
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
        hb = int(k["hi"][2]) + 1
        if table_layer is None:
            self.source_shape = (self.n_rows, self.rank)
            self.layer_w = np.zeros((0, self.rank, 0), F32)
            self.layer_b = np.zeros((0, self.rank), F32)
        else:
            lw = np.asarray(table_layer[0], dtype=F32)
            if lw.ndim != 2 or lw.shape[1] != hb * self.rank or lw.shape[0] < 1 or self.n_rows % hb:
                raise ValueError(f"table layer weight has shape {lw.shape}, the sampler needs (C, {hb} headings * rank {self.rank})")
            lw = _float32_matrix("table layer weight", lw, lw.shape)
            # (Hb, rank, C): a heading's block contiguous, the channels innermost (the sum that vectorises).
            self.layer_w = np.ascontiguousarray(lw.reshape(lw.shape[0], hb, self.rank).transpose(1, 2, 0))
            self.layer_b = _float32_matrix("table layer bias", table_layer[1], (hb * self.rank,)).reshape(hb, self.rank)
            self.source_shape = (self.n_rows // hb, lw.shape[0])
        self.max_steer = F32(max_steer_rad)
        self.wheelbase = F32(wheelbase_m)
        self.slot = np.full(self.n_rows, -1, np.int32)
        self.visited = np.empty(0, np.int32)
        self.cache = np.empty((0, self.n_actions), F32)
        self.rows_decoded = 0  # in the last call (a measure of how much the memo saves)

    def sample(self, source: np.ndarray, uniforms: np.ndarray, jitter: np.ndarray, speed_mps: float, dt_s: float,
               out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``source``: the field table ``(rows * cols * Hb, rank)``, or with a table layer the cell
        features ``(rows * cols, C)``; ``out``: the ``steer (T, K)`` and ``poses (3, T + 1, K)`` to
        write (as :func:`table_steering`'s), or None for new ones."""
        t, k = np.shape(uniforms) if np.ndim(uniforms) == 2 else (-1, -1)
        if t < 1 or k < 1:
            raise ValueError(f"uniforms has shape {np.shape(uniforms)}, the sampler needs (T, K)")
        _check_turn(speed_mps, dt_s, float(self.wheelbase), float(self.max_steer))
        src = np.ascontiguousarray(source, dtype=F32)
        what = "cell features" if len(self.layer_w) else "field table"
        if src.shape != self.source_shape:
            raise ValueError(f"{what} has shape {src.shape}, the sampler needs {self.source_shape}")
        u = _float32_matrix("uniforms", uniforms, (t, k))
        j = _float32_matrix("jitter", jitter, (t, k))
        need = min(self.n_rows, t * k)
        if len(self.cache) < need:
            self.cache = np.empty((need, self.n_actions), F32)
            self.visited = np.empty(need, np.int32)
        steer, poses = _outputs(out, t, k)
        self.rows_decoded = _field_loop(src, self.layer_w, self.layer_b, self.weight_t, self.bias, self.geo, self.bins, self.max_steer,
                                        F32(speed_mps), F32(dt_s), self.wheelbase, u, j, self.slot, self.visited, self.cache, steer, poses)
        if self.rows_decoded < 0:
            raise ValueError(f"{what} has non-finite values in the rows the samples visited (a diverged model?)")
        return steer, poses


def warm_up() -> None:
    """Compile the kernels (or load them from numba's cache; the CFU one from a table and from cells) at a tiny size, with the argument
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
    kernel = FieldTableKernel(np.zeros((3, 2), F32), np.zeros(3, F32), consts, 16, bins, 0.5, 0.3, (np.zeros((5, 8), F32), np.zeros(8, F32)))
    kernel.sample(np.zeros((4, 5), F32), u.T, np.zeros_like(u.T), 1.0, 0.1)
