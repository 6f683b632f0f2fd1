import json
import math

import numpy as np
import pytest

from cfu.evaluation.common import ResultStore, SamplerSet, rollout_collides
from cfu.evaluation.report import aggregate, model_vs_targets, write_report, write_tables
from cfu.evaluation.sampler_metrics import SamplerEvalConfig, _reaches, evaluate_scene, uniformity_metrics
from cfu.perception import LocalMapSpec, build_local_map
from cfu.supervision.config import Discretisation, SupervisionConfig
from cfu.supervision.pipeline import supervise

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


def test_a_level_without_safe_cells_stays_aligned_as_nan():
    domain = [np.zeros((1, 3), int), _cells(10, 1), _cells(10, 2)]
    safe = [domain[0], np.zeros((0, 3), int), domain[2][:5]]
    poses = np.zeros((100, 3, 3), np.float32)
    poses[:, 2] = DISC.centre(domain[2][:5])[np.arange(100) % 5]
    m = uniformity_metrics(poses, np.zeros((100, 2), bool), safe, domain, DISC)
    assert len(m["kl_per_level"]) == 2 and math.isnan(m["kl_per_level"][0])
    assert m["kl_per_level"][1] == pytest.approx(0.0, abs=1e-6) and m["kl"] == pytest.approx(0.0, abs=1e-6)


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


def test_targets_sampler_is_more_uniform_than_mppi_on_a_small_scene():
    """The scene's own supervision, followed with the exact dynamics, beats Gaussian noise."""
    pytest.importorskip("ortools", reason="supervision: the train extra (not in the robot install)")
    config = SupervisionConfig(steps=3)
    occ = np.zeros((121, 121), bool)
    occ[40:55, 72:80] = True  # a block ahead on the left
    occ[75:90, 66:74] = True  # and one on the right
    lm = build_local_map(occ, LocalMapSpec())
    sup = supervise(config, lm.sdf, lm.geometry)
    sampler_set = SamplerSet(config, None)
    samplers = {**sampler_set.build(("mppi",)), **sampler_set.for_scene(("targets",), sup.table, lm)}
    rows = evaluate_scene(lm, sup, "toy", "toy", samplers, SamplerEvalConfig(samples=5000), seed=0, single_frame=False)
    by = {r["sampler"]: r for r in rows}
    assert set(by) == {"mppi", "targets"}
    assert len(by["targets"]["kl_per_level"]) == 3
    assert by["targets"]["kl"] < by["mppi"]["kl"] - 0.5
    assert by["targets"]["entropy_ratio"] > by["mppi"]["entropy_ratio"]
    # A sampler's numbers do not depend on the samplers run beside it, nor on their order.
    alone = evaluate_scene(lm, sup, "toy", "toy", {"targets": samplers["targets"]}, SamplerEvalConfig(samples=5000), seed=0, single_frame=False)
    assert alone[0]["kl"] == by["targets"]["kl"] and alone[0]["entropy_ratio"] == by["targets"]["entropy_ratio"]


def test_scene_samplers_supervise_the_scene_again_with_their_changes(monkeypatch):
    """targets-max / -states / -ref are the scene's supervision with the flow and the edge checks
    changed as named; targets reuses the table it is given."""
    pytest.importorskip("ortools", reason="supervision: the train extra (not in the robot install)")
    import cfu.supervision.pipeline as pipeline

    seen = []
    real = pipeline.supervise

    def spy(cfg, sdf, geometry):
        seen.append((cfg.flow, cfg.check_edges))
        return real(cfg, sdf, geometry)

    monkeypatch.setattr(pipeline, "supervise", spy)
    config = SupervisionConfig(steps=2)
    occ = np.zeros((121, 121), bool)
    occ[50:70, 70:76] = True
    lm = build_local_map(occ, LocalMapSpec())
    sup = real(config, lm.sdf, lm.geometry)
    out = SamplerSet(config, None).for_scene(("targets", "targets-max", "targets-states", "targets-ref"), sup.table, lm)
    assert list(out) == ["targets", "targets-max", "targets-states", "targets-ref"]
    assert out["targets"].policy.table is sup.table
    assert seen == [("max", True), ("spread", False), ("max", False)]


def _uniformity_row(scene, sampler, kl_levels, cf_levels, group=("polygon", "reference")):
    return {"key": f"{group[0]}/{group[1]}/{scene}|nominal|{sampler}", "scene": scene, "config": "nominal", "sampler": sampler, "family": group[0], "lidar": group[1],
            "kl": float(np.mean(kl_levels)), "kl_per_level": kl_levels, "collision_free": cf_levels[-1], "collision_free_per_level": cf_levels,
            "collision_free_strict": cf_levels[-1] - 0.1, "collision_free_strict_per_level": [v - 0.1 for v in cf_levels],
            "entropy_ratio": 0.9, "entropy_per_level": [0.9] * len(kl_levels)}


