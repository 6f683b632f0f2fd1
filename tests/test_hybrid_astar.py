"""Hybrid A* (cfu.hybrid_astar) and the GlobalPlanner's "hybrid" method: the Dubins solver against a
brute-force search, curvature and clearance of routes through a 1 m corridor and a 0.9 m door,
goal headings, new obstacles, and failures that are quick and say why."""

import math
import time

import numpy as np
import pytest
from scipy import ndimage
from scipy.optimize import least_squares

from cfu.configuration import ConfigError, from_mapping
from cfu.hybrid_astar import DUBINS_SIGNS, DUBINS_WORDS, arc_poses, dubins_shortest, dubins_words
from cfu.maps import GridGeometry, OccupancyGrid, bilinear
from cfu.planning import GlobalPlanner, PlannerConfig, PlanningError

R = 0.65  # the configured turning radius [m] (the car's 0.561 m + margin)
RES = 0.05


def _free(occ: np.ndarray, geom: GridGeometry, x0: float, y0: float, x1: float, y1: float) -> None:
    """Clear the box [x0, x1] x [y0, y1] (metres) of ``occ``."""
    c0 = int(round((x0 - geom.origin_xy_m[0]) / RES))
    c1 = int(round((x1 - geom.origin_xy_m[0]) / RES))
    r0 = geom.shape[0] - int(round((y1 - geom.origin_xy_m[1]) / RES))
    r1 = geom.shape[0] - int(round((y0 - geom.origin_xy_m[1]) / RES))
    occ[r0:r1, c0:c1] = False


def corridor_floor(doors_x: tuple[float, ...] = (8.5,)) -> OccupancyGrid:
    """12 x 7 m: a 1 m corridor (y in [5, 6], x in [0.5, 11.5]) above a room (y in [0.5, 4.85]),
    joined by 0.9 m doors in the 0.15 m wall, centred at ``doors_x``: the route turns 90 degrees
    from the corridor through a door."""
    geom = GridGeometry((int(round(7.0 / RES)), int(round(12.0 / RES))), RES, (0.0, 0.0))
    occ = np.ones(geom.shape, dtype=bool)
    _free(occ, geom, 0.5, 5.0, 11.5, 6.0)
    _free(occ, geom, 0.5, 0.5, 11.5, 4.85)
    for x in doors_x:
        _free(occ, geom, x - 0.45, 4.8, x + 0.45, 5.05)
    return OccupancyGrid(occ, geom)


@pytest.fixture(scope="module")
def floor() -> OccupancyGrid:
    return corridor_floor()


@pytest.fixture(scope="module")
def planner(floor: OccupancyGrid) -> GlobalPlanner:
    return GlobalPlanner(floor, PlannerConfig(turn_radius_m=R))


# ----------------------------------------------------------------------------------------------
# Dubins curves
# ----------------------------------------------------------------------------------------------


