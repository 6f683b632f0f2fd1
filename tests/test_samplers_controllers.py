import math
from dataclasses import replace

import numpy as np
import pytest

from cfu.controllers import CONTROLLER_NAMES, ControllerConfig, make_controller, mppi_weights
from cfu.costs import CostConfig, FootprintTable, TrajectoryCost
from cfu.dynamics import BicycleParams, limit_steer_rate
from cfu.kernels import noise
from cfu.maps import GridGeometry, MapTask, OccupancyGrid, footprint_occupancy
from cfu.navigation import EpisodeConfig, run_episode
from cfu.perception import LocalMapSpec, build_local_map
from cfu.samplers import GaussianSampler, NLNSampler, SampleRequest, cuniform_sampler
from cfu.supervision.config import Discretisation, SupervisionConfig
from cfu.supervision.levelsets import open_space_level_sets

SUP = SupervisionConfig()


@pytest.fixture(scope="module")
def cu_sampler(tmp_path_factory):
    pytest.importorskip("ortools", reason="the C-Uniform supervision's max flow: the train extra (not in the robot install)")
    return cuniform_sampler(BicycleParams(), SUP, tmp_path_factory.mktemp("cache"))


def _empty_local_map():
    return build_local_map(np.zeros((121, 121), bool), LocalMapSpec())


def test_mppi_update_equals_softmax_weighted_mean_of_perturbations():
    cfg = ControllerConfig(budget=256, n_opt=1)
    ctrl = make_controller("mppi", cfg, seed=3)
    lm = _empty_local_map()
    nominal_before = ctrl.nominal.copy()
    # Re-draw the same samples the controller draws, from the same seed (its perturbation stream).
    rng = np.random.default_rng(np.random.default_rng(3).integers(1 << 62))
    samples = ctrl.perturb.sample(SampleRequest(1.0, cfg.dt_s, cfg.steps, lm, nominal_before), cfg.budget, rng)
    table = FootprintTable(lm.costmap, lm.geometry, cfg.cost.footprint)
    costs = TrajectoryCost(cfg.cost, table, np.array([3.0, 1.0], np.float32))(samples.states).total
    w = np.exp(-(costs - costs.min()) / cfg.temperature)
    w /= w.sum()
    expected = nominal_before + (w[:, None, None] * samples.noise).sum(axis=0)
    expected[:, 1] = np.clip(expected[:, 1], -cfg.vehicle.max_steer_rad, cfg.vehicle.max_steer_rad)
    res = ctrl.command(1.0, np.array([3.0, 1.0], np.float32), lm)
    np.testing.assert_allclose(res.nominal, expected, atol=1e-5)
    np.testing.assert_allclose(mppi_weights(costs, cfg.temperature), w, atol=1e-6)


def test_prefetched_normals_are_the_same_stream():
    from cfu.samplers import PrefetchedNormals

    pool = PrefetchedNormals(np.random.default_rng(5))
    ref = np.random.default_rng(5)
    for _ in range(4):
        np.testing.assert_array_equal(pool.standard_normal((64, 3, 2)), noise.standard_normal(ref, (64, 3, 2)))
    pool.close()


def test_prefetched_draws_are_one_stream_per_kind_and_reproducible():
    from cfu.samplers import PrefetchedDraws

    def run():
        pool = PrefetchedDraws(np.random.default_rng(7))
        out = []
        for k in (64, 64, 32, 32, 64):  # a budget that shrinks and grows back
            out.append(pool.random((k, 2)))
            out.append(pool.standard_normal((k, 2)))
        pool.close()
        return out

    a, b = run(), run()
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    uniforms, normals = np.random.default_rng(7).spawn(2)
    np.testing.assert_array_equal(a[0], uniforms.random((64, 2), dtype=np.float32))
    np.testing.assert_array_equal(a[1], noise.standard_normal(normals, (64, 2)))
    np.testing.assert_array_equal(a[2], uniforms.random((64, 2), dtype=np.float32))
    assert 0.0 <= min(x.min() for x in a[0::2]) and max(x.max() for x in a[0::2]) < 1.0


