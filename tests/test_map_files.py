"""Map files as public benchmarks write them: tolerant PGM, images through Pillow with the ROS
modes, unknown cells kept apart, per-map settings, task and MovingAI scenario files, and the
clearance to obstacle edges."""

import logging
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cfu.maps import (
    GridGeometry,
    MapFormatError,
    MapSettings,
    MapTask,
    OccupancyGrid,
    edge_clearance,
    load_map,
    load_movingai_map,
    load_ros_map,
    map_settings_path,
    read_map,
    read_map_settings,
    read_movingai_scenario,
    read_ros_map,
    read_tasks,
    signed_distance,
    write_tasks,
)

YAML = "image: {image}\nresolution: 0.5\norigin: [0.0, 0.0, 0.0]\n"


def _ros(tmp_path: Path, image: str, extra: str = "") -> Path:
    path = tmp_path / "map.yaml"
    path.write_text(YAML.format(image=image) + extra)
    return path


# -- PGM as map tools write it ----------------------------------------------------------------------


def test_pgm_with_a_trailing_newline_loads_without_a_warning(tmp_path, caplog):
    """The benchmark maps of the issue: 600 x 600 pixels, then a newline."""
    img = np.full((600, 600), 254, np.uint8)
    img[:, 0] = 0
    (tmp_path / "m.pgm").write_bytes(b"P5\n600 600\n255\n" + img.tobytes() + b"\n")
    with caplog.at_level(logging.WARNING):
        grid = load_ros_map(_ros(tmp_path, "m.pgm"))
        (tmp_path / "m.pgm").write_bytes(b"P2\n2 1\n255\n0 254\n\n\r\n")
        ascii_grid = load_ros_map(_ros(tmp_path, "m.pgm"))
    assert grid.occupied.shape == (600, 600) and grid.occupied[:, 0].all() and not grid.occupied[:, 1:].any()
    np.testing.assert_array_equal(ascii_grid.occupied, [[True, False]])
    assert caplog.records == []


def test_pgm_with_data_after_a_complete_pixel_block_loads_with_a_warning(tmp_path, caplog):
    (tmp_path / "m.pgm").write_bytes(b"P5\n2 2\n255\n\x00\xfe\xfe\x00\x00junk")
    with caplog.at_level(logging.WARNING, logger="cfu.map_files"):
        grid = load_ros_map(_ros(tmp_path, "m.pgm"))
    np.testing.assert_array_equal(grid.occupied, [[True, False], [False, True]])
    assert "m.pgm: 5 bytes after the 2x2 pixels ignored" in caplog.text
    caplog.clear()
    (tmp_path / "m.pgm").write_bytes(b"P2\n2 1\n255\n0 254 7\n")
    with caplog.at_level(logging.WARNING, logger="cfu.map_files"):
        np.testing.assert_array_equal(load_ros_map(_ros(tmp_path, "m.pgm")).occupied, [[True, False]])
    assert "1 values after the 2x1 pixels ignored" in caplog.text


def test_pgm_comments_anywhere_in_the_header_and_among_ascii_values(tmp_path):
    (tmp_path / "m.pgm").write_bytes(b"P5 # GIMP\n2# width\n# own line\n1 255# right after maxval\n\x00\xfe")
    np.testing.assert_array_equal(load_ros_map(_ros(tmp_path, "m.pgm")).occupied, [[True, False]])
    (tmp_path / "m.pgm").write_bytes(b"P2\n3 1\n255\n0 # first\n254\n# a line\n0\n")
    np.testing.assert_array_equal(load_ros_map(_ros(tmp_path, "m.pgm")).occupied, [[True, False, True]])


def test_a_pixel_block_that_is_short_or_above_maxval_is_still_refused(tmp_path):
    (tmp_path / "m.pgm").write_bytes(b"P5\n3 3\n255\n" + bytes(7) + b"\n")  # 7 pixels and a newline: not 9 pixels
    with pytest.raises(MapFormatError, match=r"m.pgm: PGM pixel data truncated \(8 of 9 bytes"):
        load_ros_map(_ros(tmp_path, "m.pgm"))
    (tmp_path / "m.pgm").write_bytes(b"P5\n2 1\n100\n\x00\xc8\n")
    with pytest.raises(MapFormatError, match=r"values must lie in 0..100 \(maxval\)"):
        load_ros_map(_ros(tmp_path, "m.pgm"))


