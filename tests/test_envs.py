import argparse
import math

import numpy as np
import pytest
from scipy import ndimage

from cfu.envs import (
    BarnSettings,
    OfficeSettings,
    _cspace_free,
    _path_heading,
    _segments_cross,
    astar,
    barn_setting_for_world,
    door_crossable,
    generate_barn_env,
    generate_barn_grid,
    generate_office_env,
    generate_polygon_env,
    load_environment,
    save_environment,
    untangle_2opt,
)
from cfu.maps import GridGeometry, OccupancyGrid, load_map, read_tasks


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


# ----------------------------------------------------------------------------------------------
# Office floors (small floors so the generator runs in about a second)
# ----------------------------------------------------------------------------------------------

SMALL_OFFICE = OfficeSettings(min_size_m=12.0, max_size_m=13.0, tasks=4, task_distance_m=(6.0, 20.0),
                              furniture_per_m2=0.3)


@pytest.fixture(scope="module")
def office():
    return generate_office_env(np.random.default_rng(4), SMALL_OFFICE, "o")


def _free_runs(grid: OccupancyGrid, xy: np.ndarray, direction: tuple[int, int]) -> tuple[int, int]:
    """Free cells from the cell at ``xy`` to the first occupied one, along ``-(d_row, d_col)`` and
    along ``+(d_row, d_col)``, the cell itself counted in both."""
    r, c, inside = grid.geometry.world_to_index(np.array([xy]))
    assert inside[0] and not grid.occupied[r[0], c[0]]
    runs = []
    for sign in (-1, 1):
        n, rr, cc = 0, r[0], c[0]
        while not grid.occupied[rr, cc]:
            n, rr, cc = n + 1, rr + sign * direction[0], cc + sign * direction[1]
        runs.append(n)
    return runs[0], runs[1]


def test_office_corridors_and_doors_have_the_stated_widths(office):
    g, res = office.grid, office.grid.resolution_m
    assert res == 0.05
    assert {c["kind"] for c in office.meta["corridors"]} >= {"spine", "stub"}
    for c in office.meta["corridors"]:
        (x0, y0), (x1, y1) = c["centre_m"]
        points = np.linspace([x0, y0], [x1, y1], int(math.hypot(x1 - x0, y1 - y0) / res) + 1)
        across = (1, 0) if c["along"] == "x" else (0, 1)  # a corridor along x is measured across rows
        runs = np.array([_free_runs(g, p, across) for p in points])
        # Doors and junctions only widen a corridor: its narrowest cross-section is its width ...
        narrowest = (runs.sum(axis=1) - 1).min() * res
        assert narrowest == pytest.approx(c["width_m"]) and 1.0 - 1e-9 <= narrowest <= 2.0 + 1e-9, c
        # ... and a door opens one side only: twice the nearer wall's distance is the width
        # (+ a cell where the centre line falls between two cells) except where both sides open.
        one_sided = 2 * runs.min(axis=1) * res
        assert c["width_m"] - 1e-9 <= np.median(one_sided) <= c["width_m"] + res + 1e-9, c
    assert len(office.meta["doors"]) >= len(office.meta["rooms"])  # a spanning tree has one per room
    for d in office.meta["doors"]:
        width = (sum(_free_runs(g, np.array(d["xy_m"]), (0, 1) if d["wall"] == "x" else (1, 0))) - 1) * res
        assert width == pytest.approx(d["width_m"]) and 0.8 - 1e-9 <= width <= 1.0 + 1e-9
    sizes = np.array([[x1 - x0, y1 - y0] for x0, y0, x1, y1 in office.meta["rooms"]])
    assert sizes.min() >= 2.0 - 1e-9 and sizes.max() <= 4.0 + 1e-9
    assert office.meta["inner_rooms"], "some rooms open only into other rooms"


def test_office_has_a_blind_dead_end(office):
    g, res = office.grid, office.grid.resolution_m
    assert office.meta["dead_ends"]
    cspace, _ = ndimage.label(g.sdf > 0.25)
    for de in office.meta["dead_ends"]:
        tip, inward = np.array(de["tip_m"]), np.array(de["inward"])
        lateral = np.array([-inward[1], inward[0]])
        half = de["width_m"] / 2 - res / 2
        offsets = np.linspace(-half, half, int(round(de["width_m"] / res)))[:, None] * lateral
        assert g.occupied_at(tip + res / 2 * inward + offsets).all()  # closed end wall
        for back in np.arange(res / 2, de["blind_m"], res):  # a blind stretch: free inside, walls beside
            centre = tip - back * inward
            assert not g.occupied_at(centre + offsets).any()
            assert g.occupied_at(centre + (half + res) * lateral[None] * [[1], [-1]]).all()
        r, c, _ = g.geometry.world_to_index(np.array([tip - 0.5 * inward]))
        assert cspace[r[0], c[0]] > 0  # the car reaches into it


def test_office_free_space_is_one_region_for_the_robot(office):
    g = office.grid
    labels, n = ndimage.label(g.sdf > 0.25)
    assert n == 1
    r, c, _ = g.geometry.world_to_index(np.array([d["xy_m"] for d in office.meta["doors"]]))
    assert (labels[r, c] == 1).all()
    for x0, y0, x1, y1 in office.meta["rooms"]:  # every room has space for the robot, all joined
        xy = np.array([[x, y] for x in np.arange(x0, x1, 0.1) for y in np.arange(y0, y1, 0.1)])
        r, c, _ = g.geometry.world_to_index(xy)
        assert (labels[r, c] == 1).any()