def test_nln_noise_has_the_documented_moments():
    s = NLNSampler(sigma=(0.5, 0.1))
    eps = s.noise(200_000, 1, np.random.default_rng(0)).reshape(-1, 2)
    assert (np.abs(eps.mean(axis=0)) < 0.03 * s.effective_std()).all()
    # E|eps| = sigma E|z| E[ln] = sigma sqrt(2 / pi) ln_mean (relative standard error 0.6 % here);
    # the sample std of a lognormal product is far noisier (4.8 %: its fourth moment is 1900x the
    # variance squared), so it gets three of those.
    np.testing.assert_allclose(np.abs(eps).mean(axis=0), np.array(s.sigma) * math.sqrt(2 / math.pi) * s.ln_mean, rtol=0.025)
    np.testing.assert_allclose(eps.std(axis=0), s.effective_std(), rtol=0.15)
    assert s.effective_std()[1] == pytest.approx(0.1 * math.sqrt(5.0))
    g = GaussianSampler(sigma=(0.5, 0.1)).noise(200_000, 1, np.random.default_rng(0)).reshape(-1, 2)
    np.testing.assert_allclose(g.std(axis=0), [0.5, 0.1], rtol=0.01)
    # Heavier tails than the Gaussian of the same standard deviation.
    z = eps[:, 1] / eps[:, 1].std()
    assert (np.abs(z) > 4).mean() > 10 * 6.3e-5


def test_cuniform_samples_stay_in_the_level_sets(cu_sampler):
    rng = np.random.default_rng(1)
    ro = cu_sampler.sample(SampleRequest(SUP.speed_mps, SUP.dt_s, SUP.steps, None), 5000, rng)
    disc = Discretisation.for_config(SUP)
    levels = open_space_level_sets(SUP)
    known = [set(map(tuple, c.tolist())) for c in levels.cells]
    union_upto = [set().union(*known[: t + 1]) for t in range(len(known))]
    for t in range(1, SUP.steps + 1):
        cells = map(tuple, disc.index(ro.states[:, t, :3]).tolist())
        inside = np.mean([c in union_upto[t] for c in cells])
        assert inside >= 0.985, (t, inside)  # spread targets: 98.7 % at level 2, >= 99.6 % after
    # The table's rows were found for (nearly) every state on the way.
    found = cu_sampler.policy.table.lookup(ro.states[:, : SUP.steps, :3].reshape(-1, 3))
    assert (found >= 0).mean() > 0.97


def test_cost_terms_early_exit_and_penalty():
    occ = np.zeros((121, 121), bool)
    occ[:, 80:] = True  # a wall 1 m ahead
    lm = build_local_map(occ, LocalMapSpec())
    cfg = CostConfig()
    cost = TrajectoryCost(cfg, FootprintTable(lm.costmap, lm.geometry, cfg.footprint), np.array([3.0, 0.0], np.float32))
    xs = np.linspace(0, 2.0, 13, dtype=np.float32)
    into_wall = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs), np.ones_like(xs)], -1)[None]
    sideways = into_wall.copy()
    sideways[..., 0] = 0.0
    sideways[..., 1] = np.linspace(0, 1.0, 13)
    terms = cost(np.concatenate([into_wall, sideways]))
    assert terms.collided[0] and not terms.collided[1]
    assert terms.total[0] >= 2000.0  # the obstacle critic's penalty
    assert terms.first_collision[0] < 12
    # Footprint occupancy agrees with the exact point-sampled value of maps.footprint_occupancy.
    poses = np.c_[np.linspace(-1, 1.5, 50), np.zeros(50), np.linspace(-1, 1, 50)].astype(np.float32)
    approx = FootprintTable(lm.costmap, lm.geometry, cfg.footprint).occupancy(poses)
    exact = footprint_occupancy(lm.costmap, lm.geometry, poses, cfg.footprint.points())
    assert np.abs(approx - exact).mean() < 0.08
    assert ((approx > 0.35) == (exact > 0.35)).mean() > 0.9  # the obstacle critic's threshold


def _room(obstacle: bool) -> OccupancyGrid:
    occ = np.zeros((140, 220), bool)
    occ[0] = occ[-1] = True
    occ[:, 0] = occ[:, -1] = True
    if obstacle:
        rr, cc = np.mgrid[0:140, 0:220]
        occ |= np.hypot(rr - 70, cc - 110) < 9  # a 0.45 m disc on the straight line
    return OccupancyGrid(occ, GridGeometry(occ.shape, 0.05, (0.0, 0.0)))