# -- images through Pillow and the ROS modes ---------------------------------------------------------


def test_png_grey_palette_and_16_bit_read_like_the_pgm(tmp_path):
    grey = np.array([[0, 254, 128], [254, 254, 0]], np.uint8)  # occupied, free, unknown
    expected_occupied = [[True, False, False], [False, False, True]]
    expected_unknown = [[False, False, True], [False, False, False]]
    Image.fromarray(grey, "L").save(tmp_path / "grey.png")
    Image.fromarray(grey, "L").convert("P").save(tmp_path / "palette.png")
    Image.fromarray(grey.astype(np.uint16) * 257).save(tmp_path / "deep.png")
    Image.fromarray(np.repeat(grey[..., None], 3, axis=-1), "RGB").save(tmp_path / "colour.bmp")
    for name in ("grey.png", "palette.png", "deep.png", "colour.bmp"):
        layers = read_ros_map(_ros(tmp_path, name))
        np.testing.assert_array_equal(layers.occupied, expected_occupied, err_msg=name)
        np.testing.assert_array_equal(layers.unknown, expected_unknown, err_msg=name)
        assert layers.geometry.resolution_m == 0.5
    (tmp_path / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(MapFormatError, match="broken.png: cannot read image"):
        read_ros_map(_ros(tmp_path, "broken.png"))


def test_ros_modes_and_negate_as_map_server_reads_them(tmp_path):
    # Pixels: black, white, mid grey (p = 0.5), near black (p = 0.64 < 0.65), raw 100 and 255.
    values = np.array([[0, 255, 128, 92, 100, 255]], np.uint8)
    alpha = np.array([[255, 255, 255, 255, 255, 0]], np.uint8)
    Image.fromarray(np.stack([values, alpha], axis=-1), "LA").save(tmp_path / "m.png")
    trinary = read_ros_map(_ros(tmp_path, "m.png"))
    # p = 1 - value / 255: 0.5, 0.64 and 0.61 lie between the thresholds. The last pixel is white but
    # transparent: map_server averages alpha in, (3 * 1 + 0) / 4, so p = 0.25: unknown, not free.
    np.testing.assert_array_equal(trinary.occupied, [[True, False, False, False, False, False]])
    np.testing.assert_array_equal(trinary.unknown, [[False, False, True, True, True, True]])
    scale = read_ros_map(_ros(tmp_path, "m.png", "mode: scale\n"))
    # Scale: a cost between the thresholds is a cost below lethal, not unknown; transparency is unknown;
    # p = 0.64 is cost 98 (lethal is 100).
    np.testing.assert_array_equal(scale.occupied, [[True, False, False, False, False, False]])
    np.testing.assert_array_equal(scale.unknown, [[False, False, False, False, False, True]])
    raw = read_ros_map(_ros(tmp_path, "m.png", "mode: raw\n"))
    # Raw: the value itself; 100 * occupied_thresh (65) and up occupied, above 100 unknown.
    np.testing.assert_array_equal(raw.occupied, [[False, False, False, True, True, False]])
    np.testing.assert_array_equal(raw.unknown, [[False, True, True, False, False, True]])
    negated = read_ros_map(_ros(tmp_path, "m.png", "negate: 1\n"))
    np.testing.assert_array_equal(negated.occupied[0, :2], [False, True])


def test_unknown_cells_are_kept_apart_until_the_reader_decides(tmp_path):
    Image.fromarray(np.array([[0, 205, 254]], np.uint8), "L").save(tmp_path / "m.png")
    path = _ros(tmp_path, "m.png")
    layers, task = read_map(path)
    assert task is None and layers.has_unknown
    np.testing.assert_array_equal(layers.grid(unknown_is_occupied=True).occupied, [[True, True, False]])
    np.testing.assert_array_equal(layers.grid(unknown_is_occupied=False).occupied, [[True, False, False]])
    np.testing.assert_array_equal(load_map(path, unknown_is_occupied=False)[0].occupied, [[True, False, False]])
    np.testing.assert_array_equal(load_map(path)[0].occupied, [[True, True, False]])  # the default: unknown is an obstacle


# -- per-map settings --------------------------------------------------------------------------------


def test_map_settings_file_beside_the_map(tmp_path):
    (tmp_path / "arena.map").write_text("type octile\nheight 1\nwidth 2\nmap\n.@\n")
    assert map_settings_path(tmp_path / "arena.map") == tmp_path / "arena.settings.yaml"
    assert read_map_settings(tmp_path / "arena.map", 0.25) == MapSettings(cell_size_m=0.25)  # no file: --cell-size
    assert read_map_settings(tmp_path / "room.yaml", 0.25) == MapSettings()  # a ROS map carries its resolution
    (tmp_path / "arena.settings.yaml").write_text("cell_size_m: 0.5\nunknown: free\nplanner_unknown: occupied\nprior: priors/arena.map\n")
    settings = read_map_settings(tmp_path / "arena.map", 0.25)
    assert settings == MapSettings(cell_size_m=0.5, unknown="free", planner_unknown="occupied", prior=str(tmp_path / "priors" / "arena.map"))


@pytest.mark.parametrize(
    "text, match",
    [
        ("unknown: maybe\n", r"unknown: must be one of \['occupied', 'free'\]"),
        ("cell_size: 0.5\n", "cell_size: unknown key"),
        ("cell_size_m: 0.0\n", "cell_size_m: must be >= 0.0001"),
        ("", "empty configuration"),
    ],
)
def test_map_settings_errors_name_the_file_and_key(tmp_path, text, match):
    (tmp_path / "arena.settings.yaml").write_text(text)
    with pytest.raises(MapFormatError, match=match) as info:
        read_map_settings(tmp_path / "arena.map")
    assert str(tmp_path / "arena.settings.yaml") in str(info.value)


def test_a_cell_size_for_a_map_that_has_its_own_resolution_is_refused(tmp_path):
    (tmp_path / "room.settings.yaml").write_text("cell_size_m: 0.5\n")
    with pytest.raises(MapFormatError, match=r"room.settings.yaml: cell_size_m: only MovingAI .map maps need a cell size"):
        read_map_settings(tmp_path / "room.yaml")


# -- tasks and scenarios -----------------------------------------------------------------------------


def test_task_file_round_trip_with_and_without_goal_heading(tmp_path):
    tasks = [MapTask((1.0, 2.5, 0.123456789), (4.25, -1.0)), MapTask((-3.5, 0.0, -3.0), (0.1, 0.2), goal_yaw=math.pi / 3)]
    write_tasks(tmp_path / "a.tasks", tasks, "two tasks\nfor a test")
    back = read_tasks(tmp_path / "a.tasks")
    assert [(t.start, t.goal, t.goal_yaw) for t in back] == [(t.start, t.goal, t.goal_yaw) for t in tasks]
    (tmp_path / "b.tasks").write_text("# commas too\n1, 2, 0, 3, 4, 1.5  # with a goal heading\n")
    assert read_tasks(tmp_path / "b.tasks")[0].goal_yaw == 1.5


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 2 0 3 4\n1 2 3\n", r"b.tasks:2: expected 'sx sy syaw gx gy \[gyaw\]' \(5 or 6 finite numbers\)"),
        ("1 2 0 3 4 5 6\n", r"b.tasks:1: expected"),
        ("1 2 nan 3 4\n", r"b.tasks:1: expected"),
        ("# only a comment\n", "b.tasks: no task in the file"),
    ],
)
def test_task_file_errors_name_the_line(tmp_path, text, match):
    (tmp_path / "b.tasks").write_text(text)
    with pytest.raises(MapFormatError, match=match):
        read_tasks(tmp_path / "b.tasks")


