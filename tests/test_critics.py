"""Critics as parts: the default list is the paper's cost, exactly; critics are configured from YAML."""

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest

from cfu.configuration import ConfigError, from_mapping
from cfu.controllers import ControllerConfig, make_controller
from cfu.costs import CostConfig, FootprintTable, TrajectoryCost
from cfu.critics import CRITICS, CriticBase, CriticConfig, CriticScore, build_critic, register_critic
from cfu.envs import BarnSettings, generate_barn_env
from cfu.perception import LidarSpec, LocalMapSpec, build_local_map, local_map_from_scan, simulate_scan
from cfu.samplers import SampleRequest, cuniform_sampler
from cfu.supervision.config import SupervisionConfig

F32 = np.float32
DATA = Path(__file__).parent / "fixtures"


def _legacy_cost(states, d2_goal_tol, occ, w_dist=1.0, w_obs=100.0, threshold=0.35, penalty=2000.0, w_term=5.0):
    """The paper's cost as one function (the implementation before critics), the oracle."""
    d2 = d2_goal_tol[0]
    collide = occ > threshold
    collide[:, 0] = False
    at_goal = d2 <= d2_goal_tol[1] ** 2
    step_cost = F32(w_dist) * d2 + np.where(collide, F32(penalty), F32(w_obs) * occ)
    k, t1 = d2.shape
    stop = collide | at_goal
    has_stop = stop.any(axis=1)
    first_stop = np.where(has_stop, stop.argmax(axis=1), t1)
    active = np.arange(t1)[None, :] <= first_stop[:, None]
    total = np.where(active, step_cost, F32(0.0)).sum(axis=1, dtype=F32)
    collided = (collide & active).any(axis=1)
    first = np.where(collided, first_stop, t1)
    rows = np.flatnonzero(collided)
    d_hit = d2[rows, first[rows]]
    total[rows] += F32(w_dist) * d_hit * (t1 - 1 - first[rows]).astype(F32) + F32(w_term) * d_hit
    total += np.where(~has_stop, F32(w_term) * d2[:, -1], F32(0.0))
    return total


def _scene():
    env = generate_barn_env(np.random.default_rng(4), BarnSettings(0.2, 3))
    scan = simulate_scan(env.grid, np.array([2.0, 0.2, 0.1]), LidarSpec(n_beams=720, max_range_m=4.0))
    return local_map_from_scan(scan.ranges_m, scan.angles_rad)


def test_default_critics_are_the_papers_cost():
    lm = _scene()
    cfg = ControllerConfig(budget=1024, horizon_s=2.0)
    goal = np.array([1.2, 0.1], F32)
    ctrl = make_controller("mppi", replace(cfg, prefetch_noise=False, sigma=(0.5, 0.3)), seed=1)
    samples = ctrl.perturb.sample(SampleRequest(1.0, cfg.dt_s, cfg.steps, lm, np.zeros((cfg.steps, 2), F32)), 1024, np.random.default_rng(2))
    table = FootprintTable(lm.costmap, lm.geometry, cfg.cost.footprint)
    terms = TrajectoryCost(cfg.cost, table, goal)(samples.states)
    d2 = (samples.states[..., 0] - goal[0]) ** 2 + (samples.states[..., 1] - goal[1]) ** 2
    legacy = _legacy_cost(samples.states, (d2, cfg.cost.goal_tolerance_m), table.occupancy(samples.states))
    assert terms.collided.any() and terms.reached.any() and (~terms.collided & ~terms.reached).any()  # every kind
    np.testing.assert_allclose(terms.total, legacy, rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(sum(terms.parts.values()), terms.total, rtol=1e-6)
    assert set(terms.parts) == {"goal_distance", "obstacle", "terminal"}


def test_default_configuration_gives_the_recorded_cycle_outputs():
    """Commands of 5 warm-started cycles per controller, recorded before critics became parts
    (tests/fixtures/make_controller_regression.py): the refactor changed no number. Re-recorded
    when the normals moved to cfu.kernels.noise (a new stream for the same seed)."""
    recorded = json.loads((DATA / "controller_regression.json").read_text())
    lm = _scene()
    sup = SupervisionConfig()
    for name, rows in recorded.items():
        cfg = ControllerConfig(budget=1024, horizon_s=2.0, dt_s=0.1, prefetch_noise=False)
        c = make_controller(name, cfg, {"c-uniform": cuniform_sampler(cfg.vehicle, sup)}, seed=7)
        speed = 0.8
        for want in rows:
            r = c.command(speed, np.array([3.0, 0.6], F32), lm)
            np.testing.assert_allclose([r.accel_mps2, r.steer_rad, r.min_cost], want, rtol=1e-5, atol=1e-6, err_msg=name)
            speed = float(np.clip(speed + r.accel_mps2 * 0.1, 0.5, 2.5))


def test_critics_are_configured_by_name_weight_power_and_enabled():
    cost = from_mapping(CostConfig, {"critics": [
        {"name": "goal_distance", "weight": 2.0, "power": 0.5},
        {"name": "obstacle", "params": {"threshold": 0.5}},
        {"name": "terminal", "enabled": False},
    ]})
    assert [c.name for c in cost.critics] == ["goal_distance", "obstacle", "terminal"]
    with pytest.raises(ConfigError, match=r"critics\[0\]\.name: unknown critic 'speed'"):
        from_mapping(CostConfig, {"critics": [{"name": "speed"}]})
    with pytest.raises(ConfigError, match=r"critics\[0\]\.params\.treshold: unknown key"):
        from_mapping(CostConfig, {"critics": [{"name": "obstacle", "params": {"treshold": 0.5}}]})
    lm = build_local_map(np.zeros((121, 121), bool), LocalMapSpec())
    table = FootprintTable(lm.costmap, lm.geometry, cost.footprint)
    xs = np.linspace(0.0, 1.0, 6, dtype=F32)
    states = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs), np.ones_like(xs)], -1)[None]
    terms = TrajectoryCost(cost, table, np.array([3.0, 0.0], F32))(states)
    d = 3.0 - xs
    np.testing.assert_allclose(terms.parts["goal_distance"], [2.0 * np.sum(d**1.0)], rtol=1e-5)  # weight * (d^2)^0.5
    assert "terminal" not in terms.parts  # disabled: not scored at all


