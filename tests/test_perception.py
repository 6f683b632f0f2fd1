import math

import numpy as np
import pytest

from cfu.maps import GridGeometry, OccupancyGrid
from cfu.perception import (
    LidarSpec,
    LocalMapSpec,
    build_local_map,
    compose_pose,
    local_map_from_scan,
    oracle_local_map,
    rasterise_points,
    relative_pose,
    scan_points,
    simulate_scan,
)


def _room() -> OccupancyGrid:
    occ = np.zeros((200, 200), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[90:110, 130:140] = True  # a block
    return OccupancyGrid(occ, GridGeometry((200, 200), 0.05, (0.0, 0.0)))


def test_scan_ranges_to_walls():
    grid = _room()
    scan = simulate_scan(grid, np.array([5.0, 5.0, 0.0]), LidarSpec(n_beams=4, max_range_m=10.0))
    # Beam 0 (+x) hits the block face at x = 6.5, beam 1 (+y) the top wall at y = 9.95.
    assert scan.ranges_m[0] == pytest.approx(1.5, abs=0.03)
    assert scan.ranges_m[1] == pytest.approx(4.95, abs=0.03)
    assert scan.ranges_m[2] == pytest.approx(4.95, abs=0.03)
    short = simulate_scan(grid, np.array([5.0, 5.0, 0.0]), LidarSpec(n_beams=4, max_range_m=1.0))
    assert np.isinf(short.ranges_m).all()


def _dense_scan(grid: OccupancyGrid, pose: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """The reference ray caster: every ray visits every sample (half a pixel apart) and stops at
    the first in an occupied pixel; outside the map is wall; returns below the minimum range
    are none."""
    f32 = np.float32
    h, w = grid.geometry.shape
    res = grid.geometry.resolution_m
    step = 0.5 * res
    t = (np.arange(1, int(math.ceil(spec.max_range_m / step)) + 1) * step).astype(f32)
    phi = spec.angles_rad + f32(pose[2])
    col0 = f32((pose[0] - grid.geometry.origin_xy_m[0]) / res + 1.0)
    row0 = f32(h - (pose[1] - grid.geometry.origin_xy_m[1]) / res + 1.0)
    k = t * f32(1.0 / res)
    col = np.clip((np.cos(phi) * 1.0)[:, None] * k[None, :] + col0, 0.0, w + 1.0)
    row = np.clip((-np.sin(phi))[:, None] * k[None, :] + row0, 0.0, h + 1.0)
    padded = np.pad(grid.occupied, 1, constant_values=True)
    hit = padded[row.astype(np.int32), col.astype(np.int32)]
    first = hit.argmax(axis=1)
    ranges = np.where(hit[np.arange(len(first)), first], t[first] - f32(0.5 * step), f32(np.inf)).astype(f32)
    return np.where(ranges < spec.min_range_m, f32(np.inf), ranges)


@pytest.mark.parametrize("dense_max", [0, 10**9], ids=["traced", "dense"])
def test_the_ray_caster_skips_only_free_samples(dense_max, monkeypatch):
    """Both ray casters (sphere tracing over the clearance, for large scans; every sample, for
    small ones) give the reference's ranges exactly: cluttered and sparse maps, poses inside and
    outside the map, short and long ranges."""
    import cfu.perception

    monkeypatch.setattr(cfu.perception, "DENSE_MAX_SAMPLES", dense_max)
    rng = np.random.default_rng(0)
    for trial in range(24):
        occ = rng.random((60 + trial * 3, 90)) < [0.002, 0.02, 0.2][trial % 3]
        occ[20:24, 10 + trial : 40] = True  # a wall for grazing rays
        grid = OccupancyGrid(occ, GridGeometry(occ.shape, 0.05, (-1.0, 0.5)))
        for _ in range(4):
            pose = np.array([rng.uniform(-1.5, 4.0), rng.uniform(0.0, 4.5), rng.uniform(-4.0, 4.0)])
            spec = LidarSpec(n_beams=int(rng.choice([180, 720, 1600])), max_range_m=float(rng.choice([1.0, 3.0, 8.0])))
            np.testing.assert_array_equal(simulate_scan(grid, pose, spec).ranges_m, _dense_scan(grid, pose, spec))


def test_scan_is_rotation_consistent():
    grid = _room()
    a = simulate_scan(grid, np.array([5.0, 5.0, 0.0]), LidarSpec(n_beams=8, max_range_m=10.0))
    b = simulate_scan(grid, np.array([5.0, 5.0, math.pi / 2]), LidarSpec(n_beams=8, max_range_m=10.0))
    np.testing.assert_allclose(np.roll(a.ranges_m, -2), b.ranges_m, atol=0.03)


def test_scan_points_drop_invalid_returns():
    pts = scan_points(np.array([1.0, 0.0, np.inf, np.nan, 5.0]), np.array([0.0, 1.0, 2.0, 3.0, math.pi / 2]), max_range_m=4.0)
    np.testing.assert_allclose(pts, [[1.0, 0.0]], atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        scan_points(np.zeros(3), np.zeros(4))


def test_local_map_from_scan_matches_oracle_near_obstacles():
    grid = _room()
    pose = np.array([5.0, 5.0, 0.3])
    spec = LocalMapSpec()
    scan = simulate_scan(grid, pose, LidarSpec(n_beams=720, max_range_m=4.0))
    lidar = local_map_from_scan(scan.ranges_m, scan.angles_rad, spec)
    oracle = oracle_local_map(grid, pose, spec)
    assert lidar.occupancy.shape == (121, 121)
    hits = lidar.occupancy & ~rasterise_points(np.zeros((0, 2)), spec)
    # Every LiDAR hit cell lies within the one-cell dilation of an oracle obstacle.
    near = oracle.sdf <= 2.5 * spec.resolution_m
    assert hits.any() and (hits <= near).all()
    assert lidar.sdf[60, 60] > 1.0 and oracle.sdf[60, 60] > 1.0
    assert lidar.costmap.max() == 1.0 and lidar.costmap[60, 60] == 0.0


def test_robot_faces_plus_x_in_local_map():
    occ = np.zeros((121, 121), bool)
    occ[60, 80] = True  # 1 m ahead of the robot
    lm = build_local_map(occ, LocalMapSpec())
    pts = np.array([[1.0, 0.0]], np.float32)
    assert rasterise_points(pts, LocalMapSpec(hit_dilation_cells=0))[60, 80]
    assert lm.costmap[60, 77] == 1.0 and lm.costmap[60, 76] == 0.0  # 3-cell inflation


def test_pose_algebra():
    a = np.array([1.0, 2.0, 0.5])
    b = np.array([0.3, -0.4, 1.0])
    np.testing.assert_allclose(relative_pose(a, compose_pose(a, b)), b, atol=1e-12)