def test_movingai_scenario_cells_become_metres_with_y_up(tmp_path):
    (tmp_path / "arena.map").write_text("type octile\nheight 3\nwidth 4\nmap\n....\n.@..\n....\n")
    grid = load_movingai_map(tmp_path / "arena.map", 0.5)
    (tmp_path / "arena.map.scen").write_text("version 1\n0\tmaps/arena.map\t4\t3\t0\t0\t3\t2\t3.82842712\n1\tarena.map\t4\t3\t2\t1\t2\t1\t0\n")
    first, same_cell = read_movingai_scenario(tmp_path / "arena.map.scen", grid)
    # Cell (x 0, y 0) is the top-left cell: its centre is (0.25, 1.25) m; cell (3, 2) the bottom-right.
    assert first.start[:2] == pytest.approx((0.25, 1.25)) and first.goal == pytest.approx((1.75, 0.25))
    assert first.start[2] == pytest.approx(math.atan2(-1.0, 1.5)) and first.goal_yaw is None  # facing the goal
    assert same_cell.start == pytest.approx((1.25, 0.75, 0.0))
    assert grid.occupied_at(np.array([[1.25 - 0.5, 0.75]]))[0]  # '@' at x 1, y 1 is where the same conversion says


@pytest.mark.parametrize(
    "text, match",
    [
        ("version 1\n0\tarena.map\t5\t3\t0\t0\t1\t1\t1.4\n", r"arena.map.scen:2: the scenario's map is 5x3 cells, the map is 4x3"),
        ("version 1\n0\tarena.map\t4\t3\t0\t0\t4\t1\t1.4\n", r"arena.map.scen:2: start \(0, 0\) or goal \(4, 1\) lies off"),
        ("version 1\n0\tarena.map\t4\t3\t0\t0\n", r"arena.map.scen:2: expected 'bucket map width height"),
        ("version 2\n", "only version 1"),
        ("version 1\n", "no task in the scenario"),
    ],
)
def test_movingai_scenario_errors_name_the_line(tmp_path, text, match):
    (tmp_path / "arena.map").write_text("type octile\nheight 3\nwidth 4\nmap\n....\n....\n....\n")
    (tmp_path / "arena.map.scen").write_text(text)
    with pytest.raises(MapFormatError, match=match):
        read_movingai_scenario(tmp_path / "arena.map.scen", load_movingai_map(tmp_path / "arena.map", 0.5))


