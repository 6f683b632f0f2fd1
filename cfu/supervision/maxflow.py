"""Max flow per transition with the reference's integer capacities, through OR-Tools.

With ``n_t = |L[t]|`` and ``n_t1 = |L[t+1]|``: source -> u capacity ``n_t1``, u -> v capacity
``n_t1``, v -> sink capacity ``n_t``. A total flow of ``n_t * n_t1`` saturates both sides, i.e.
a walk that is uniform over ``L[t]`` and follows ``p(v | u) = f_uv / sum_v f_uv`` is uniform
over ``L[t+1]``; ``flow_ratio = flow / (n_t * n_t1)`` measures how close each transition comes.

Which maximum flow? Many flows reach the maximum, and the reference takes whichever the solver
returns (:func:`transition_max_flow`): typically a few arcs per state carry everything (3.1
non-zero action bins per state on average in our BARN data set), an arbitrary choice that a
network imitating the policy cannot predict. :func:`transition_spread_flow` returns the
canonical maximally spread one instead: among all maximum flows, the one of minimum convex cost
``sum_uv c(f_uv)``, with ``c`` a piecewise-linear stand-in for ``f^2 / share_u`` (``share_u =
n_t1 / deg(u)``, the fair share of each of u's arcs). Its flow value is the same maximum, so
the level-wise uniformity the max flow guarantees is unchanged; each state's outflow is spread
as evenly as the capacities allow over the arcs that reach distinct safe cells.
"""

from __future__ import annotations

import numpy as np

__all__ = ["transition_max_flow", "transition_spread_flow", "solve_transition", "FLOW_KINDS"]

FLOW_KINDS = ("spread", "max")
SPREAD_UNIT = 16  # cost of one unit of flow per segment step; the miss penalty is below it
MISS_WEIGHT = 6.0


