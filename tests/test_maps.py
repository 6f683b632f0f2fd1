import math
from pathlib import Path

import numpy as np
import pytest

from cfu.maps import (
    GridGeometry,
    MapFormatError,
    OccupancyGrid,
    barn_grid_to_map,
    bilinear,
    footprint_occupancy,
    footprint_points,
    load_barn_grid,
    load_map,
    load_movingai_map,
    load_ros_map,
    segment_collides,
    signed_distance,
)


def test_local_geometry_matches_spec_convention():
    g = GridGeometry.centred(121, 0.05)
    row, col = g.world_to_pixel(np.array([[0.0, 0.0], [0.5, 0.25]]))
    np.testing.assert_allclose(col, [60, 70])
    np.testing.assert_allclose(row, [60, 55])
    np.testing.assert_allclose(g.pixel_to_world(np.array(55.0), np.array(70.0)), [0.5, 0.25], atol=1e-9)


def test_world_cell_round_trip_on_offset_grid():
    g = GridGeometry((40, 60), 0.1, (-2.0, 1.0))
    rng = np.random.default_rng(0)
    xy = np.c_[rng.uniform(-2, 4, 100), rng.uniform(1, 5, 100)]
    r, c, inside = g.world_to_index(xy)
    assert inside.all()
    centres = g.pixel_to_world(r, c)
    assert np.all(np.abs(centres - xy) <= 0.05 + 1e-9)


def test_sdf_sign_and_distance():
    occ = np.zeros((41, 41), bool)
    occ[20, 20] = True
    sdf = signed_distance(occ, 0.1)
    assert sdf[20, 20] < 0
    assert sdf[20, 30] == pytest.approx(1.0)
    assert sdf[30, 30] == pytest.approx(math.hypot(1.0, 1.0), rel=1e-6)
    assert signed_distance(np.zeros((5, 5), bool), 0.1).min() > 0


def test_bilinear_interpolates_linear_fields_exactly_and_clamps():
    g = GridGeometry((20, 30), 0.1, (0.0, 0.0))
    rr, cc = np.mgrid[0:20, 0:30]
    xy = g.pixel_to_world(rr, cc)
    field = (2.0 * xy[..., 0] - 3.0 * xy[..., 1]).astype(np.float32)
    pts = np.random.default_rng(0).uniform([0.05, 0.05], [2.95, 1.95], size=(500, 2))
    np.testing.assert_allclose(bilinear(field, g, pts), 2 * pts[:, 0] - 3 * pts[:, 1], atol=1e-4)
    far = bilinear(field, g, np.array([[100.0, -100.0]]))
    assert far[0] == pytest.approx(field[-1, -1])


def test_segment_collision_through_thin_wall_and_shortcut_matches_brute_force():
    occ = np.zeros((121, 121), bool)
    occ[:, 70] = True  # a wall at x = 0.5 m
    g = GridGeometry.centred(121, 0.05)
    sdf = signed_distance(occ, 0.05)
    rng = np.random.default_rng(3)
    p0 = rng.uniform(-2.5, 2.5, (4000, 2)).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, 4000)
    p1 = (p0 + 0.5 * np.c_[np.cos(ang), np.sin(ang)]).astype(np.float32)
    got = segment_collides(sdf, g, p0, p1)
    frac = np.linspace(0, 1, 10)[1:, None, None]
    pts = p0[None] + (p1 - p0)[None] * frac
    expect = (bilinear(sdf, g, pts.transpose(1, 0, 2)) <= 0).any(axis=1)
    np.testing.assert_array_equal(got, expect)
    # A 0.4 m step samples every 4.4 cm and so cannot jump the one-pixel (5 cm) wall.
    crossing = segment_collides(sdf, g, np.array([[0.3, 0.0]], np.float32), np.array([[0.7, 0.0]], np.float32))
    assert crossing[0]


def test_footprint_occupancy_fraction():
    g = GridGeometry.centred(121, 0.05)
    cost = np.zeros((121, 121), np.float32)
    cost[:, 60:] = 1.0  # x >= 0 occupied
    pts = footprint_points(0.5, 0.3, 0.26, 0.05)  # points at x = -0.235 + 0.05 k, off pixel edges
    occ = footprint_occupancy(cost, g, np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), pts)
    assert occ[0] == pytest.approx(0.5, abs=0.05)
    assert occ[1] == 0.0 and occ[2] == 1.0


def test_barn_conversion():
    grid = np.zeros((30, 30), np.int64)
    grid[0] = grid[-1] = 1
    grid[15, 10] = 1
    occ, task = barn_grid_to_map(grid)
    assert occ.occupied.shape == (92, 172)
    assert occ.resolution_m == pytest.approx(0.05)
    assert task.start == (0.0, 0.0, 0.0) and task.goal == (6.5, 0.0)
    # The obstacle cell (15, 10) spans x in [1 + 1.5, 1 + 1.65], rows 45..47 of the field.
    x = 1.0 + 10 * 0.15 + 0.075
    y_top = occ.geometry.pixel_to_world(np.array(1 + 45), np.array(0))[1]
    assert occ.occupied_at(np.array([[x, y_top]]))[0]
    assert not occ.occupied_at(np.array([[0.0, 0.0]]))[0]
    assert occ.occupied[:, 0].all() and occ.occupied[0].all()


