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
    load_npz,
    load_ros_map,
    save_npz,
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
        ("image: m.png\nresolution: 0.5\norigin: [0,0,0]\n", r"m.png: cannot read image \(\[Errno 2\]"),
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


# ----------------------------------------------------------------------------------------------
# Refusals: every one a MapFormatError naming the file and the field
# ----------------------------------------------------------------------------------------------

GOOD_ROS = {"image": "m.pgm", "resolution": "0.5", "origin": "[-1.0, 2.0, 0.0]"}


def _ros_yaml(path: Path, **fields: str) -> Path:
    """A map.yaml from GOOD_ROS with ``fields`` replaced (value None: key left out)."""
    entries = {**GOOD_ROS, **fields}
    path.write_text("".join(f"{k}: {v}\n" for k, v in entries.items() if v is not None))
    return path


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"resolution": ".nan"}, "'resolution' must be finite"),
        ({"resolution": ".inf"}, "'resolution' must be finite"),
        ({"resolution": "-.inf"}, "'resolution' must be finite"),
        ({"resolution": "0"}, "'resolution' must be a cell size"),
        ({"resolution": "-0.05"}, "'resolution' must be a cell size"),
        ({"resolution": "1.0e-9"}, "'resolution' must be a cell size"),
        ({"resolution": "true"}, "'resolution' must be a number"),
        ({"resolution": "'0.05'"}, "'resolution' must be a number"),
        ({"origin": "[.nan, 0.0, 0.0]"}, r"'origin\[0\]' must be finite"),
        ({"origin": "[0.0, .inf, 0.0]"}, r"'origin\[1\]' must be finite"),
        ({"origin": "[0.0, 0.0, .nan]"}, r"'origin\[2\]' must be finite"),
        ({"origin": "[0.0, 0.0]"}, "'origin' must be a list of 3 numbers"),
        ({"origin": "0.0"}, "'origin' must be a list of 3 numbers"),
        ({"negate": "0.5"}, "'negate' must be 0 or 1"),
        ({"negate": "2"}, "'negate' must be 0 or 1"),
        ({"free_thresh": "-0.1"}, r"'free_thresh' must be in \[0, 1\]"),
        ({"occupied_thresh": "-0.5"}, r"'occupied_thresh' must be in \[0, 1\]"),
        ({"occupied_thresh": "1.5"}, r"'occupied_thresh' must be in \[0, 1\]"),
        ({"occupied_thresh": ".nan"}, "'occupied_thresh' must be finite"),
        ({"occupied_thresh": "0.1", "free_thresh": "0.2"}, "'occupied_thresh' 0.1 must be >= 'free_thresh' 0.2"),
        ({"mode": "binary"}, "unknown 'mode' 'binary'"),
        ({"mode": "3"}, "unknown 'mode' 3"),
        ({"image": "null"}, "'image' must be a file name"),
        ({"resolution": "0.5\nresolution: 0.05"}, "resolution: duplicate key"),
    ],
)
def test_ros_map_yaml_values_are_refused(tmp_path: Path, fields: dict, match: str):
    _write_pgm(tmp_path / "m.pgm", np.zeros((2, 2), np.uint8))
    path = _ros_yaml(tmp_path / "bad_map.yaml", **fields)
    with pytest.raises(MapFormatError, match=match) as info:
        load_ros_map(path)
    assert str(info.value).startswith(f"{path}: ")


def test_ros_map_accepts_the_edges_of_the_valid_ranges(tmp_path: Path):
    _write_pgm(tmp_path / "m.pgm", np.array([[0, 255]], np.uint8))
    path = _ros_yaml(tmp_path / "map.yaml", negate="false", free_thresh="0.0", occupied_thresh="1.0", mode="trinary")
    grid = load_ros_map(path, unknown_is_occupied=False)
    np.testing.assert_array_equal(grid.occupied, [[False, False]])  # p = 1 is not > 1; p = 0 is not < 0 ...
    np.testing.assert_array_equal(load_ros_map(path).occupied, [[True, True]])  # ... so both are unknown


