"""The local map's kernels (cfu.kernels.perception) against their numpy references.

Tolerance: none. Occupancy, costmap, SDF and the footprint table's box filter equal the reference to
the bit (the kernel module's docstring says why: the SDF's squared distances are exact integers, as
in scipy's exact EDT, and the arithmetic around them is the reference's). That is stricter than the
1e-5 m the SDF needs; the tests assert ``np.array_equal``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from cfu import jit
from cfu.costs import FootprintSpec, FootprintTable
from cfu.grid import GridGeometry, OccupancyGrid, signed_distance
from cfu.kernels import perception as kernels
from cfu.perception import (
    LidarSpec,
    LocalMapSpec,
    build_local_map,
    build_local_map_numpy,
    local_map_from_scan,
    rasterise_points,
    rasterise_points_numpy,
    simulate_scan,
    transform_points,
    warm_up,
)

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason=f"the compiled path is unavailable: {jit.REASON}")

F32 = np.float32
SETTINGS = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ROBOT_YAML = Path(__file__).resolve().parents[1] / "config" / "robot.yaml"


_path = jit.use


def _both(ranges, angles, spec, **kw):
    with _path(True):
        new = local_map_from_scan(ranges, angles, spec, **kw)
    with _path(False):
        ref = local_map_from_scan(ranges, angles, spec, **kw)
    return new, ref


def _assert_same(new, ref):
    assert new.occupancy.dtype == ref.occupancy.dtype == bool
    assert new.sdf.dtype == ref.sdf.dtype == F32 and new.costmap.dtype == ref.costmap.dtype == F32
    assert np.array_equal(new.occupancy, ref.occupancy)
    assert np.array_equal(new.sdf, ref.sdf), f"SDF differs by up to {np.abs(new.sdf - ref.sdf).max()} m"
    assert np.array_equal(new.costmap, ref.costmap)


def _clutter(seed: int) -> OccupancyGrid:
    """A 20 x 20 m walled field of random boxes (the robot's 12 m beams reach its walls)."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((400, 400), bool)
    occ[[0, -1], :] = occ[:, [0, -1]] = True
    for r, c in rng.integers(10, 390, size=(60, 2)):
        occ[r : r + rng.integers(2, 12), c : c + rng.integers(2, 12)] = True
    occ[190:210, 190:210] = False  # the robot's spot
    return OccupancyGrid(occ, GridGeometry((400, 400), 0.05, (-10.0, -10.0)))


def test_the_robots_scan_gives_the_references_map():
    """config/robot.yaml's local map and LiDAR (1600 beams of the S2, 12 m, min range and mount)."""
    from onboard.config import load_config

    cfg = load_config(str(ROBOT_YAML))
    spec, lid = cfg.control.local_map, cfg.lidar
    mount = np.array([lid.mount.x_m, lid.mount.y_m, lid.mount.yaw_rad])
    for seed in range(3):
        scan = simulate_scan(_clutter(seed), np.array([0.1 * seed, -0.2, 0.7 * seed]), LidarSpec(n_beams=1600, max_range_m=lid.max_range_m))
        new, ref = _both(scan.ranges_m, scan.angles_rad, spec, min_range_m=lid.min_range_m, max_range_m=lid.max_range_m)
        assert new.occupancy.sum() > 100
        _assert_same(new, ref)
        _assert_same(*_both(scan.ranges_m, scan.angles_rad, spec, sensor_pose_in_robot=mount, max_range_m=lid.max_range_m))


# (allow_subnormal=False: an onnxruntime session made earlier in the process flushes subnormals, session.set_denormal_as_zero.)
@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    n_beams=st.integers(1, 2000),
    size_cells=st.sampled_from([3, 5, 31, 121, 201]),
    resolution_m=st.sampled_from([0.02, 0.05, 0.1]),
    dilation=st.integers(0, 3),
    inflation=st.integers(0, 6),
)
def test_random_scans_give_the_references_map(seed, n_beams, size_cells, resolution_m, dilation, inflation):
    """Ranges anywhere in 0..12 m, with no-returns (0, inf, NaN) among them, on maps of any size."""
    rng = np.random.default_rng(seed)
    ranges = (rng.random(n_beams) * 12.0).astype(F32)
    ranges[rng.random(n_beams) < 0.1] = rng.choice([0.0, np.inf, np.nan])
    angles = (rng.random(n_beams) * 2 * np.pi).astype(F32)
    spec = LocalMapSpec(size_cells, resolution_m, dilation, inflation)
    _assert_same(*_both(ranges, angles, spec))