def test_a_user_critic_plugs_in_and_the_breakdown_names_it():
    @register_critic
    class StayLeft(CriticBase):
        """Prefer the left half of the local map (a test critic)."""

        name = "test_stay_left"

        @dataclass(frozen=True)
        class Params:
            margin_m: float = field(default=0.0, metadata={"range": (0.0, None)})

        def score(self, states, context):
            return CriticScore(per_state=np.maximum(self.params.margin_m - states[..., 1], 0.0).astype(F32))

    try:
        critics = (*CostConfig().critics, CriticConfig("test_stay_left", weight=50.0, params={"margin_m": 0.5}))
        cfg = replace(ControllerConfig(budget=256), cost=replace(CostConfig(), critics=critics))
        ctrl = make_controller("mppi", cfg, seed=0)
        lm = build_local_map(np.zeros((121, 121), bool), LocalMapSpec())
        res = ctrl.command(1.0, np.array([3.0, 0.0], F32), lm)
        assert set(res.critics["chosen"]) == {"goal_distance", "obstacle", "terminal", "test_stay_left"}
        assert res.critics["batch_mean"]["test_stay_left"] > 0
        for _ in range(5):
            res = ctrl.command(1.0, np.array([3.0, 0.0], F32), lm)
        assert res.best_states[-1, 1] > 0.2  # it pulls the plan to the left
    finally:
        CRITICS.pop("test_stay_left")


def test_path_critics_prefer_the_route():
    lm = build_local_map(np.zeros((121, 121), bool), LocalMapSpec())
    path = np.stack([np.linspace(0, 3, 31), np.linspace(0, 3, 31) * 0.5], -1).astype(F32)  # a route to the left
    cost = replace(CostConfig(), critics=(CriticConfig("path_align", weight=10.0), CriticConfig("path_angle", weight=10.0),
                                          CriticConfig("path_follow", weight=10.0)))
    table = FootprintTable(lm.costmap, lm.geometry, cost.footprint)
    tc = TrajectoryCost(cost, table, np.array([3.0, 1.5], F32), path)
    t = np.linspace(0, 2.0, 21, dtype=F32)
    along = np.stack([t * 0.894, t * 0.447, np.full_like(t, np.arctan(0.5)), np.ones_like(t)], -1)
    straight = np.stack([t, np.zeros_like(t), np.zeros_like(t), np.ones_like(t)], -1)
    terms = tc(np.stack([along, straight]))
    for name in ("path_align", "path_angle", "path_follow"):
        assert terms.parts[name][0] < terms.parts[name][1], name
    assert terms.parts["path_align"][0] == pytest.approx(0.0, abs=1e-3)
    # Without a route they do nothing.
    assert TrajectoryCost(cost, table, np.array([3.0, 1.5], F32))(np.stack([along, straight])).total.max() == 0.0
    with pytest.raises(ConfigError):
        build_critic(CriticConfig("path_follow", params={"lookahead_m": -1.0}))