@pytest.mark.parametrize(
    "data, match",
    [
        (b"P5\n3 2\n255\n\x00\x00\x00\x00", r"truncated \(4 of 6 bytes"),
        (b"P5\n2 2\n65535\n\x00\x00\x00\x00\x00\x00", r"truncated \(6 of 8 bytes"),
        (b"P5\n2 2\n100\n\x00\xc8\x00\x00", r"values must lie in 0..100 \(maxval\), found 0..200"),
        (b"P2\n2 2\n255\n0 0 0\n", r"truncated \(3 of 4 values"),
        (b"P2\n2 2\n255\n0 -1 0 0\n", "values must lie in 0..255"),
        (b"P2\n2 2\n255\n0 99999999999999999999999 0 0\n", "bad ASCII PGM pixel value"),
        (b"P2\n0 2\n255\n", "bad PGM size 0x2"),
        (b"P6\n2 2\n255\n", "not a PGM image"),
        (b"P5\n2 2\n", "truncated PGM header"),
    ],
)
def test_bad_pgm_is_refused(tmp_path: Path, data: bytes, match: str):
    (tmp_path / "m.pgm").write_bytes(data)
    with pytest.raises(MapFormatError, match=match) as info:
        load_ros_map(_ros_yaml(tmp_path / "map.yaml"))
    assert str(info.value).startswith(f"{tmp_path / 'm.pgm'}: ")


def test_ascii_and_16_bit_pgm_load(tmp_path: Path):
    (tmp_path / "m.pgm").write_bytes(b"P2\n# c\n3 1\n10\n0 5 10\n")
    np.testing.assert_array_equal(load_ros_map(_ros_yaml(tmp_path / "map.yaml")).occupied, [[True, True, False]])
    (tmp_path / "m.pgm").write_bytes(b"P5\n2 1\n65535\n\xff\xff\x00\x00")
    np.testing.assert_array_equal(load_ros_map(_ros_yaml(tmp_path / "map.yaml")).occupied, [[False, True]])


@pytest.mark.parametrize(
    "text, match",
    [
        ("type octile\nheight 2\nwidth 3\nmap\n...\n...\n...\n", "more map rows than the header's 'height' 2"),
        ("type octile\nheight 4\nwidth 3\nmap\n...\n...\n...\n", "header 'height' is 4, found 3 map rows"),
        ("type octile\nheight 3\nwidth 4\nmap\n...\n...\n...\n", "row has 3 cells, expected 4"),
        ("type octile\nheight 3\nwidth 2\nmap\n...\n...\n...\n", "row has 3 cells, expected 2"),
        ("type octile\nheight 3\nwidth 3\nmap\n...\n\n...\n", "row has 0 cells, expected 3"),
        ("type octile\nheight 0\nwidth 3\nmap\n", "must be >= 1"),
        ("type octile\nheight 3\nheight 2\nwidth 3\nmap\n...\n...\n", "'height' repeated"),
        ("type octile\nheight three\nwidth 3\nmap\n", "integer 'height' and 'width'"),
        ("type octile\nheight 1\nwidth 3\n", "no 'map' line"),
    ],
)
def test_movingai_header_must_match_the_grid_exactly(tmp_path: Path, text: str, match: str):
    (tmp_path / "bad.map").write_text(text)
    with pytest.raises(MapFormatError, match=match) as info:
        load_movingai_map(tmp_path / "bad.map", 0.25)
    assert str(info.value).startswith(str(tmp_path / "bad.map"))


def test_movingai_trailing_blank_lines_are_fine(tmp_path: Path):
    (tmp_path / "a.map").write_text("type octile\nheight 2\nwidth 3\nmap\n@..\n..T\n\n\n")
    grid = load_movingai_map(tmp_path / "a.map", 0.5)
    np.testing.assert_array_equal(grid.occupied, [[1, 0, 0], [0, 0, 1]])
    assert grid.geometry.shape == (2, 3)


@pytest.mark.parametrize("cell", [math.nan, math.inf, 0.0, -0.25, 1e-9])
def test_movingai_cell_size_is_validated(tmp_path: Path, cell: float):
    (tmp_path / "a.map").write_text("type octile\nheight 1\nwidth 1\nmap\n.\n")
    with pytest.raises(MapFormatError, match="'cell_size_m'"):
        load_movingai_map(tmp_path / "a.map", cell)


def _npz_fields(**override):
    occupied = np.zeros((3, 4), bool)
    occupied[0, 1] = occupied[2, 3] = True
    fields = {
        "occupied": np.packbits(occupied, axis=None),
        "shape": np.array([3, 4]),
        "resolution_m": np.array(0.1),
        "origin_xy_m": np.array([1.0, -2.0]),
    }
    fields.update(override)
    return {k: v for k, v in fields.items() if v is not None}, occupied