def test_result_store_resumes_and_tables(tmp_path):
    store = ResultStore(tmp_path / "uniformity" / "rows.jsonl")
    for s, kl in (("cfu", 1.0), ("mppi", 9.0)):
        store.add(_uniformity_row("a", s, [kl, kl], [0.7, 0.5]))
    with open(tmp_path / "uniformity" / "rows.jsonl", "a") as f:
        f.write('{"key": "torn')  # an interrupted write
    again = ResultStore(tmp_path / "uniformity" / "rows.jsonl")
    assert "polygon/reference/a|nominal|cfu" in again and len(again.rows) == 2
    assert again.done("polygon/reference/a|nominal|cfu", {"sampler": "cfu"}) and not again.done("polygon/reference/a|nominal|cfu", {"samples": 7})
    table = write_tables(tmp_path, "uniformity", {"mode": "quick"})
    entry = table["polygon/reference"]["nominal"]["samplers"]
    assert entry["cfu"]["kl"] == 1.0 and entry["mppi"]["collision_free_pct"] == 50.0
    assert entry["mppi"]["collision_free_strict_pct"] == pytest.approx(40.0)
    assert entry["cfu"]["per_level"]["collision_free_pct"] == [70.0, 50.0]
    md = (tmp_path / "uniformity" / "table.md").read_text()
    assert "| CFU | 1.00 |" in md and "4.72" in md and "strict" in md
    write_report(tmp_path, tmp_path / "RESULTS.md")
    assert "Table I" in (tmp_path / "RESULTS.md").read_text()
    assert json.loads(json.dumps(aggregate(tmp_path, "uniformity"))) == json.loads(json.dumps(table))
    # Only the run's own rows make its table.
    assert aggregate(tmp_path, "uniformity", ["polygon/reference/a|nominal|mppi"])["polygon/reference"]["nominal"]["samplers"].keys() == {"mppi"}


def test_model_vs_targets_per_level_acceptance(tmp_path):
    store = ResultStore(tmp_path / "uniformity" / "rows.jsonl")
    for scene in ("a", "b"):
        store.add(_uniformity_row(scene, "targets", [1.0, 2.0, 3.0], [0.9, 0.8, 0.7]))
        store.add(_uniformity_row(scene, "cfu", [1.2, 2.2, 3.5], [0.88, 0.75, 0.6]))  # level 3: KL +0.5, CF -10 points
    table = write_tables(tmp_path, "uniformity", {})
    cmp = table["polygon/reference"]["nominal"]["model_vs_targets"]
    assert [lv["within"] for lv in cmp["levels"]] == [True, True, False]
    assert cmp["levels"][2]["kl_diff"] == pytest.approx(0.5) and cmp["levels"][2]["cf_diff_pts"] == pytest.approx(-10.0)
    assert cmp["within_at_every_level"] is False
    assert "CFU is not within the acceptance of its targets at every level" in (tmp_path / "uniformity" / "table.md").read_text()
    assert (tmp_path / "uniformity" / "model_vs_targets.csv").read_text().count("\n") == 4
    assert model_vs_targets({"cfu": {}}) is None


def test_real_barn_grids_held_out_of_training(tmp_path):
    from cfu.dataset import split_of
    from cfu.errors import EvaluationError
    from cfu.evaluation.common import EVAL_SEED, ModelInfo, barn_grid_indices

    for i in range(20):
        np.save(tmp_path / f"grid_{i}.npy", np.zeros((30, 30), np.int64))
    trained = ModelInfo("m", "d", ({"barn_dir": "/data/barn", "n_envs": 10, "seed": 0},))
    held_out = barn_grid_indices(str(tmp_path), trained)
    assert held_out == [i for i in range(20) if i >= 10 or split_of(i, 10, 0) == "test"]
    assert not set(held_out) & {i for i in range(10) if split_of(i, 10, 0) != "test"}
    assert barn_grid_indices(str(tmp_path), ModelInfo("m", "d", ({"barn_dir": None, "seed": 0},))) == list(range(20))  # generated maps only
    with pytest.raises(EvaluationError, match="seed 1000"):
        ModelInfo("m", "d", ({"barn_dir": None, "seed": EVAL_SEED},)).check_eval_seed()


def test_real_barn_scenes_are_their_own_family(barn_dir):
    from cfu.evaluation.navigation_eval import NavEvalConfig, plan_navigation

    plan = plan_navigation(NavEvalConfig(families=("barn",), barn_dir=str(barn_dir / "grid_files_derived"), envs=2))
    assert {t.suite for t in plan.tasks} <= {"barn-real"} and len(plan.tasks) + len(plan.rejected) == 2
    assert all(t.map_id.startswith("barn_real_") for t in plan.tasks)
