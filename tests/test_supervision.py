import pytest

pytest.importorskip("ortools", reason="the train extra (not in the robot install)")

import itertools
import math
from pathlib import Path

import numpy as np

from cfu.dynamics import wrap_angle
from cfu.maps import GridGeometry, bilinear, signed_distance
from cfu.supervision.collision import SdfChecker
from cfu.supervision.config import Discretisation, SupervisionConfig
from cfu.supervision.graph import build_arcs, prune
from cfu.supervision.levelsets import compute_level_sets
from cfu.supervision.maxflow import transition_max_flow
from cfu.supervision.pipeline import SupervisionRejected, open_space_table, supervise

GEOM = GridGeometry.centred(121, 0.05)
SMALL = SupervisionConfig(steps=4)  # the training settings, four levels: fast enough for every test


def _cluttered_occupancy(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    occ = np.zeros((121, 121), bool)
    rr, cc = np.mgrid[0:121, 0:121]
    for _ in range(14):
        r, c = rng.integers(0, 121, 2)
        if np.hypot(r - 60, c - 60) < 10:  # keep the robot's own cell clear
            continue
        occ |= np.hypot(rr - r, cc - c) <= rng.uniform(2, 5)
    return occ


@pytest.fixture(scope="module")
def cluttered():
    occ = _cluttered_occupancy()
    return occ, signed_distance(occ, 0.05)


def _cell_sets(cells):
    return [set(map(tuple, c.tolist())) for c in cells]


def test_open_space_counts_match_the_reference_order_of_magnitude():
    sup = supervise(SupervisionConfig())
    ref = [1, 25, 233, 1292, 5153, 12439, 23993]  # docs/method.md section 3
    assert sup.counts[:3] == ref[:3]
    for got, want in zip(sup.counts[3:], ref[3:]):
        assert abs(got - want) / want < 0.03
    assert min(sup.flow_ratio) > 0.9


def test_empty_map_safe_level_sets_equal_open_space():
    free = signed_distance(np.zeros((121, 121), bool), 0.05)
    a = supervise(SMALL)
    b = supervise(SMALL, free, GEOM)
    assert _cell_sets(a.cells) == _cell_sets(b.cells)
    np.testing.assert_allclose(a.table.probs, b.table.probs)
    assert a.flow_ratio == pytest.approx(b.flow_ratio)


def test_safe_cells_are_a_subset_of_open_space_and_never_collide(cluttered):
    occ, sdf = cluttered
    safe = supervise(SMALL, sdf, GEOM)
    free = supervise(SMALL)
    union_safe = set().union(*_cell_sets(safe.cells))
    union_free = set().union(*_cell_sets(free.cells))
    assert union_safe < union_free
    disc = Discretisation.for_config(SMALL)
    for cells in safe.cells:
        centres = disc.centre(cells)
        assert (bilinear(sdf, GEOM, centres[:, :2]) > SMALL.inflation_m).all()


def test_every_collision_free_trajectory_state_lies_in_a_level_no_later_than_its_step(cluttered):
    _, sdf = cluttered
    config = SupervisionConfig(steps=3, reps_per_cell=10**6, rep_subdivisions=64)
    levels = compute_level_sets(config, sdf, GEOM)
    disc = levels.disc
    level_of = {c: t for t, cells in enumerate(_cell_sets(levels.cells)) for c in cells}
    dth = config.heading_increments_rad
    # All 31^3 action sequences, propagated with the same step checks the level sets use.
    seqs = np.array(list(itertools.product(range(config.n_actions), repeat=3)))
    checker = SdfChecker(sdf, GEOM, 0.0, config.segment_points, True)
    state = np.zeros((len(seqs), 3), np.float32)
    d = checker.at(state[:, :2])
    alive = np.ones(len(seqs), bool)
    checked = 0
    for t in range(3):
        th = wrap_angle(state[:, 2] + dth[seqs[:, t]].astype(np.float32))
        nxt = np.c_[state[:, 0] + config.step_m * np.cos(th), state[:, 1] + config.step_m * np.sin(th), th].astype(np.float32)
        hit, d = checker.steps_collide(state[:, :2], d, nxt[:, :2])
        alive &= ~hit
        state = nxt
        cells = disc.index(state[alive])
        centre_ok = bilinear(sdf, GEOM, disc.centre(cells)[:, :2]) > 0
        for cell, ok in zip(map(tuple, cells.tolist()), centre_ok):
            if ok:
                assert level_of.get(cell, 99) <= t + 1, (t, cell)
                checked += 1
    assert checked > 10_000


def test_default_representative_bound_against_the_exact_six_step_level_sets():
    """tests/fixtures/open_space_exact.npz holds the exact open-space level sets of the training
    settings: all 31^t sequences propagated (scripts/exact_level_sets.py; 887 M states at level
    6). The default thinning (16 representatives per cell) keeps, per level, measured: 100 % up to
    L3, 98.86 % of L4, 98.13 % of L5, 97.40 % of L6; the few extra cells are cells it reaches one
    level late (their exact level lost a representative)."""
    from cfu.supervision.config import Discretisation

    exact = np.load(Path(__file__).parent / "fixtures" / "open_space_exact.npz")
    config = SupervisionConfig()
    default = compute_level_sets(config)
    disc = Discretisation.for_config(config)
    measured = [1.0, 1.0, 1.0, 1.0, 0.9886, 0.9813, 0.9740]
    for t, want in enumerate(measured):
        e, _ = disc.flat(exact[f"L{t}"].astype(np.int64))
        d, _ = disc.flat(default.cells[t])
        kept = np.isin(e, d).mean()
        assert kept >= want - 0.0005, (t, kept)
        assert (~np.isin(d, e)).sum() <= 0.01 * len(e), t


def test_pruning_equals_reachability_both_ways(cluttered):
    _, sdf = cluttered
    levels = compute_level_sets(SMALL, sdf, GEOM)
    checker = SdfChecker(sdf, GEOM, 0.0, SMALL.segment_points, True)
    arcs = build_arcs(levels, checker)
    alive, live = prune(levels, arcs)
    steps = SMALL.steps
    # Independent check: can a cell reach the last level, and be reached from the start?
    reach_end = [None] * (steps + 1)
    reach_end[steps] = np.ones(len(levels.cells[steps]), bool)
    for t in range(steps - 1, -1, -1):
        r = np.zeros(len(levels.cells[t]), bool)
        for u, v in zip(arcs[t].src, arcs[t].dst):
            r[u] |= reach_end[t + 1][v]
        reach_end[t] = r
    reach_start = [np.zeros(len(c), bool) for c in levels.cells]
    reach_start[0][:] = reach_end[0]
    for t in range(steps):
        for u, v in zip(arcs[t].src, arcs[t].dst):
            if reach_start[t][u] and reach_end[t + 1][v]:
                reach_start[t + 1][v] = True
    for t in range(steps + 1):
        np.testing.assert_array_equal(alive[t], reach_start[t] & reach_end[t])
    pruned = sum(int((~a).sum()) for a in alive)
    assert pruned > 0  # the scene does prune something, so the test means something
    for t, a in enumerate(live):
        assert alive[t][a.src].all() and alive[t + 1][a.dst].all()


def test_probability_rows_sum_to_one_and_have_cell_rows(cluttered):
    _, sdf = cluttered
    sup = supervise(SMALL, sdf, GEOM)
    np.testing.assert_allclose(sup.table.probs.sum(axis=1), 1.0, atol=1e-5)
    rows = sup.table.rows()
    assert rows.shape[1] == 3 + SMALL.n_actions
    assert (sup.table.level < SMALL.steps).all()


def test_walk_proportional_to_flow_is_uniform_where_flow_ratio_is_one():
    sup = supervise(SupervisionConfig(steps=4), keep_graph=True)
    rng = np.random.default_rng(0)
    exact = [t for t, r in enumerate(sup.flow_ratio) if r == 1.0]
    assert exact, "open space has exact transitions"
    for t in exact:
        a, f = sup.arcs[t], sup.flows[t].astype(np.float64)
        n_t, n_t1 = len(sup.cells[t]), len(sup.cells[t + 1])
        order = np.argsort(a.src, kind="stable")
        src, dst, w = a.src[order], a.dst[order], f[order]
        starts = np.searchsorted(src, np.arange(n_t))
        ends = np.searchsorted(src, np.arange(n_t), side="right")
        n_walk = 400 * n_t1
        u = rng.integers(0, n_t, n_walk)  # uniform over L[t]
        counts = np.zeros(n_t1)
        for node in range(n_t):
            k = int((u == node).sum())
            sl = slice(starts[node], ends[node])
            if k:
                counts += np.bincount(rng.choice(dst[sl], size=k, p=w[sl] / w[sl].sum()), minlength=n_t1)
        p = counts / counts.sum()
        entropy = -(p[p > 0] * np.log(p[p > 0])).sum()
        assert entropy / math.log(n_t1) >= 0.99, t


def test_max_flow_matches_scipy_on_random_bipartite_graphs():
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import maximum_flow

    rng = np.random.default_rng(4)
    for _ in range(5):
        n_s, n_d = rng.integers(3, 30, 2)
        arcs = {(int(u), int(v)) for u, v in zip(rng.integers(0, n_s, 3 * n_s), rng.integers(0, n_d, 3 * n_s))}
        src = np.array([u for u, _ in arcs])
        dst = np.array([v for _, v in arcs])
        flows, total, ratio = transition_max_flow(n_s, n_d, src, dst)
        n = n_s + n_d + 2
        cap = np.zeros((n, n), np.int32)
        cap[0, 1 : 1 + n_s] = n_d
        cap[1 + src, 1 + n_s + dst] = n_d
        cap[1 + n_s : 1 + n_s + n_d, n - 1] = n_s
        assert total == maximum_flow(csr_matrix(cap), 0, n - 1).flow_value
        assert ratio == pytest.approx(total / (n_s * n_d))
        assert (flows >= 0).all() and (flows <= n_d).all()


def test_rejects_a_scene_with_no_safe_future():
    occ = np.zeros((121, 121), bool)
    occ[:, 66:] = True  # a wall 0.3 m ahead, all around the front
    rr, cc = np.mgrid[0:121, 0:121]
    occ |= np.hypot(rr - 60, cc - 60) > 8
    with pytest.raises(SupervisionRejected, match="level"):
        supervise(SMALL, signed_distance(occ, 0.05), GEOM)
    occ2 = np.zeros((121, 121), bool)
    occ2[58:63, 58:63] = True
    with pytest.raises(SupervisionRejected, match="start"):
        supervise(SMALL, signed_distance(occ2, 0.05), GEOM)


def test_policy_table_lookup_is_heading_aware_and_level_restricted(tmp_path):
    table = open_space_table(SMALL, tmp_path)
    assert (tmp_path / f"cuniform_{SMALL.dynamics_key()}.npz").exists()
    again = open_space_table(SMALL, tmp_path)
    np.testing.assert_array_equal(again.probs, table.probs)
    states = table.states
    np.testing.assert_array_equal(table.lookup(states), np.arange(len(table)))
    # Headings +pi and -pi are the same cell.
    st = states[np.abs(np.abs(states[:, 2]) - math.pi) < 1e-4]
    if len(st):
        flipped = st.copy()
        flipped[:, 2] = -flipped[:, 2]
        np.testing.assert_array_equal(table.lookup(flipped), table.lookup(st))
    rows = table.lookup(states, level=1)
    assert ((rows >= 0) == (table.level == 1)).all()
    assert (table.lookup(np.array([[50.0, 0.0, 0.0]])) == -1).all()
    idx, found = table.sample(states[:5], np.full(5, 0.999))
    assert found.all() and (idx < SMALL.n_actions).all()


def _adversarial_occupancy(kind: str, rng) -> np.ndarray:
    occ = np.zeros((121, 121), bool)
    if kind == "thin walls":
        for c in rng.integers(10, 110, 6):
            occ[:, c] = True
        occ[rng.integers(10, 110, 4)] = True
    elif kind == "single pixels":
        occ[rng.integers(0, 121, 300), rng.integers(0, 121, 300)] = True
    elif kind == "checkerboard":
        rr, cc = np.mgrid[0:121, 0:121]
        occ = ((rr // 3 + cc // 3) % 2 == 0) & (rng.random((121, 121)) < 0.3)
    elif kind == "corners":
        for _ in range(12):
            r, c = rng.integers(5, 116, 2)
            occ[r : r + 8, c] = True
            occ[r, c : c + 8] = True
    return occ


@pytest.mark.parametrize("kind", ["thin walls", "single pixels", "checkerboard", "corners"])
@pytest.mark.parametrize("inflation", [0.0, 0.07])
def test_the_cheap_segment_test_gives_the_references_answer_on_adversarial_maps(kind, inflation):
    """The one segment-collision test (cfu.supervision.collision.SdfChecker.steps_collide) skips
    lookups its Lipschitz bounds certify; its answers must equal the reference's test (the end
    point and 8 interior points, bilinear SDF <= inflation) on every segment."""
    from cfu.maps import GridGeometry, bilinear, signed_distance
    from cfu.supervision.collision import SdfChecker

    rng = np.random.default_rng(hash(kind) % 2**32)
    occ = _adversarial_occupancy(kind, rng)
    g = GridGeometry.centred(121, 0.05)
    sdf = signed_distance(occ, 0.05)
    checker = SdfChecker(sdf, g, inflation, 8, True)
    p0 = rng.uniform(-2.9, 2.9, (20000, 2)).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, 20000)
    length = rng.uniform(0.05, 0.6, 20000)
    p1 = (p0 + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]).astype(np.float32)
    hit, _ = checker.steps_collide(p0, checker.at(p0), p1)
    frac = (np.arange(1, 10, dtype=np.float32) / 9.0)[None, :, None]  # 8 interior points and the end
    dense = p0[:, None] + (p1 - p0)[:, None] * frac
    expect = (bilinear(sdf, g, dense) <= inflation).any(axis=1)
    assert expect.any() and (~expect).any()
    np.testing.assert_array_equal(hit, expect)