def test_npz_round_trip_and_unpacked_occupancy(tmp_path: Path):
    fields, occupied = _npz_fields()
    grid = OccupancyGrid(occupied, GridGeometry((3, 4), 0.1, (1.0, -2.0)))
    save_npz(tmp_path / "a.npz", grid, start=np.array([1.0, 2.0, 0.5]), goal=np.array([3.0, 4.0]))
    loaded, task = load_map(tmp_path / "a.npz")
    np.testing.assert_array_equal(loaded.occupied, occupied)
    assert loaded.geometry == grid.geometry and task.start == (1.0, 2.0, 0.5) and task.goal == (3.0, 4.0)
    for unpacked in (occupied, occupied.astype(np.uint8)):
        np.savez(tmp_path / "b.npz", **{**fields, "occupied": unpacked})
        np.testing.assert_array_equal(load_npz(tmp_path / "b.npz")[0].occupied, occupied)


@pytest.mark.parametrize(
    "override, match",
    [
        ({"resolution_m": np.array(-1.0)}, "'resolution_m' must be a cell size"),
        ({"resolution_m": np.array(0.0)}, "'resolution_m' must be a cell size"),
        ({"resolution_m": np.array(np.nan)}, "'resolution_m' must be finite"),
        ({"resolution_m": np.array(np.inf)}, "'resolution_m' must be finite"),
        ({"resolution_m": np.array([0.1, 0.2])}, "'resolution_m' must be a number"),
        ({"resolution_m": np.array("0.1")}, "'resolution_m' must be a number"),
        ({"origin_xy_m": np.array([np.nan, 0.0])}, r"'origin_xy_m\[0\]' must be finite"),
        ({"origin_xy_m": np.array([0.0, -np.inf])}, r"'origin_xy_m\[1\]' must be finite"),
        ({"origin_xy_m": np.array([0.0, 0.0, 0.0])}, "'origin_xy_m' must be a list of 2 numbers"),
        ({"shape": np.array([3.0, 4.0])}, "'shape' must be two positive integers"),
        ({"shape": np.array([0, 4])}, "'shape' must be two positive integers"),
        ({"shape": np.array([3, 4, 1])}, "'shape' must be two positive integers"),
        ({"shape": np.array([30, 40])}, "packed bits must be 150 uint8 bytes"),
        ({"shape": np.array([1, 4])}, "packed bits must be 1 uint8 bytes"),
        ({"occupied": np.zeros((4, 3), bool)}, r"'occupied' has shape \(4, 3\), 'shape' says \(3, 4\)"),
        ({"occupied": np.full((3, 4), 2)}, "'occupied' must be boolean"),
        ({"occupied": np.full((3, 4), 0.5)}, "'occupied' must be boolean"),
        ({"occupied": np.zeros((3, 4, 1), bool)}, "'occupied' has shape"),
        ({"occupied": None}, r"missing \['occupied'\]"),
        ({"resolution_m": None}, r"missing \['resolution_m'\]"),
    ],
)
def test_npz_geometry_is_validated(tmp_path: Path, override: dict, match: str):
    fields, _ = _npz_fields(**override)
    np.savez(tmp_path / "bad.npz", **fields)
    with pytest.raises(MapFormatError, match=match) as info:
        load_map(tmp_path / "bad.npz")
    assert str(info.value).startswith(f"{tmp_path / 'bad.npz'}: ")


def test_npz_task_and_file_kind_are_validated(tmp_path: Path):
    fields, _ = _npz_fields(start=np.array([0.0, np.nan, 0.0]), goal=np.array([1.0, 1.0]))
    np.savez(tmp_path / "task.npz", **fields)
    with pytest.raises(MapFormatError, match=r"'start\[1\]' must be finite"):
        load_map(tmp_path / "task.npz")
    np.save(tmp_path / "array.npy", np.zeros(3))
    (tmp_path / "array.npy").rename(tmp_path / "array.npz")
    with pytest.raises(MapFormatError, match="array.npz: cannot read as .npz"):
        load_npz(tmp_path / "array.npz")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(MapFormatError, match="junk.npz: cannot read as .npz"):
        load_npz(tmp_path / "junk.npz")