def test_barn_loader_rejects_bad_values(tmp_path: Path):
    np.save(tmp_path / "grid_bad.npy", np.full((30, 30), 2))
    with pytest.raises(MapFormatError, match="only 0"):
        load_barn_grid(tmp_path / "grid_bad.npy")
    (tmp_path / "grid_junk.npy").write_bytes(b"not numpy")
    with pytest.raises(MapFormatError, match="grid_junk"):
        load_barn_grid(tmp_path / "grid_junk.npy")


def _write_pgm(path: Path, img: np.ndarray) -> None:
    h, w = img.shape
    path.write_bytes(b"P5\n# comment\n%d %d\n255\n" % (w, h) + img.astype(np.uint8).tobytes())


def test_ros_map_thresholds_negate_and_origin(tmp_path: Path):
    img = np.array([[0, 254, 128], [254, 254, 0]], np.uint8)  # black=occupied, white=free, grey=unknown
    _write_pgm(tmp_path / "m.pgm", img)
    (tmp_path / "map.yaml").write_text(
        "image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    grid = load_ros_map(tmp_path / "map.yaml")
    np.testing.assert_array_equal(grid.occupied, [[True, False, True], [False, False, True]])
    grid2 = load_ros_map(tmp_path / "map.yaml", unknown_is_occupied=False)
    assert not grid2.occupied[0, 2]
    assert grid.geometry.origin_xy_m == (-1.0, 2.0)
    # Lower-left pixel (row 1, col 0) centre is origin + res/2.
    np.testing.assert_allclose(grid.geometry.pixel_to_world(np.array(1), np.array(0)), [-0.75, 2.25])
    (tmp_path / "neg.yaml").write_text("image: m.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nnegate: 1\n")
    neg = load_ros_map(tmp_path / "neg.yaml")
    assert neg.occupied[0, 1] and not neg.occupied[0, 0]


@pytest.mark.parametrize(
    "text, match",
    [
        ("image: m.pgm\nresolution: 0.5\n", "origin"),
        ("image: m.pgm\nresolution: -1\norigin: [0,0,0]\n", "resolution"),
        ("image: m.pgm\nresolution: 0.5\norigin: [0,0,0.3]\n", "yaw"),
        ("image: m.png\nresolution: 0.5\norigin: [0,0,0]\n", "PGM"),
        ("image: m.pgm\nresolution: 0.5\norigin: [0,0,0]\nnegate: 3\n", "negate"),
        ("[1, 2", "cannot parse"),
    ],
)
def test_ros_map_errors_name_the_problem(tmp_path: Path, text: str, match: str):
    _write_pgm(tmp_path / "m.pgm", np.zeros((2, 2), np.uint8))
    (tmp_path / "map.yaml").write_text(text)
    with pytest.raises(MapFormatError, match=match):
        load_ros_map(tmp_path / "map.yaml")


def test_truncated_pgm(tmp_path: Path):
    (tmp_path / "m.pgm").write_bytes(b"P5\n4 4\n255\n\x00\x00")
    (tmp_path / "map.yaml").write_text("image: m.pgm\nresolution: 0.5\norigin: [0,0,0]\n")
    with pytest.raises(MapFormatError, match="truncated"):
        load_ros_map(tmp_path / "map.yaml")


def test_movingai_map(tmp_path: Path):
    (tmp_path / "a.map").write_text("type octile\nheight 3\nwidth 4\nmap\n..@.\nT..G\n.WS.\n")
    grid = load_movingai_map(tmp_path / "a.map", 0.25)
    np.testing.assert_array_equal(grid.occupied, [[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0]])
    assert grid.resolution_m == 0.25
    (tmp_path / "b.map").write_text("type octile\nheight 2\nwidth 4\nmap\n....\n..\n")
    with pytest.raises(MapFormatError, match="row has 2 cells"):
        load_movingai_map(tmp_path / "b.map", 0.25)
    (tmp_path / "c.map").write_text("type octile\nheight 1\nwidth 2\nmap\n.x\n")
    with pytest.raises(MapFormatError, match="unknown terrain"):
        load_movingai_map(tmp_path / "c.map", 0.25)
    with pytest.raises(MapFormatError, match="unknown map format"):
        load_map(tmp_path / "a.bmp")


def test_occupancy_grid_validates_shape():
    with pytest.raises(ValueError, match="shape"):
        OccupancyGrid(np.zeros((3, 3), bool), GridGeometry((4, 4), 0.1))
