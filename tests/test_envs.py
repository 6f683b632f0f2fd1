import numpy as np
import pytest

from cfu.envs import (
    BarnSettings,
    astar,
    barn_setting_for_world,
    generate_barn_env,
    generate_barn_grid,
    generate_polygon_env,
    load_environment,
    save_environment,
    untangle_2opt,
    _cspace_free,
    _segments_cross,
)


def test_barn_grid_is_seeded_and_valid():
    g1, p1 = generate_barn_grid(np.random.default_rng(5), BarnSettings(0.25, 3))
    g2, p2 = generate_barn_grid(np.random.default_rng(5), BarnSettings(0.25, 3))
    np.testing.assert_array_equal(g1, g2)
    assert p1 == p2
    assert g1.shape == (30, 30) and g1[0].all() and g1[-1].all()
    cfree = _cspace_free(g1, 2)
    assert p1[0][1] == 0 and p1[-1][1] == 29
    assert all(cfree[r, c] for r, c in p1)  # every path cell keeps a free 5 x 5 window
    steps = np.abs(np.diff(np.array(p1), axis=0))
    assert steps.max() <= 1


def test_dense_fill_is_repaired_not_rejected():
    grid, path = generate_barn_grid(np.random.default_rng(0), BarnSettings(0.35, 2, max_tries=5))
    assert path[-1][1] == 29


def test_barn_statistics_match_the_real_data_set(barn_dir):
    real = np.array([np.load(barn_dir / "grid_files_derived" / f"grid_{i}.npy")[1:29].mean() for i in range(300)])
    real_len = np.array([len(np.load(barn_dir / "path_files" / f"path_{i}.npy")) for i in range(300)])
    rng = np.random.default_rng(1)
    ours, ours_len = [], []
    for i in range(300):
        g, p = generate_barn_grid(rng, barn_setting_for_world(i))
        ours.append(g[1:29].mean())
        ours_len.append(len(p) + 1)  # the real paths repeat their first cell
    ours, ours_len = np.array(ours), np.array(ours_len)
    assert abs(ours.mean() - real.mean()) < 0.02
    assert abs(ours.std() - real.std()) < 0.02
    for q in (10, 25, 50, 75, 90):
        assert abs(np.percentile(ours, q) - np.percentile(real, q)) < 0.03, q
    assert abs(ours_len.mean() - real_len.mean()) < 2.0


def test_astar_finds_shortest_octile_path():
    free = np.ones((10, 10), bool)
    free[1:9, 5] = False
    path = astar(free, (5, 0), (5, 9))
    assert path[0] == (5, 0) and path[-1] == (5, 9)
    assert all(free[c] for c in path)
    assert astar(np.zeros((3, 3), bool), (0, 0), (2, 2)) is None


def test_2opt_untangles():
    pts = np.random.default_rng(2).random((25, 2))
    poly = untangle_2opt(pts)
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = _segments_cross(a[:, None], b[:, None], a[None, :], b[None, :])
    assert not cross.any()
    assert sorted(map(tuple, poly)) == sorted(map(tuple, pts))


def test_polygon_environment(tmp_path):
    env = generate_polygon_env(np.random.default_rng(3))
    g = env.grid
    x0, x1, y0, y1 = g.geometry.extent_m
    assert 4.0 <= max(x1 - x0, y1 - y0) <= 6.5
    assert g.resolution_m == 0.05
    assert len(env.tasks) == 2
    fwd, back = env.tasks
    assert fwd.start[:2] == pytest.approx(back.goal) and back.start[:2] == pytest.approx(fwd.goal)
    for task in env.tasks:
        assert g.sdf_at(np.array([task.start[:2]]))[0] > 0.25
        assert g.sdf_at(np.array([task.goal]))[0] > 0.25
    assert env.meta["link_diameter"] >= 2
    save_environment(env, tmp_path / "p.npz")
    back_env = load_environment(tmp_path / "p.npz")
    np.testing.assert_array_equal(back_env.grid.occupied, g.occupied)
    assert back_env.tasks[0].start == pytest.approx(fwd.start)
    assert back_env.meta["link_diameter"] == env.meta["link_diameter"]


def test_barn_environment_round_trip(tmp_path):
    env = generate_barn_env(np.random.default_rng(0), BarnSettings(), "b")
    save_environment(env, tmp_path / "b.npz")
    env2 = load_environment(tmp_path / "b.npz")
    np.testing.assert_array_equal(env.grid.occupied, env2.grid.occupied)
    assert env2.tasks[0].goal == (6.5, 0.0)