@pytest.fixture(scope="module")
def cfu_sampler(cu_sampler):
    """The shipped default CFU model when present (it always is on main), else the C-Uniform table."""
    from cfu.inference import SessionConfig, default_model_dir, make_session, onnx_field_sampler

    path = default_model_dir() / "field.onnx"
    if not path.exists():
        return cu_sampler
    return onnx_field_sampler(make_session(path, SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=1)), BicycleParams())


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
@pytest.mark.parametrize("obstacle", [False, True], ids=["open", "obstacle"])
def test_each_controller_reaches_the_goal(name, obstacle, cu_sampler, cfu_sampler):
    grid = _room(obstacle)
    task = MapTask((1.5, 3.5, 0.0), (9.0, 3.5))
    cfg = ControllerConfig(budget=512)
    ctrl = make_controller(name, cfg, {"c-uniform": cu_sampler, "cfu": cfu_sampler}, seed=0)
    res = run_episode(grid, task, ctrl, EpisodeConfig(perception="oracle", max_time_s=20.0, record=True))
    assert res.outcome == "success", (name, res.outcome, res.trajectory[-1])
    states = res.trajectory
    assert (states[:, 3] <= cfg.vehicle.max_speed_mps + 1e-5).all() and (states[:, 3] >= cfg.vehicle.min_speed_mps - 1e-5).all()


def test_commands_respect_the_limits(cu_sampler):
    cfg = ControllerConfig(budget=256, sigma=(5.0, 2.0))  # wild noise: the clamp has work to do
    for name in ("mppi", "log-mppi", "cu-mppi"):
        ctrl = make_controller(name, cfg, {"c-uniform": cu_sampler}, seed=1)
        lm = _empty_local_map()
        for _ in range(5):
            r = ctrl.command(2.0, np.array([0.0, 3.0], np.float32), lm)
            assert abs(r.steer_rad) <= cfg.vehicle.max_steer_rad + 1e-6
            assert abs(r.accel_mps2) <= cfg.vehicle.max_accel_mps2 + 1e-6
            assert np.all(np.abs(r.nominal[:, 1]) <= cfg.vehicle.max_steer_rad + 1e-6)


def test_limit_steer_rate_keeps_every_step_within_the_slew_of_the_one_before():
    rng = np.random.default_rng(0)
    steer = rng.uniform(-0.5, 0.5, (64, 12)).astype(np.float32)
    inside = np.cumsum(np.full((1, 12), 0.05, np.float32), axis=1) - 0.3  # already within 0.1 per step of -0.3
    out = limit_steer_rate(np.concatenate([steer, inside]), -0.3, 0.1)
    steps = np.diff(np.concatenate([np.full((65, 1), -0.3, np.float32), out], axis=1), axis=1)
    assert np.all(np.abs(steps) <= 0.1 + 1e-6)
    np.testing.assert_array_equal(out[-1], inside[0])  # a sequence within the limit is left alone
    assert np.abs(steps[:-1]).max() > 0.099  # and the others were cut to it, not below


@pytest.mark.parametrize("sampler", [GaussianSampler(), NLNSampler()], ids=["gaussian", "nln"])
def test_perturbation_samples_keep_to_the_requested_steering_slew(sampler):
    nominal = np.zeros((10, 2), np.float32)
    nominal[:, 1] = 0.5  # the nominal itself jumps from the held -0.3
    req = SampleRequest(1.0, 0.1, 10, _empty_local_map(), nominal, steer0_rad=-0.3, max_steer_step_rad=0.15)
    r = sampler.sample(req, 512, np.random.default_rng(2))
    steps = np.diff(np.concatenate([np.full((512, 1), -0.3, np.float32), r.controls[:, :, 1]], axis=1), axis=1)
    assert np.all(np.abs(steps) <= 0.15 + 1e-6)
    np.testing.assert_allclose(r.noise, r.controls - nominal[None], atol=1e-6)  # the update sees what was rolled out
    assert np.allclose(r.states[:, 1, 2], np.tan(r.controls[:, 0, 1]) * 0.1 / sampler.params.wheelbase_m, atol=1e-5)