def test_the_path_critics_nearest_points_are_exact_in_the_rollout_layout():
    # The segment loop the path critics use (once per batch, shared by path_align and path_angle)
    # against a brute-force reference over all segments at once: the same distances, arc lengths
    # and route directions on curved routes, for states in the component-major rollout layout.
    from cfu.critics import _nearest_on_path

    rng = np.random.default_rng(4)
    for _ in range(10):
        ang = np.cumsum(rng.normal(0.0, 0.3, 20))
        path = np.cumsum(np.stack([np.cos(ang), np.sin(ang)], 1) * 0.25, 0).astype(np.float32)
        states = np.ascontiguousarray(rng.uniform(-3, 6, (3, 13, 256)).astype(np.float32)).transpose(2, 1, 0)
        d, s, h = _nearest_on_path(states[:, 1:, 0], states[:, 1:, 1], path)
        a, ab = path[:-1].astype(np.float64), np.diff(path, axis=0).astype(np.float64)
        rel = states[:, 1:, None, :2].astype(np.float64) - a
        t = np.clip((rel * ab).sum(-1) / (ab**2).sum(-1), 0.0, 1.0)
        dist = np.sqrt(((rel - t[..., None] * ab) ** 2).sum(-1))
        j = dist.argmin(-1)
        seg_len = np.hypot(*ab.T)
        s_ref = np.concatenate([[0.0], np.cumsum(seg_len)])[j] + np.take_along_axis(t, j[..., None], -1)[..., 0] * seg_len[j]
        np.testing.assert_allclose(d, dist.min(-1), atol=1e-5)
        two = np.sort(dist, -1)[..., :2]
        clear = two[..., 1] - two[..., 0] > 1e-4  # not a tie (a point nearest to a shared vertex)
        assert clear.mean() > 0.5
        np.testing.assert_allclose(h[clear], np.arctan2(ab[j, 1], ab[j, 0])[clear], atol=1e-5)
        np.testing.assert_allclose(s[clear], s_ref[clear], atol=1e-4)


def test_the_path_critics_measure_every_point_step_th_state_with_one_search():
    """``point_step`` (Nav2's trajectory_point_step): the route critics score states 1, 1 + step,
    ... with the mean over those, the same as scoring a rollout made of them; two critics with
    the same step share one nearest-point search per batch."""
    import cfu.critics as critics_module

    lm = build_local_map(np.zeros((121, 121), bool), LocalMapSpec())
    path = np.stack([np.linspace(0, 3, 31), np.linspace(0, 3, 31) * 0.5], -1).astype(F32)
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2.0, 21, dtype=F32)
    states = np.stack([t * 0.9 + rng.normal(0, 0.1, (64, 21)), t * 0.3 + rng.normal(0, 0.2, (64, 21)),
                       rng.normal(0.3, 0.3, (64, 21)), np.ones((64, 21))], -1).astype(F32)

    def parts(step, rollouts, reference=False):
        cost = replace(CostConfig(), critics=(CriticConfig("path_align", params={"point_step": step}),
                                              CriticConfig("path_angle", params={"point_step": step})))
        tc = TrajectoryCost(cost, FootprintTable(lm.costmap, lm.geometry, cost.footprint), np.array([3.0, 1.5], F32), path)
        return (tc.reference if reference else tc)(rollouts).parts

    strided = parts(4, states)
    sub = parts(1, states[:, ::4])  # states 0, 4, ..., 20: the start, then 4, 8, ... (not 1, 5, ...)
    every = parts(1, np.concatenate([states[:, :1], states[:, 1::4]], axis=1))  # 0, 1, 5, 9, 13, 17
    for name in ("path_align", "path_angle"):
        np.testing.assert_allclose(strided[name], every[name], rtol=1e-5, atol=1e-6)
        assert not np.allclose(strided[name], sub[name])
    # A rollout 0.5 m beside a straight route: the mean distance is 0.5 whatever the step.
    line = np.stack([np.linspace(0, 3, 31), np.zeros(31)], -1).astype(F32)
    beside = np.stack([t, np.full_like(t, 0.5), np.zeros_like(t), np.ones_like(t)], -1)[None]
    for step in (1, 4, 7):
        cost = replace(CostConfig(), critics=(CriticConfig("path_align", params={"point_step": step}),))
        tc = TrajectoryCost(cost, FootprintTable(lm.costmap, lm.geometry, cost.footprint), np.array([3.0, 0.0], F32), line)
        assert tc(beside).parts["path_align"][0] == pytest.approx(0.5, abs=1e-4)
    calls = []
    original = critics_module._nearest_on_path
    try:
        critics_module._nearest_on_path = lambda *a: calls.append(1) or original(*a)
        parts(4, states, reference=True)  # the numpy path (the compiled pass has its own search)
    finally:
        critics_module._nearest_on_path = original
    assert len(calls) == 1
