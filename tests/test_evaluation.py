
import numpy as np
import pytest

from cfu.evaluation.common import ResultStore, rollout_collides
from cfu.evaluation.report import aggregate, write_report, write_tables
from cfu.evaluation.sampler_metrics import _reaches, uniformity_metrics
from cfu.perception import LocalMapSpec, build_local_map
from cfu.supervision.config import Discretisation, SupervisionConfig

DISC = Discretisation.for_config(SupervisionConfig(steps=2))


def _cells(n, level):
    """``n`` distinct cells inside the discretisation volume (radius 12 cells for two steps)."""
    return np.array([[i - 5, 3 * level - 3, 0] for i in range(n)])


def test_uniform_samples_on_safe_cells_score_zero_kl_and_full_entropy():
    domain = [np.zeros((1, 3), int), _cells(10, 1), _cells(10, 2)]
    safe = [domain[0], domain[1][:5], domain[2][:5]]
    rng = np.random.default_rng(0)
    k = 50_000
    poses = np.zeros((k, 3, 3), np.float32)
    for t in (1, 2):
        c = safe[t][rng.integers(0, 5, k)]
        poses[:, t] = DISC.centre(c)
    m = uniformity_metrics(poses, np.zeros((k, 2), bool), safe, domain, DISC)
    assert m["kl"] == pytest.approx(0.0, abs=1e-3)
    assert m["entropy_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert m["collision_free"] == 1.0
    # All mass on unsafe domain cells: KL ~ log(1 / epsilon) - log(5 / 10 ...).
    for t in (1, 2):
        poses[:, t] = DISC.centre(domain[t][5 + rng.integers(0, 5, k)])
    bad = uniformity_metrics(poses, np.ones((k, 2), bool), safe, domain, DISC)
    assert bad["kl"] > 15 and bad["collision_free"] == 0.0 and bad["entropy_ratio"] == 0.0


def test_collision_and_goal_checks():
    occ = np.zeros((121, 121), bool)
    occ[:, 75:78] = True  # a wall at x ~ 0.8 m
    lm = build_local_map(occ, LocalMapSpec())
    poses = np.zeros((2, 3, 3), np.float32)
    poses[0, :, 0] = [0.0, 0.5, 1.0]  # crosses the wall
    poses[1, :, 1] = [0.0, 0.5, 1.0]  # sideways, free
    coll = rollout_collides(lm, poses)
    assert coll[0].any() and not coll[1].any()
    ok = _reaches(poses, coll, np.array([0.0, 0.9]), 0.15)
    assert list(ok) == [False, True]
    ok = _reaches(poses, coll, np.array([0.45, 0.0]), 0.15)
    assert list(ok) == [True, False]  # reached before the collision


def test_result_store_resumes_and_tables(tmp_path):
    store = ResultStore(tmp_path / "uniformity" / "rows.jsonl")
    for s, kl in (("cfu", 1.0), ("mppi", 9.0)):
        store.add({"key": f"a|nominal|{s}", "scene": "a", "config": "nominal", "sampler": s, "kl": kl, "kl_per_level": [kl, kl], "collision_free": 0.5, "entropy_ratio": 0.9})
    with open(tmp_path / "uniformity" / "rows.jsonl", "a") as f:
        f.write('{"key": "torn')  # an interrupted write
    again = ResultStore(tmp_path / "uniformity" / "rows.jsonl")
    assert "a|nominal|cfu" in again and len(again.rows) == 2
    table = write_tables(tmp_path, "uniformity", {"mode": "quick"})
    assert table["nominal"]["cfu"]["kl"] == 1.0 and table["nominal"]["mppi"]["collision_free_pct"] == 50.0
    md = (tmp_path / "uniformity" / "table.md").read_text()
    assert "| CFU | 1.00 |" in md and "4.72" in md
    write_report(tmp_path, tmp_path / "RESULTS.md")
    assert "Table I" in (tmp_path / "RESULTS.md").read_text()
    assert aggregate(tmp_path, "uniformity") == table