@pytest.mark.parametrize("name, n_opt", [("mppi", 1), ("cu-mppi", 1), ("cu-mppi", 0)])
def test_a_controller_with_a_steering_rate_plans_within_it_from_the_steering_held_now(name, n_opt, cu_sampler):
    # A goal hard left while the wheels point right: unlimited, the plan jumps; limited, every step of
    # the executed plan turns at most rate * dt from the one before, starting at the steering held now.
    cfg = ControllerConfig(budget=256, max_steer_rate_radps=2.0, n_opt=n_opt)  # n_opt 0: the C-Uniform sample unrefined
    goal, lm = np.array([0.5, 3.0], np.float32), _empty_local_map()
    free = make_controller(name, replace(cfg, max_steer_rate_radps=None), {"c-uniform": cu_sampler}, seed=1)
    assert free.command(1.0, goal, lm, steer_rad=-0.4).steer_rad > -0.4 + 0.2 + 0.05
    ctrl = make_controller(name, cfg, {"c-uniform": cu_sampler}, seed=1)
    held = -0.4
    for _ in range(4):
        r = ctrl.command(1.0, goal, lm, steer_rad=held)
        steps = np.diff(np.concatenate([[held], r.nominal[:, 1]]))
        assert np.all(np.abs(steps) <= 0.2 + 1e-5), steps
        held = r.steer_rad
    assert held > 0.2  # it does turn left, as fast as it may


def test_hybrid_needs_its_initialiser():
    with pytest.raises(ValueError, match="needs the 'cfu' sampler"):
        make_controller("cfu-mppi", ControllerConfig())
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("nope", ControllerConfig())


def test_crashing_is_never_cheaper_than_driving_on_and_the_start_is_no_collision():
    occ = np.zeros((121, 121), bool)
    occ[56:65, 50:61] = True  # x in [-0.5, 0.0], y in [-0.2, 0.2]: the robot's rear starts on it
    lm = build_local_map(occ, LocalMapSpec())
    cfg = CostConfig()
    table = FootprintTable(lm.costmap, lm.geometry, cfg.footprint)
    assert table.occupancy(np.zeros((1, 1, 3), np.float32))[0, 0] > 0.35  # the start touches it
    far_goal = np.array([15.0, 0.0], np.float32)
    cost = TrajectoryCost(cfg, table, far_goal)
    xs = np.linspace(0, 3.0, 13, dtype=np.float32)
    straight = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs), np.ones_like(xs)], -1)
    stay = np.repeat(straight[:1], 13, axis=0)  # standing on it: no deeper, but never out
    into = straight.copy()  # backwards onto the block: deeper at once
    into[:, 0] = -np.linspace(0, 1.5, 13)
    terms = cost(np.stack([straight, stay, into]))
    # Only going deeper is a collision (the escape rule): the rollouts that start in the
    # inflated zone are not all one flat penalty, and leaving it is the cheapest.
    assert terms.collided.tolist() == [False, False, True]
    assert terms.total[0] < terms.total[1] < terms.total[2]


def test_a_robot_in_the_inflated_zone_steers_out_instead_of_towards_the_goal():
    """A wall 0.05 m from the robot's right side (inside the inflation) and the goal ahead-right,
    through the wall. Every rollout used to collide at its first step (one flat penalty), so the
    goal alone chose the command (a turn towards the wall); now the cycle leaves the zone."""
    occ = np.zeros((121, 121), bool)
    occ[64:, 40:100] = True  # rows 64+: y <= -0.2 m, 0.05 m from the right side (half width 0.15 m)
    lm = build_local_map(occ, LocalMapSpec())
    cfg = ControllerConfig(budget=512, horizon_s=2.0, prefetch_noise=False)
    table = FootprintTable(lm.costmap, lm.geometry, cfg.cost.footprint)
    assert table.occupancy(np.zeros((1, 1, 3), np.float32))[0, 0] > 0.35
    for seed in range(5):
        ctrl = make_controller("mppi", cfg, seed=seed)
        r = ctrl.command(0.5, np.array([2.0, -1.5], np.float32), lm)
        assert r.collision_free_fraction > 0.0
        assert r.critics["chosen"]["obstacle"] < 2000.0  # the executed rollout is no collision
        # Left over the next half second, away from the wall; not right, towards the goal. (The
        # first step alone is one noisy weighted mean: within +-0.03 rad of straight for some seeds.)
        assert r.nominal[:5, 1].mean() > 0.03, seed