# -- clearance to obstacle edges ---------------------------------------------------------------------


def _brute_edge_clearance(occupied: np.ndarray) -> np.ndarray:
    """Distance [cells] from every free cell centre to every occupied cell's square, the minimum."""
    rows, cols = np.mgrid[0 : occupied.shape[0], 0 : occupied.shape[1]]
    best = np.full(occupied.shape, np.inf)
    for r, c in np.argwhere(occupied):
        best = np.minimum(best, np.hypot(np.maximum(np.abs(rows - r) - 0.5, 0), np.maximum(np.abs(cols - c) - 0.5, 0)))
    return best


def test_edge_clearance_is_the_distance_to_the_nearest_obstacle_edge():
    rng = np.random.default_rng(3)
    for trial in range(30):
        occupied = rng.random((30, 40)) < rng.uniform(0.003, 0.2)
        occupied[rng.integers(30), : rng.integers(1, 40)] = True
        clearance = edge_clearance(occupied, 0.1)
        exact = _brute_edge_clearance(occupied)[~occupied] * 0.1
        assert np.all(clearance[~occupied] >= exact - 1e-5), trial  # never more room than there is ...
        assert np.all(clearance[~occupied] <= exact + 0.005 + 1e-5), trial  # ... and at most 0.05 cell less
        assert np.all(clearance[occupied] < 0)


def test_a_door_half_a_cell_narrower_than_the_centres_say():
    """A 0.5 m door (10 free cells at 0.05 m) between walls: the cell beside its middle is 0.225 m
    from the nearest wall edge, so a 0.25 m robot radius does not fit; centre to centre says 0.25 m."""
    occupied = np.ones((21, 12), bool)
    occupied[:, 1:11] = False  # free columns 1..10: x in [0.05, 0.55]
    grid = OccupancyGrid(occupied, GridGeometry(occupied.shape, 0.05))
    assert grid.sdf[10, 5] == pytest.approx(0.25) and grid.clearance_m[10, 5] == pytest.approx(0.225)
    assert grid.clearance_m[10, 1] == pytest.approx(0.025) and grid.clearance_m[10, 0] == pytest.approx(-0.025)
    # Between cell centres the lookup is exact beside a straight wall, and on the ridge between two
    # walls (the door's middle, x = 0.3 m, 0.25 m from both) it says what the cells beside it have.
    assert grid.clearance_at(np.array([[0.06, 0.5], [0.1, 0.5], [0.3, 0.5]])) == pytest.approx([0.01, 0.05, 0.225], abs=1e-5)
    assert (signed_distance(occupied, 0.05) == grid.sdf).all()  # the SDF itself is unchanged


def test_edge_clearance_without_obstacles_is_a_large_constant():
    assert (edge_clearance(np.zeros((4, 5), bool), 0.1) > 0.5).all()
    assert (edge_clearance(np.ones((4, 5), bool), 0.1) < -0.5).all()