def test_points_on_cell_edges_land_in_the_references_cells():
    """Points within 3 ulp of every cell edge of the robot's map (float32, as scans give them: the
    reference's float32 arithmetic puts ~30% of them in another cell than float64 would), float64
    points, and non-finite or huge ones (in no cell)."""
    spec = LocalMapSpec(hit_dilation_cells=0)
    geom = spec.geometry
    edges = (geom.origin_xy_m[0] + np.arange(geom.shape[0] + 1) * geom.resolution_m).astype(F32)
    near = [edges]
    for direction in (F32(np.inf), -F32(np.inf)):
        x = edges
        for _ in range(3):
            x = np.nextafter(x, direction)
            near.append(x)
    xs = np.concatenate(near)
    ys = np.random.default_rng(0).permutation(xs)
    odd = np.array([[np.nan, 0.0], [0.0, np.inf], [-np.inf, 0.0], [1e30, 0.0], [0.0, -1e30]], F32)  # no cell
    pts = np.concatenate([np.column_stack([xs, ys]), np.column_stack([ys, xs]), odd])
    for points in (pts, pts.astype(np.float64), transform_points(pts, np.array([0.01, -0.02, 0.3]))):
        with _path(True):
            new = rasterise_points(points, spec)
        with np.errstate(invalid="ignore"):  # numpy's cast of NaN and inf to a cell index
            assert np.array_equal(new, rasterise_points_numpy(points, spec))
    assert 0 < new.sum() < new.size


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 60), w=st.integers(1, 60), density=st.floats(0.0, 1.0, allow_subnormal=False))
def test_the_sdf_is_scipys_exact_edt(seed, h, w, density):
    """Any occupancy (single rows and columns, empty columns, nearly full grids) against
    :func:`cfu.grid.signed_distance` (two of scipy's exact EDTs)."""
    occ = np.random.default_rng(seed).random((h, w)) < density
    res, inflation = 0.05, 0.150001
    spec = LocalMapSpec(hit_dilation_cells=0, inflation_radius_cells=3)
    ref = build_local_map_numpy(occ, spec)
    with _path(True):
        new = build_local_map(occ, spec)  # uniform grids take the reference's constants
    _assert_same(new, ref)
    if occ.any() and not occ.all():
        sdf, costmap = kernels.signed_distance_costmap(occ, res, inflation)
        assert np.array_equal(sdf, signed_distance(occ, res))
        assert np.array_equal(costmap, (sdf <= inflation).astype(F32))


def test_the_sdf_across_walls_is_scipys():
    """Walls through the whole map (oracle maps of corridors): columns without a free pixel, rows
    without one, a thin wall's inside next to a thick one's."""
    occ = np.zeros((50, 61), bool)
    occ[:, 30] = occ[10, :] = True
    occ[:, :4] = occ[-6:, :] = True
    sdf, _ = kernels.signed_distance_costmap(occ, 0.05, 0.15)
    assert np.array_equal(sdf, signed_distance(occ, 0.05))
    assert np.array_equal(kernels.signed_distance_costmap(~occ, 0.05, 0.15)[0], signed_distance(~occ, 0.05))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(1, 40), w=st.integers(1, 40), size=st.integers(1, 12), binary=st.booleans())
def test_the_box_filter_is_scipys(seed, h, w, size, binary):
    rng = np.random.default_rng(seed)
    image = rng.random((h, w)).astype(F32)
    if binary:
        image = (image < 0.4).astype(F32)
    assert np.array_equal(kernels.box_mean(image, size), ndimage.uniform_filter(image, size=size, mode="constant", cval=0.0))


def test_the_footprint_table_is_the_references():
    scan = simulate_scan(_clutter(4), np.array([0.0, 0.0, 0.2]), LidarSpec(n_beams=1600, max_range_m=12.0))
    lm = local_map_from_scan(scan.ranges_m, scan.angles_rad)
    for spec in (FootprintSpec(), FootprintSpec(length_m=0.6, width_m=0.42)):
        with _path(True):
            new = FootprintTable(lm.costmap, lm.geometry, spec)
        with _path(False):
            ref = FootprintTable(lm.costmap, lm.geometry, spec)
        assert 0.0 < new.table.max() and np.array_equal(new.table, ref.table)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        kernels.mark_cells(np.zeros((3, 3), F32), (5, 5), 0.1, (0.0, 0.0), 1)
    with pytest.raises(ValueError, match="free and occupied"):
        kernels.signed_distance_costmap(np.zeros((4, 4), bool), 0.05, 0.1)
    with pytest.raises(ValueError, match="2-D"):
        kernels.signed_distance_costmap(np.zeros((2, 4, 4), bool), 0.05, 0.1)
    with pytest.raises(ValueError, match="size"):
        kernels.box_mean(np.zeros((4, 4), F32), 0)
    with pytest.raises(ValueError, match="pad"):
        kernels.box_mean(np.zeros((4, 4), F32), 2, -1)
    with _path(True), pytest.raises(ValueError, match="2-D"):
        build_local_map(np.zeros(9, bool), LocalMapSpec())


def test_warm_up_compiles_what_a_cycle_calls():
    """No compilation inside a control cycle: after warm_up, a cycle's perception and footprint
    table add no signature to the kernels (a float64 or read-only array would compile a new one)."""
    warm_up()
    compiled = (kernels._mark, kernels._sdf_costmap, kernels._box_mean)
    before = [len(k.signatures) for k in compiled]
    assert all(before)
    scan = simulate_scan(_clutter(5), np.zeros(3), LidarSpec(n_beams=1600, max_range_m=12.0))
    with _path(True):
        lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, sensor_pose_in_robot=np.array([0.2, 0.0, 0.0]))
        rasterise_points(np.zeros((3, 2)), LocalMapSpec())
        readonly = lm.occupancy.copy()
        readonly.flags.writeable = False
        build_local_map(readonly, LocalMapSpec())
        FootprintTable(lm.costmap, lm.geometry, FootprintSpec())
    assert [len(k.signatures) for k in compiled] == before
