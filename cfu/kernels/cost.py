"""The trajectory cost over the built-in critics as one fused, compiled pass over ``K x (T + 1)``.

Numpy reference: :meth:`cfu.costs.TrajectoryCost.reference` (the critics of :mod:`cfu.critics`
composed as that method does; :meth:`cfu.costs.TrajectoryCost.__call__` runs this kernel when
:func:`cfu.jit.enabled` and every enabled critic is a built-in one, see :func:`plan_for`).

Blocks of :data:`BLOCK` samples, step by step: the goal distance, the footprint occupancy (the
discs' lookups in the filtered costmap), the gap to the moving obstacles' predicted discs and the
nearest route point are computed once per state and shared by the critics that read them; each
critic is then one loop over the block without calls or branches. A sample stops accumulating at
its first collision or goal state (a block stops when all of its samples have), and the held
critics pay their collision-state value for the remaining steps, exactly the reference's
semantics. Nothing of size ``(K, T + 1)`` is built. Fusing the rollout in would save only the
cost's own ``sin``/``cos`` (~3 of ~21 ns per sample-step, measured), so the two stay apart.

Tolerance against the reference (``tests/test_kernels_cost.py``): totals and parts to a relative
1e-4 (float32 sums of up to ``T + 1`` terms, a few ulp each where numpy's order differs, and
``cos``/``sin`` from :func:`cfu.kernels.rollout.sincos`, ``hypot`` from libm, instead of numpy's
SIMD float32 routines: 1 ulp each);
``collided``, ``reached`` and ``first_collision`` exactly, except for a sample where some state's
value lies within float eps of a discrete decision (a costmap cell edge under a footprint disc,
an occupancy or gap threshold, the goal tolerance): there 1 ulp of ``cos`` may flip it.
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass, field

import numpy as np

from cfu import jit
from cfu.kernels.rollout import sincos, wrap, wrap_far

__all__ = ["CostPlan", "GOAL_DISTANCE", "TERMINAL", "GOAL_ANGLE", "OBSTACLE", "DYNAMIC_OBSTACLE", "PATH_FOLLOW",
           "PATH_ALIGN", "PATH_ANGLE", "INACTIVE", "evaluate", "warm_up"]

F32 = np.float32

#: Critic kinds the kernel knows (``CostPlan.codes``); INACTIVE: a critic that scores nothing this
#: cycle (a path critic without a route, the goal angle without a goal heading): its part is 0.
INACTIVE, GOAL_DISTANCE, TERMINAL, GOAL_ANGLE, OBSTACLE, DYNAMIC_OBSTACLE, PATH_FOLLOW, PATH_ALIGN, PATH_ANGLE = range(-1, 8)


@dataclass
class CostPlan:
    """The kernel's inputs for one cycle's critics (built by :meth:`cfu.costs.TrajectoryCost`).

    Attributes:
        codes: ``(C,)`` int64 kind of each enabled critic, in the configured order.
        weight, power: ``(C,)`` float32.
        params: ``(C, 4)`` float32, per kind (see :func:`_score`): goal angle (threshold^2, goal yaw);
            obstacle (threshold, penalty, escape margin); dynamic obstacle (margin, penalty, first
            late step); path follow (carrot x, y); path align (step, states measured); path angle
            (step, states measured, tolerance).
        goal: ``(2,)``; goal_tol2: the goal tolerance squared (float32, as the reference squares it).
        table: the footprint table's padded filtered costmap, flat; table_geo: ``(5,)`` float32
            ``(h, w + 2, 1 / resolution, column offset, row offset)``; discs: ``(n, 2)`` body-frame centres.
        tracks: ``(M, >= T + 1, 2)`` predicted centres, radii ``(M, >= T + 1)``, disc_radius the
            footprint discs' radius, track_reach the farthest a disc centre lies from the origin.
        seg_a, seg_ab: ``(S, 2)`` the route's segments (start, vector), seg_inv_len2 and seg_heading ``(S,)``.
        early_exit: the cost configuration's.
    """

    codes: np.ndarray
    weight: np.ndarray
    power: np.ndarray
    params: np.ndarray
    goal: np.ndarray
    goal_tol2: np.float32
    table: np.ndarray
    table_geo: np.ndarray
    discs: np.ndarray
    tracks: np.ndarray
    radii: np.ndarray
    disc_radius: np.float32
    track_reach: np.float32
    seg_a: np.ndarray
    seg_ab: np.ndarray
    seg_inv_len2: np.ndarray
    seg_heading: np.ndarray
    early_exit: bool
    prepared: dict = field(default_factory=dict, repr=False)  # rollout length -> the loop's critic arrays


@jit.njit(inline="always", error_model="numpy")
def _occupancy(x, y, c, s, table, geo, discs):  # pragma: no cover - compiled
    """:meth:`cfu.costs.FootprintTable.occupancy` of one pose (the same float32 steps)."""
    h = np.int64(geo[0])
    wp = np.int64(geo[1])
    inv = geo[2]
    ci = c * inv
    si = s * inv
    col0 = x * inv + geo[3]
    row0 = y * -inv + geo[4]
    total = np.float32(0.0)
    for d in range(discs.shape[0]):
        cx = discs[d, 0]
        cy = discs[d, 1]
        fc = ci * cx
        fr = si * cx
        if cy != 0:
            fc -= si * cy
            fr += ci * cy
        fc += col0
        fr = row0 - fr
        fc = min(max(fc, np.float32(0.0)), np.float32(wp - 1))
        fr = min(max(fr, np.float32(0.0)), np.float32(h + 1))
        total += table[np.int64(fr) * wp + np.int64(fc)]
    return total / np.float32(discs.shape[0])


@jit.njit(inline="always", error_model="numpy")
def _gap_block(t, xs, ys, cs, sn, n, discs, tracks, radii, disc_radius, reach, out):  # pragma: no cover - compiled
    """The smallest gap [m] from the footprint to a predicted disc at step ``t`` of ``n`` states;
    inf where every disc is beyond ``reach`` of the pose (those cannot be within the margin: the
    reference skips them too, and a gap beyond the margin scores as inf does). Track by track and
    disc by disc, so that the loop over the states vectorises."""
    for jj in range(n):
        out[jj] = np.float32(np.inf)
    for m in range(tracks.shape[0]):
        cx = tracks[m, t, 0]
        cy = tracks[m, t, 1]
        r = radii[m, t]
        lim = reach + r
        lim2 = lim * lim
        for d in range(discs.shape[0]):
            bx = discs[d, 0]
            by = discs[d, 1]
            for jj in range(n):
                x = xs[jj]
                y = ys[jj]
                dx = x - cx
                dy = y - cy
                px = x + bx * cs[jj] - by * sn[jj] - cx
                py = y + bx * sn[jj] + by * cs[jj] - cy
                g = np.float32(math.sqrt(px * px + py * py)) - r
                g = g if dx * dx + dy * dy <= lim2 else np.float32(np.inf)
                out[jj] = min(out[jj], g)
    for jj in range(n):
        out[jj] = out[jj] - disc_radius


@jit.njit(inline="always", error_model="numpy")
def _nearest_block(xs, ys, n, seg_a, seg_ab, seg_inv_len2, seg_heading, best, dist, heading):  # pragma: no cover - compiled
    """Distance to the route and its heading at the nearest point of ``n`` states
    (``cfu.critics._nearest_on_path``: the first of equally near segments), segment by segment, so
    that the loop over the states vectorises (a state's arithmetic is the same, in the same order)."""
    for jj in range(n):
        best[jj] = np.float32(np.inf)
        heading[jj] = np.float32(0.0)
    for j in range(seg_a.shape[0]):
        ax = seg_a[j, 0]
        ay = seg_a[j, 1]
        bx = seg_ab[j, 0]
        by = seg_ab[j, 1]
        il = seg_inv_len2[j]
        hd = seg_heading[j]
        for jj in range(n):
            rx = xs[jj] - ax
            ry = ys[jj] - ay
            u = (rx * bx + ry * by) * il
            u = min(max(u, np.float32(0.0)), np.float32(1.0))
            rx = rx - u * bx
            ry = ry - u * by
            d2 = rx * rx + ry * ry
            closer = d2 < best[jj]
            best[jj] = d2 if closer else best[jj]
            heading[jj] = hd if closer else heading[jj]
    for jj in range(n):
        dist[jj] = np.float32(math.sqrt(best[jj]))


@jit.njit(inline="always", error_model="numpy")
def _scaled(raw, weight, power):  # pragma: no cover - compiled
    """``weight * max(raw, 0) ** power`` (``power`` 1: ``weight * raw``), as ``CriticBase.scaled``."""
    if power != 1.0:
        raw = max(raw, np.float32(0.0)) ** power
    return weight * raw


@jit.njit(inline="always", error_model="numpy")
def _wrap_abs(a):  # pragma: no cover - compiled
    """``|(a + pi) % 2 pi - pi|`` in float32 (numpy's remainder; see :func:`cfu.kernels.rollout.wrap`)."""
    if a < np.float32(-2.0 * math.pi) or a >= np.float32(2.0 * math.pi):
        return abs(wrap_far(a))
    return abs(wrap(a))


@jit.njit(inline="always", error_model="numpy")
def _add_scaled(acc, raw, live, n, weight, power):  # pragma: no cover - compiled
    """``acc += scaled(raw)`` for the live samples of a block (a loop without calls for power 1)."""
    if power == 1.0:
        for jj in range(n):
            acc[jj] += weight * raw[jj] if live[jj] else np.float32(0.0)
    else:
        for jj in range(n):
            acc[jj] += _scaled(raw[jj], weight, power) if live[jj] else np.float32(0.0)


#: Samples scored together, step by step: each step's values of a block are short rows that stay
#: in L1 and each critic's loop over them has no branches (a sample's own states lie 4 K bytes
#: apart, a power of two that maps them all to the same cache sets: a sample-by-sample loop thrashes).
BLOCK = 128


@jit.njit(error_model="numpy")
def _evaluate(states, codes, weight, power, params, goal, goal_tol2, table, geo, discs, tracks, radii, disc_radius,
              reach, seg_a, seg_ab, seg_inv_len2, seg_heading, early_exit, need_occ, need_gap, need_path,
              total, acc, stop_at, any_collide, any_goal):  # pragma: no cover - compiled
    n_c = codes.shape[0]
    t1 = states.shape[1]
    k = states.shape[2]
    g0 = goal[0]
    g1 = goal[1]
    zero = np.float32(0.0)
    n_blocks = (k + BLOCK - 1) // BLOCK
    for b in jit.prange(n_blocks):
        lo = b * BLOCK
        n = min(BLOCK, k - lo)
        hi = lo + n
        live = np.empty(BLOCK, np.bool_)  # the state is counted (no stop before it)
        collide = np.empty(BLOCK, np.bool_)
        d2 = np.empty(BLOCK, np.float32)
        sn = np.zeros(BLOCK, np.float32)
        cs = np.zeros(BLOCK, np.float32)
        occ = np.zeros(BLOCK, np.float32)
        occ0 = np.zeros(BLOCK, np.float32)
        gap = np.full(BLOCK, np.inf, np.float32)
        gap0 = np.full(BLOCK, np.inf, np.float32)
        near_d = np.zeros(BLOCK, np.float32)
        near_h = np.zeros(BLOCK, np.float32)
        near_d2 = np.empty(BLOCK, np.float32)
        raw = np.empty(BLOCK, np.float32)
        stop = stop_at[lo:hi]
        stop[:] = t1
        acc[:, lo:hi] = 0.0
        for t in range(t1):
            xs = states[0, t, lo:hi]
            ys = states[1, t, lo:hi]
            ths = states[2, t, lo:hi]
            n_live = 0
            for jj in range(n):
                live[jj] = stop[jj] >= t
                n_live += live[jj]
                collide[jj] = False
                dx = xs[jj] - g0
                dy = ys[jj] - g1
                d2[jj] = dx * dx + dy * dy
            if n_live == 0:
                break
            # The values several critics share, once per state.
            if need_occ or need_gap:
                for jj in range(n):
                    sn[jj], cs[jj] = sincos(ths[jj])
            if need_occ:
                for jj in range(n):
                    occ[jj] = _occupancy(xs[jj], ys[jj], cs[jj], sn[jj], table, geo, discs)
                if t == 0:
                    occ0[:] = occ
            if need_gap:
                _gap_block(t, xs, ys, cs, sn, n, discs, tracks, radii, disc_radius, reach, gap)
                if t == 0:
                    gap0[:] = gap
            if need_path and t > 0:
                # only at the states a route critic reads (every point_step-th: Nav2's trajectory_point_step)
                read = False
                for i in range(n_c):
                    if (codes[i] == PATH_ALIGN or codes[i] == PATH_ANGLE) and (t - 1) % np.int64(params[i, 0]) == 0:
                        read = True
                if read:
                    _nearest_block(xs, ys, n, seg_a, seg_ab, seg_inv_len2, seg_heading, near_d2, near_d, near_h)
            for i in range(n_c):
                code = codes[i]
                w = weight[i]
                p = power[i]
                a = acc[i, lo:hi]
                if code == GOAL_DISTANCE:
                    _add_scaled(a, d2, live, n, w, p)
                elif code == GOAL_ANGLE:
                    for jj in range(n):
                        raw[jj] = _wrap_abs(ths[jj] - params[i, 1]) if d2[jj] <= params[i, 0] else zero
                    _add_scaled(a, raw, live, n, w, p)
                elif code == OBSTACLE:
                    for jj in range(n):
                        hit = t > 0 and occ[jj] > max(params[i, 0], occ0[jj] + params[i, 2])
                        collide[jj] |= hit
                        raw[jj] = zero if hit else occ[jj]
                    _add_scaled(a, raw, live, n, w, p)
                    for jj in range(n):  # a collision state pays the flat penalty instead
                        if live[jj] and t > 0 and occ[jj] > max(params[i, 0], occ0[jj] + params[i, 2]):
                            a[jj] += params[i, 1] - _scaled(zero, w, p)
                elif code == DYNAMIC_OBSTACLE:
                    scored = t > 0 and t < params[i, 2]
                    for jj in range(n):
                        hit = scored and gap[jj] < zero and gap[jj] < gap0[jj] - np.float32(1e-3)
                        collide[jj] |= hit
                        raw[jj] = zero if hit else min(max(np.float32(1.0) - gap[jj] / params[i, 0], zero), np.float32(1.0))
                    _add_scaled(a, raw, live, n, w, p)
                    for jj in range(n):
                        if live[jj] and scored and gap[jj] < zero and gap[jj] < gap0[jj] - np.float32(1e-3):
                            a[jj] += params[i, 1] - _scaled(zero, w, p)
                elif code == PATH_ALIGN or code == PATH_ANGLE:
                    if t > 0 and (t - 1) % np.int64(params[i, 0]) == 0:
                        for jj in range(n):
                            if code == PATH_ALIGN:
                                raw[jj] = near_d[jj] / params[i, 1]
                            else:
                                raw[jj] = max(_wrap_abs(ths[jj] - near_h[jj]) - params[i, 2], zero) / params[i, 1]
                    else:
                        raw[:n] = zero
                    _add_scaled(a, raw, live, n, w, p)
            for jj in range(n):
                if live[jj]:
                    at_goal = d2[jj] <= goal_tol2
                    any_collide[lo + jj] |= collide[jj]
                    any_goal[lo + jj] |= at_goal
                    if early_exit and (collide[jj] or at_goal):
                        stop[jj] = t
        # Terminal costs: at the last state of a rollout that ran to the end, at the collision
        # state of one that collided (with the held per-state critics' value there for the
        # remaining steps), none for one that reached the goal.
        for j in range(lo, hi):
            hit = early_exit and stop_at[j] < t1 and any_collide[j]
            survived = stop_at[j] == t1
            if survived or hit:
                at = t1 - 1 if survived else stop_at[j]
                x = states[0, at, j]
                y = states[1, at, j]
                dgx = x - g0
                dgy = y - g1
                dd = dgx * dgx + dgy * dgy
                remaining = np.float32(t1 - 1 - at)
                for i in range(n_c):
                    code = codes[i]
                    if code == TERMINAL:
                        acc[i, j] += _scaled(dd, weight[i], power[i])
                    elif code == PATH_FOLLOW:
                        fx = x - params[i, 0]
                        fy = y - params[i, 1]
                        acc[i, j] += _scaled(np.float32(math.sqrt(fx * fx + fy * fy)), weight[i], power[i])
                    elif hit and code == GOAL_DISTANCE:
                        acc[i, j] += _scaled(dd, weight[i], power[i]) * remaining
                    elif hit and code == GOAL_ANGLE:
                        r = _wrap_abs(states[2, at, j] - params[i, 1]) if dd <= params[i, 0] else zero
                        acc[i, j] += _scaled(r, weight[i], power[i]) * remaining
            tot = np.float32(0.0)
            for i in range(n_c):
                tot += acc[i, j]
            total[j] = tot


def _renamed(func, name: str):
    """``func`` under another name: numba's disk cache keys a function by its name and line, so the
    parallel variant of one source needs a name of its own (else the two overwrite each other)."""
    code = func.__code__
    changes = {"co_name": name, **({"co_qualname": name} if hasattr(code, "co_qualname") else {})}
    renamed = types.FunctionType(code.replace(**changes), func.__globals__, name, func.__defaults__, func.__closure__)
    renamed.__qualname__ = name
    return renamed


# The same loop over a thread pool (``prange`` over the blocks of K).
_evaluate_parallel = (jit.njit(parallel=True, error_model="numpy")(_renamed(_evaluate.py_func, "_evaluate_parallel"))
                      if jit.AVAILABLE else _evaluate)


def _prepare(plan: CostPlan, t1: int) -> tuple:
    """The loop's critic arrays for rollouts of ``t1`` states (once per plan and length: a cycle
    scores several batches)."""
    # Only the critics that score this cycle enter the loop (a critic costs ~2.5 ns per state there).
    active = plan.codes != INACTIVE
    codes, weight, power, params = plan.codes[active], plan.weight[active], plan.power[active], plan.params[active].copy()
    path = (codes == PATH_ALIGN) | (codes == PATH_ANGLE)
    # Their per-state cost is a mean over the measured states 1, 1 + step, ...
    params[path, 1] = [max(1, len(range(1, t1, int(step)))) for step in params[path, 0]]
    need_gap = bool(np.any(codes == DYNAMIC_OBSTACLE)) and plan.tracks.shape[0] > 0
    return active, codes, weight, power, params, bool(np.any(codes == OBSTACLE)), need_gap, bool(path.any())


def evaluate(plan: CostPlan, states: np.ndarray, threads: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cost of rollouts ``states (3 or 4, T + 1, K)`` (component-major, float32) under ``plan``:
    ``(total (K,), parts (C, K), collided (K,), reached (K,), first_collision (K,))``.
    ``threads`` > 1 runs the samples in parallel (numba's ``prange``, up to that many threads)."""
    if states.ndim != 3 or states.shape[0] < 3 or states.dtype != F32:
        raise ValueError(f"states must be float32 (>= 3, T + 1, K), got {states.dtype} {states.shape}")
    t1, k = states.shape[1:]
    if plan.tracks.shape[0] and plan.tracks.shape[1] < t1:
        raise ValueError(f"the moving obstacles are predicted for {plan.tracks.shape[1]} states, the rollouts have {t1}")
    prepared = plan.prepared.get(t1)
    if prepared is None:
        prepared = plan.prepared[t1] = _prepare(plan, t1)
    active, codes, weight, power, params, need_occ, need_gap, need_path = prepared
    n_a = len(codes)
    total = np.empty(k, F32)
    acc = np.empty((n_a, k), F32)
    stop_at = np.empty(k, np.int64)
    any_collide, any_goal = np.zeros(k, np.bool_), np.zeros(k, np.bool_)
    args = (states, codes, weight, power, params, plan.goal, plan.goal_tol2, plan.table, plan.table_geo,
            plan.discs, plan.tracks, plan.radii, plan.disc_radius, plan.track_reach, plan.seg_a, plan.seg_ab,
            plan.seg_inv_len2, plan.seg_heading, plan.early_exit, need_occ, need_gap, need_path,
            total, acc, stop_at, any_collide, any_goal)
    if threads > 1:
        with jit.threads(threads):
            _evaluate_parallel(*args)
    else:
        _evaluate(*args)
    if plan.early_exit:
        stopped = stop_at < t1
        collided = stopped & any_collide
        reached = stopped & ~any_collide
        first = np.where(collided, stop_at, t1)
    else:
        collided = any_collide
        reached = any_goal & ~any_collide
        first = np.full(k, t1, np.int64)
    if n_a == len(plan.codes):
        return total, acc, collided, reached, first
    parts = np.zeros((len(plan.codes), k), F32)
    parts[active] = acc
    return total, parts, collided, reached, first


def warm_up(threads: int = 1) -> None:
    """Compile the pass (and its parallel variant when ``threads`` > 1) at a small size: every
    critic kind, a track and a route, so no control cycle compiles."""
    codes = np.arange(GOAL_DISTANCE, PATH_ANGLE + 1, dtype=np.int64)
    n = len(codes)
    params = np.zeros((n, 4), F32)
    params[codes == DYNAMIC_OBSTACLE, :3] = 0.5, 2000.0, 11
    params[codes == PATH_ALIGN, 0] = 1
    params[codes == PATH_ANGLE, 0] = 1
    plan = CostPlan(codes, np.ones(n, F32), np.ones(n, F32), params, np.ones(2, F32), F32(0.01),
                    np.zeros(16, F32), np.array([2, 4, 10, 1, 2], F32), np.zeros((1, 2), F32),
                    np.zeros((1, 3, 2), F32), np.ones((1, 3), F32), F32(0.1), F32(1.0),
                    np.zeros((1, 2), F32), np.ones((1, 2), F32), np.ones(1, F32), np.zeros(1, F32), True)
    states = np.zeros((3, 3, 2), F32)
    evaluate(plan, states)
    if threads > 1:
        evaluate(plan, states, threads)