def _end_pose(start: np.ndarray, signs: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Pose after driving three segments (turn sign, length) from ``start``, radius R (exact arcs,
    no shared code with the solver: plain circle geometry). ``lengths (..., 3)`` -> ``(..., 3)``."""
    x, y, th = (np.broadcast_to(v, lengths.shape[:-1]).astype(np.float64) for v in start)
    for k in range(3):
        s, L = signs[k], lengths[..., k]
        if s == 0:
            x, y = x + L * np.cos(th), y + L * np.sin(th)
        else:  # rotate about the turning centre
            cx, cy = x - s * R * np.sin(th), y + s * R * np.cos(th)
            th = th + s * L / R
            x, y = cx + s * R * np.sin(th), cy - s * R * np.cos(th)
    return np.stack([x, y, th], axis=-1)


def _brute_force_length(start: np.ndarray, goal: np.ndarray) -> float:
    """The shortest three-segment path of any Dubins word, found by search: a grid over the first
    two segments (the third is fixed by the goal heading), refined by least squares on the
    position error; inf if none."""
    best = math.inf
    d = math.hypot(goal[0] - start[0], goal[1] - start[1])
    for signs in DUBINS_SIGNS:
        p_max = d + 4.0 * R if signs[1] == 0 else 2.0 * math.pi * R

        def lengths(tp: np.ndarray, signs: tuple = signs) -> np.ndarray:  # this word's (B023)
            t, p = tp[..., 0], tp[..., 1]
            heading = start[2] + signs[0] * t / R + signs[1] * p / R
            q = np.mod(signs[2] * (goal[2] - heading), 2.0 * math.pi) * R
            return np.stack([t, p, q], axis=-1)

        tt, pp = np.meshgrid(np.linspace(0, 2 * math.pi * R, 181), np.linspace(0, p_max, 181), indexing="ij")
        grid = np.stack([tt, pp], axis=-1)
        err = np.hypot(*(_end_pose(start, signs, lengths(grid))[..., :2] - goal[:2]).transpose(2, 0, 1))
        minima = (err == ndimage.minimum_filter(err, size=3, mode="nearest")) & (err < 0.3)
        for i, j in np.argwhere(minima):
            fit = least_squares(lambda v, signs=signs: _end_pose(start, signs, lengths(v[None]))[0, :2] - goal[:2], grid[i, j],
                                bounds=([0, 0], [2 * math.pi * R, p_max]), xtol=1e-12, ftol=1e-12)
            if np.abs(fit.fun).max() < 1e-7:
                best = min(best, float(lengths(fit.x).sum()))
    return best


def test_dubins_known_cases():
    # Straight ahead, a half turn either way, a quarter turn then straight.
    assert dubins_shortest((0, 0, 0), (3, 0, 0), R)[2] == pytest.approx(3.0)
    assert dubins_shortest((0, 0, 0), (0, 2 * R, math.pi), R)[2] == pytest.approx(math.pi * R)
    assert dubins_shortest((0, 0, 0), (0, -2 * R, math.pi), R)[2] == pytest.approx(math.pi * R)
    word, seg, length = dubins_shortest((0, 0, 0), (R, -R - 2.0, -math.pi / 2), R)
    assert word in ("RSR", "RSL") and length == pytest.approx(math.pi / 2 * R + 2.0)
    # A goal just beside the start, facing back: only a loop (CCC) works.
    word, _, _ = dubins_shortest((0, 0, 0), (0, 0.5 * R, math.pi), R)
    assert word in ("LRL", "RLR")


def test_dubins_words_end_at_the_goal_and_the_shortest_matches_brute_force():
    rng = np.random.default_rng(3)
    starts = np.column_stack([rng.uniform(-2, 2, (12, 2)), rng.uniform(-math.pi, math.pi, 12)])
    goals = np.column_stack([rng.uniform(-2, 2, (12, 2)), rng.uniform(-math.pi, math.pi, 12)])
    seg, total = dubins_words(starts, goals, R)  # vectorised over the 12 pairs
    assert seg.shape == (12, 6, 3) and total.shape == (12, 6)
    for n in range(12):
        for w in range(len(DUBINS_WORDS)):
            if np.isfinite(total[n, w]):
                end = _end_pose(starts[n], DUBINS_SIGNS[w], seg[n, w])
                assert np.hypot(*(end[:2] - goals[n, :2])) < 1e-9
                assert abs(math.remainder(end[2] - goals[n, 2], 2 * math.pi)) < 1e-9
                # arc_poses, which the planner samples routes with, drives the same curve.
                assert np.allclose(arc_poses(starts[n], DUBINS_SIGNS[w] / R, seg[n, w], 0.05)[-1, :2], goals[n, :2], atol=1e-9)
        assert total[n].min() == pytest.approx(_brute_force_length(starts[n], goals[n]), abs=1e-6), n


# ----------------------------------------------------------------------------------------------
# Routes
# ----------------------------------------------------------------------------------------------


def _curvatures(route) -> tuple[np.ndarray, np.ndarray]:
    """Curvature [1/m] between consecutive waypoints from the headings (|d yaw| / chord) and from
    the positions (Menger curvature of three consecutive waypoints)."""
    xy, yaw = route.waypoints, route.headings
    chord = np.hypot(*np.diff(xy, axis=0).T)
    from_heading = np.abs(np.angle(np.exp(1j * np.diff(yaw)))) / chord
    a, b, c = xy[:-2], xy[1:-1], xy[2:]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    menger = 2.0 * np.abs(cross) / (chord[:-1] * chord[1:] * np.hypot(*(c - a).T))
    return from_heading, menger


def _check_drivable(route, grid: OccupancyGrid, inflation_m: float) -> None:
    xy, yaw = route.waypoints, route.headings
    chord = np.hypot(*np.diff(xy, axis=0).T)
    assert chord.max() <= 0.25 + 1e-9 and chord.min() > 0.05
    # Curvature within 1/R: a 0.25 m chord of a 1/R arc is 0.6 % shorter than the arc, so 1 %.
    from_heading, menger = _curvatures(route)
    assert from_heading.max() <= 1.01 / R and menger.max() <= 1.01 / R
    # Forward driving: each chord leaves along the heading, turned by at most half its arc.
    direction = np.arctan2(*np.diff(xy, axis=0).T[::-1])
    assert np.abs(np.angle(np.exp(1j * (direction - yaw[:-1])))).max() <= 0.5 * 1.01 * chord.max() / R + 1e-6
    # Clear of the inflated obstacles at and between the waypoints (a chord is within 1.2 cm of its arc).
    dense = np.concatenate([a + np.linspace(0, 1, 10)[:, None] * (b - a) for a, b in zip(xy[:-1], xy[1:])])
    assert bilinear(grid.sdf, grid.geometry, dense).min() >= inflation_m - 0.015


@pytest.mark.parametrize("goal", [(8.5, 2.0), (2.5, 1.5)])  # below the door; back west (the search turns)
def test_route_turns_through_a_door_within_the_turning_radius(planner, floor, goal):
    start = (1.2, 5.5, 0.0)
    route = planner.plan(start, goal)
    assert route.headings is not None and route.headings.shape == (len(route),)
    np.testing.assert_allclose(route.waypoints[0], start[:2], atol=1e-9)
    assert route.headings[0] == pytest.approx(0.0)
    assert np.hypot(*(route.waypoints[-1] - goal)) <= planner.config.goal_tolerance_m
    through_door = (np.abs(route.waypoints[:, 0] - 8.5) < 0.45) & (np.abs(route.waypoints[:, 1] - 4.9) < 0.2)
    assert through_door.any()
    _check_drivable(route, floor, planner.config.inflation_m)
    assert route.length_m == pytest.approx(np.hypot(*np.diff(route.waypoints, axis=0).T).sum(), rel=0.01)


@pytest.mark.parametrize("dubins_heuristic_m", [0.0, 10.0])  # without and with Dolgov's Dubins term
def test_a_goal_heading_is_met(floor, dubins_heuristic_m):
    planner = GlobalPlanner(floor, PlannerConfig(turn_radius_m=R, dubins_heuristic_m=dubins_heuristic_m))
    goal = (3.0, 2.0, math.pi)  # in the room, facing back towards the start's end
    route = planner.plan((1.2, 5.5, 0.0), goal)
    np.testing.assert_allclose(route.waypoints[-1], goal[:2], atol=1e-6)
    assert abs(math.remainder(route.headings[-1] - goal[2], 2 * math.pi)) < 1e-6
    _check_drivable(route, floor, planner.config.inflation_m)


def test_a_start_without_heading_or_the_grid_method_gives_the_grid_route(planner, floor):
    grid_route = planner.plan((1.2, 5.5), (8.5, 2.0))
    assert grid_route.headings is None
    forced = GlobalPlanner(floor, PlannerConfig(method="grid")).plan((1.2, 5.5, 0.0), (8.5, 2.0, 1.0))
    assert forced.headings is None
    np.testing.assert_allclose(forced.waypoints, grid_route.waypoints)


def _doors_used(route, doors_x: tuple[float, ...]) -> set[float]:
    in_wall = route.waypoints[np.abs(route.waypoints[:, 1] - 4.9) < 0.2]
    return {x for x in doors_x if (np.abs(in_wall[:, 0] - x) < 0.45).any()}


def test_new_obstacles_force_another_door():
    doors = (4.0, 8.5)
    grid = corridor_floor(doors_x=doors)
    planner = GlobalPlanner(grid, PlannerConfig(turn_radius_m=R))
    start, goal = (1.2, 5.5, 0.0), (8.5, 2.0)
    (used,) = _doors_used(planner.plan(start, goal), doors)
    wall = np.column_stack([np.linspace(used - 0.5, used + 0.5, 21), np.full(21, 4.4)])  # across its room side
    route = planner.plan(start, goal, blocked_xy=wall)
    assert _doors_used(route, doors) == set(doors) - {used}
    dist = np.hypot(*(route.waypoints[:, None, :] - wall[None, :, :]).transpose(2, 0, 1)).min()
    assert dist >= planner.config.inflation_m
    _check_drivable(route, grid, planner.config.inflation_m)
    # replan: None when what is seen is the map's own walls, else a route around the new points.
    assert planner.replan(start, goal, np.array([[6.0, 6.075], [6.5, 4.925]])) is None
    replanned = planner.replan(start, goal, wall)
    np.testing.assert_allclose(replanned.waypoints, route.waypoints)


def test_the_goal_cost_to_go_is_cached_for_replans(floor):
    planner = GlobalPlanner(floor, PlannerConfig(turn_radius_m=R))
    first = planner.hybrid.plan((1.2, 5.5, 0.0), (8.5, 2.0))
    again = planner.hybrid.plan((2.0, 5.5, 0.0), (8.5, 2.0))  # the car has driven on
    assert first.heuristic_s > 0 and again.heuristic_s == 0.0


# ----------------------------------------------------------------------------------------------
# Failures
# ----------------------------------------------------------------------------------------------


def test_a_start_facing_a_wall_too_close_to_turn_fails_quickly_and_says_so(planner):
    t0 = time.perf_counter()
    with pytest.raises(PlanningError, match="no forward arc with the turning radius 0.65 m.*faces an obstacle.*back up"):
        planner.plan((0.85, 5.5, math.pi), (8.5, 2.0))  # 0.35 m from the corridor's closed end
    # 1.3 m into the closed end of a 1 m corridor: it can drive on but never turn round.
    with pytest.raises(PlanningError, match="no feasible path for the turning radius 0.65 m.*every pose reachable"):
        planner.plan((1.8, 5.5, math.pi), (8.5, 2.0))
    assert time.perf_counter() - t0 < 3.0


def test_the_search_is_bounded(floor):
    planner = GlobalPlanner(floor, PlannerConfig(turn_radius_m=R, max_expansions=20))
    with pytest.raises(PlanningError, match=r"max_expansions \(20\)"):
        planner.plan((1.2, 5.5, 0.0), (3.0, 2.0, math.pi))


def test_bad_starts_and_goals_are_named(planner):
    with pytest.raises(PlanningError, match="start .* inside an obstacle"):
        planner.plan((0.2, 0.2, 0.0), (8.5, 2.0))
    with pytest.raises(PlanningError, match="goal .* outside the map"):
        planner.plan((1.2, 5.5, 0.0), (20.0, 2.0, 0.0))
    with pytest.raises(PlanningError, match="goal .* within 0.30 m of an obstacle"):
        planner.plan((1.2, 5.5, 0.0), (8.5, 0.7))
    with pytest.raises(PlanningError, match=r"\(x, y\) or \(x, y, yaw\)"):
        planner.plan((1.2, 5.5, 0.0, 1.0), (8.5, 2.0))


def test_configuration_is_checked():
    with pytest.raises(ConfigError, match="method"):
        from_mapping(PlannerConfig, {"method": "rrt"})
    with pytest.raises(ConfigError, match="hybrid_step_m"):
        from_mapping(PlannerConfig, {"hybrid_step_m": 0.2, "hybrid_cell_m": 0.15})
    assert from_mapping(PlannerConfig, {"turn_radius_m": 0.8}).hybrid_settings().turn_radius_m == 0.8