def test_office_doors_are_crossable_by_the_car(office):
    # A 0.8 m door off a 1.0 m corridor into a 3 m room: a 0.56 m turn gets in and out; a 0.7 m
    # corridor leaves no room for the 0.4 m front overhang; a 0.3 m door none for the body.
    def corridor_and_room(corridor_m: float, door_m: float) -> tuple[OccupancyGrid, tuple[float, float]]:
        res = 0.05
        occ = np.ones((int((0.3 + corridor_m + 3.2) / res), 200), bool)  # rows from the top
        occ[-int((0.15 + corridor_m) / res) : -3, 3:-3] = False  # corridor along x
        wall_row = occ.shape[0] - int((0.15 + corridor_m) / res) - 3
        occ[3:wall_row, 40:100] = False  # the room above it
        occ[wall_row : wall_row + 3, 60 : 60 + int(round(door_m / res))] = False
        grid = OccupancyGrid(occ, GridGeometry(occ.shape, res))
        y = grid.geometry.pixel_to_world(np.array([wall_row + 1]), np.array([0]))[0, 1]
        return grid, ((60 + door_m / res / 2) * res, y)

    for corridor_m, door_m, expected in ((1.0, 0.8, True), (1.0, 1.0, True), (0.7, 0.8, False), (1.0, 0.3, False)):
        grid, centre = corridor_and_room(corridor_m, door_m)
        assert door_crossable(grid, centre, door_m, "x") is expected, (corridor_m, door_m)
    g, res = office.grid, office.grid.resolution_m
    for d in office.meta["doors"]:  # every door of a furnished floor
        assert door_crossable(g, d["xy_m"], d["width_m"], d["wall"], SMALL_OFFICE), d
        # Nothing (furniture) within 0.9 m in front of the opening, on either side.
        along = np.array([1.0, 0.0] if d["wall"] == "x" else [0.0, 1.0])
        normal = along[::-1]
        t = np.arange(-d["width_m"] / 2 + res / 2, d["width_m"] / 2, res)
        n = np.arange(-0.9 - SMALL_OFFICE.wall_m / 2, 0.9 + SMALL_OFFICE.wall_m / 2, res / 2)
        front = np.array(d["xy_m"]) + t[:, None, None] * along + n[None, :, None] * normal
        assert not g.occupied_at(front.reshape(-1, 2)).any(), d


def test_office_tasks_are_routed_and_reachable(office):
    from cfu.planning import GlobalPlanner, PlannerConfig

    s = SMALL_OFFICE
    assert len(office.tasks) == s.tasks == len(office.meta["task_regions"])
    planner = GlobalPlanner(office.grid, PlannerConfig(inflation_m=s.robot_radius_m))
    for task in office.tasks:
        assert office.grid.sdf_at(np.array([task.start[:2], task.goal]))[:].min() >= s.task_clearance_m - 1e-6
        route = planner.plan(task.start[:2], task.goal)
        straight = math.hypot(task.goal[0] - task.start[0], task.goal[1] - task.start[1])
        assert s.task_distance_m[0] <= route.length_m <= s.task_distance_m[1]
        assert route.length_m <= s.task_max_detour * straight
        heading = _path_heading(route.waypoints, 0.5)
        assert abs(math.remainder(task.start[2] - heading, math.tau)) < 1e-6  # starts along its route


def test_envs_cli_office_writes_loadable_seeded_maps(tmp_path):
    pytest.importorskip("matplotlib", reason="not in the robot install")
    # The same seed twice (ROS files with a preview, then npz): the same floor and tasks.
    from cfu import envs_cli

    def run(*argv: str) -> None:
        p = argparse.ArgumentParser()
        envs_cli.add_arguments(p)
        common = ["--kind", "office", "-n", "1", "--seed", "3", "--size", "12", "13", "--tasks", "2",
                  "--task-distance", "6", "20"]
        assert envs_cli.run(p.parse_args(common + list(argv))) == 0

    run("--format", "ros", "--out", str(tmp_path / "ros"))
    run("--format", "npz", "--out", str(tmp_path / "npz"), "--no-preview")
    ros, _ = load_map(tmp_path / "ros" / "office_0000.yaml")
    tasks = read_tasks(tmp_path / "ros" / "office_0000.tasks")
    assert (tmp_path / "ros" / "office_0000.png").stat().st_size > 0
    npz, _ = load_map(tmp_path / "npz" / "office_0000.npz")
    env = load_environment(tmp_path / "npz" / "office_0000.npz")
    np.testing.assert_array_equal(ros.occupied, npz.occupied)
    assert ros.resolution_m == pytest.approx(0.05)
    assert ros.geometry.origin_xy_m == pytest.approx(npz.geometry.origin_xy_m)
    x0, x1, y0, y1 = ros.geometry.extent_m
    assert 12.0 <= min(x1 - x0, y1 - y0) and max(x1 - x0, y1 - y0) <= 13.0 + 0.2  # --size, and the outer wall
    assert env.kind == "office" and env.meta["dead_ends"] and len(tasks) == len(env.tasks) == 2
    for a, b in zip(tasks, env.tasks):
        assert a.start == pytest.approx(b.start, abs=1e-4) and a.goal == pytest.approx(b.goal, abs=1e-4)
