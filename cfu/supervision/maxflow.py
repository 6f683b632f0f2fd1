"""Max flow per transition with the reference's integer capacities, through OR-Tools.

With ``n_t = |L[t]|`` and ``n_t1 = |L[t+1]|``: source -> u capacity ``n_t1``, u -> v capacity
``n_t1``, v -> sink capacity ``n_t``. A total flow of ``n_t * n_t1`` saturates both sides, i.e.
a walk that is uniform over ``L[t]`` and follows ``p(v | u) = f_uv / sum_v f_uv`` is uniform
over ``L[t+1]``; ``flow_ratio = flow / (n_t * n_t1)`` measures how close each transition comes.
"""

from __future__ import annotations

import numpy as np

__all__ = ["transition_max_flow"]


def transition_max_flow(n_src: int, n_dst: int, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Solve one transition; returns ``(flow per arc (int64), total flow, flow_ratio)``."""
    from ortools.graph.python import max_flow

    if n_src == 0 or n_dst == 0 or len(src) == 0:
        return np.zeros(len(src), dtype=np.int64), 0, 0.0
    source, sink = 0, n_src + n_dst + 1
    u = np.arange(n_src, dtype=np.int64) + 1
    v = np.arange(n_dst, dtype=np.int64) + 1 + n_src
    tails = np.concatenate([np.zeros(n_src, np.int64), src.astype(np.int64) + 1, v])
    heads = np.concatenate([u, dst.astype(np.int64) + 1 + n_src, np.full(n_dst, sink, np.int64)])
    caps = np.concatenate(
        [np.full(n_src, n_dst, np.int64), np.full(len(src), n_dst, np.int64), np.full(n_dst, n_src, np.int64)]
    )
    solver = max_flow.SimpleMaxFlow()
    arc_ids = solver.add_arcs_with_capacity(tails, heads, caps)
    status = solver.solve(source, sink)
    if status != solver.OPTIMAL:
        raise RuntimeError(f"max flow failed with status {status}")
    flows = solver.flows(arc_ids[n_src : n_src + len(src)])
    total = int(solver.optimal_flow())
    return np.asarray(flows, dtype=np.int64), total, total / float(n_src * n_dst)