def _network(n_src: int, n_dst: int, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Tails, heads and capacities of source -> L[t] -> L[t+1] -> sink (arcs in that order)."""
    source, sink = 0, n_src + n_dst + 1
    u = np.arange(n_src, dtype=np.int64) + 1
    v = np.arange(n_dst, dtype=np.int64) + 1 + n_src
    tails = np.concatenate([np.zeros(n_src, np.int64), src.astype(np.int64) + 1, v])
    heads = np.concatenate([u, dst.astype(np.int64) + 1 + n_src, np.full(n_dst, sink, np.int64)])
    caps = np.concatenate([np.full(n_src, n_dst, np.int64), np.full(len(src), n_dst, np.int64), np.full(n_dst, n_src, np.int64)])
    return tails, heads, caps, source, sink


def transition_max_flow(n_src: int, n_dst: int, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Solve one transition (any maximum flow, the reference's); returns ``(flow per arc (int64),
    total flow, flow_ratio)``."""
    from ortools.graph.python import max_flow

    if n_src == 0 or n_dst == 0 or len(src) == 0:
        return np.zeros(len(src), dtype=np.int64), 0, 0.0
    tails, heads, caps, source, sink = _network(n_src, n_dst, src, dst)
    solver = max_flow.SimpleMaxFlow()
    arc_ids = solver.add_arcs_with_capacity(tails, heads, caps)
    status = solver.solve(source, sink)
    if status != solver.OPTIMAL:
        raise RuntimeError(f"max flow failed with status {status}")
    flows = solver.flows(arc_ids[n_src : n_src + len(src)])
    total = int(solver.optimal_flow())
    return np.asarray(flows, dtype=np.int64), total, total / float(n_src * n_dst)


def transition_spread_flow(
    n_src: int, n_dst: int, src: np.ndarray, dst: np.ndarray, miss: np.ndarray | None = None,
    segments_per_share: int = 1, segments: int = 3, miss_weight: float | None = None,
) -> tuple[np.ndarray, int, float]:
    """The maximally spread maximum flow of one transition (see the module docstring).

    Each arc ``u -> v`` is split into ``segments`` parallel arcs: the first ``segments - 1`` of
    width ``share_u / segments_per_share`` with unit costs 1, 3, 5, ... (the increments of a
    square), the last taking the rest of the capacity at the next cost. OR-Tools' min-cost
    max-flow then returns a maximum flow of least total cost. Same return as
    :func:`transition_max_flow`.
    """
    from ortools.graph.python import min_cost_flow

    if n_src == 0 or n_dst == 0 or len(src) == 0:
        return np.zeros(len(src), dtype=np.int64), 0, 0.0
    src = src.astype(np.int64)
    dst = dst.astype(np.int64)
    tails, heads, caps, source, sink = _network(n_src, n_dst, src, dst)
    n_arcs = len(src)
    deg = np.bincount(src, minlength=n_src)
    width = np.maximum(1, np.ceil(n_dst / np.maximum(deg[src], 1) / segments_per_share)).astype(np.int64)
    # Ties among equally spread flows go to the arcs whose action, taken from the source's
    # centre, lands closest to the destination's centre (a sampler following the policy from
    # anywhere in the cell then stays on the level sets more often).
    miss_weight = MISS_WEIGHT if miss_weight is None else miss_weight
    penalty = np.zeros(n_arcs, np.int64) if miss is None else np.rint(miss_weight * np.minimum(miss, 2.0)).astype(np.int64)
    seg_tails, seg_heads, seg_caps, seg_costs = [], [], [], []
    left = np.full(n_arcs, n_dst, np.int64)
    for j in range(segments):
        cap = left if j == segments - 1 else np.minimum(width, left)
        seg_tails.append(src + 1)
        seg_heads.append(dst + 1 + n_src)
        seg_caps.append(cap)
        seg_costs.append(np.full(n_arcs, (2 * j + 1) * SPREAD_UNIT, np.int64) + penalty)
        left = left - cap
    t_all = np.concatenate([tails[:n_src], *seg_tails, tails[n_src + n_arcs :]])
    h_all = np.concatenate([heads[:n_src], *seg_heads, heads[n_src + n_arcs :]])
    c_all = np.concatenate([caps[:n_src], *seg_caps, caps[n_src + n_arcs :]])
    k_all = np.concatenate([np.zeros(n_src, np.int64), *seg_costs, np.zeros(n_dst, np.int64)])
    keep = c_all > 0  # a last segment with nothing left
    solver = min_cost_flow.SimpleMinCostFlow()
    ids = solver.add_arcs_with_capacity_and_unit_cost(t_all[keep], h_all[keep], c_all[keep], k_all[keep])
    supplies = np.zeros(sink + 1, np.int64)
    supplies[source], supplies[sink] = n_src * n_dst, -n_src * n_dst
    solver.set_nodes_supplies(np.arange(sink + 1, dtype=np.int64), supplies)
    status = solver.solve_max_flow_with_min_cost()
    if status != solver.OPTIMAL:
        raise RuntimeError(f"min-cost max flow failed with status {status}")
    flow_all = np.zeros(len(t_all), np.int64)
    flow_all[keep] = solver.flows(ids)
    flows = flow_all[n_src : n_src + segments * n_arcs].reshape(segments, n_arcs).sum(axis=0)
    total = int(solver.maximum_flow())
    return flows, total, total / float(n_src * n_dst)


def solve_transition(kind: str, n_src: int, n_dst: int, src: np.ndarray, dst: np.ndarray, miss: np.ndarray | None = None) -> tuple[np.ndarray, int, float]:
    """``kind`` ``"spread"`` (default of this project) or ``"max"`` (any maximum flow, the reference's)."""
    if kind == "spread":
        return transition_spread_flow(n_src, n_dst, src, dst, miss)
    if kind == "max":
        return transition_max_flow(n_src, n_dst, src, dst)
    raise ValueError(f"unknown flow kind {kind!r}; choose from {FLOW_KINDS}")
