"""Map files: ROS map_server ``map.yaml`` + PGM/PNG images, MovingAI ``.map`` and ``.scen``, BARN
``grid_*.npy``, ``.npz`` grids, task files and a map's settings file, read into (and written from)
the grids of :mod:`cfu.grid`.

Every reader checks its file as strictly as a configuration and raises :class:`MapFormatError`
naming the file (and line or key) and what is wrong. The formats are apart from the grid because
they are another job: they run once, when a map is loaded, and grow with every format a user brings
(nav2_map_server's ``map_io`` beside the map it serves), while the grid and its fields are the
per-cycle hot path. :func:`read_map` / :func:`load_map` pick the reader by the file's extension.
:mod:`cfu.maps` re-exports everything here.
"""

from __future__ import annotations

import logging
import math
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .configuration import ConfigError, load_yaml, read_yaml
from .grid import GridGeometry, MapLayers, MapTask, OccupancyGrid

log = logging.getLogger(__name__)

__all__ = [
    "MapFormatError",
    "MIN_RESOLUTION_M",
    "MapSettings",
    "UNKNOWN_RULES",
    "SETTINGS_SUFFIX",
    "map_settings_path",
    "read_map_settings",
    "save_ros_map",
    "write_tasks",
    "read_tasks",
    "barn_grid_to_map",
    "load_barn_grid",
    "read_ros_map",
    "load_ros_map",
    "load_movingai_map",
    "read_movingai_scenario",
    "read_map",
    "load_map",
    "save_npz",
    "load_npz",
    "BARN_CELL_M",
    "BarnConversion",
    "MOVINGAI_FREE",
    "MOVINGAI_BLOCKED",
    "NPZ_GRID_KEYS",
]


class MapFormatError(ValueError):
    """A map file is malformed; the message names the file and what is wrong."""



BARN_CELL_M = 0.15


@dataclass(frozen=True)
class BarnConversion:
    """How a 30 x 30 BARN grid becomes a navigation map (the C-Free-Uniform authors' choices)."""

    upsample: int = 3  # 0.15 m -> 0.05 m, nearest
    pad_m: float = 2.0  # free space added left and right
    border_cells: int = 1  # obstacle border around everything
    goal_ahead_m: float = 6.5  # start (0, 0, 0), goal straight ahead

    def field_bounds_m(self, grid_shape: tuple[int, int]) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` of the obstacle field between the walls of the first and last row."""
        rows, cols = grid_shape
        half_h = rows * BARN_CELL_M / 2.0
        x0 = self.pad_m / 2.0
        return (x0, x0 + cols * BARN_CELL_M, -half_h + BARN_CELL_M, half_h - BARN_CELL_M)


def barn_grid_to_map(grid: np.ndarray, conversion: BarnConversion = BarnConversion()) -> tuple[OccupancyGrid, MapTask]:
    """Upsample, pad and border a BARN grid (1 = obstacle, ``[row, col]``, robot travels +col).

    The world frame puts the start at the origin facing +x, 1 m before the obstacle field
    (the centre of the left pad), and the goal ``goal_ahead_m`` ahead, 1 m past the field's far
    edge: the two pads are symmetric around the field.
    """
    grid = np.asarray(grid)
    if grid.ndim != 2 or grid.size == 0:
        raise MapFormatError(f"BARN grid must be a non-empty 2-D array, got shape {grid.shape}")
    if not np.isin(np.unique(grid), (0, 1)).all():
        raise MapFormatError("BARN grid must contain only 0 (free) and 1 (obstacle)")
    up = conversion.upsample
    res = BARN_CELL_M / up
    fine = np.kron(grid.astype(bool), np.ones((up, up), dtype=bool))
    pad = int(round(conversion.pad_m / res))
    fine = np.pad(fine, ((0, 0), (pad, pad)), constant_values=False)
    b = conversion.border_cells
    fine = np.pad(fine, ((b, b), (b, b)), constant_values=True)
    h, w = fine.shape
    # Start at the centre of the left pad; the field spans x in [pad/2, pad/2 + field_w].
    x_left_interior = -conversion.pad_m / 2.0
    origin = (x_left_interior - b * res, -h * res / 2.0)
    occ = OccupancyGrid(fine, GridGeometry((h, w), res, origin))
    return occ, MapTask(start=(0.0, 0.0, 0.0), goal=(conversion.goal_ahead_m, 0.0), name="barn")


def load_barn_grid(path: str | Path, conversion: BarnConversion = BarnConversion()) -> tuple[OccupancyGrid, MapTask]:
    """Load a BARN ``grid_*.npy`` and convert it as the authors did."""
    path = Path(path)
    try:
        grid = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise MapFormatError(f"{path}: cannot read as a .npy array ({exc})") from exc
    try:
        occ, task = barn_grid_to_map(grid, conversion)
    except MapFormatError as exc:
        raise MapFormatError(f"{path}: {exc}") from exc
    return occ, MapTask(task.start, task.goal, name=path.stem)


# A cell smaller than this is a units mistake (mm for m), and 1/resolution would overflow lookups.
MIN_RESOLUTION_M = 1e-4


def _real(value: object, path: Path, name: str) -> float:
    """``value`` (a YAML number or a 0-d numeric array) as a finite float; bools and text refused."""
    arr = np.asarray(value)  # bool, str, None and ints beyond int64 get a non-numeric dtype
    if arr.dtype.kind not in "iuf" or arr.ndim != 0:
        raise MapFormatError(f"{path}: '{name}' must be a number, got {value!r}")
    number = float(arr)
    if not math.isfinite(number):
        raise MapFormatError(f"{path}: '{name}' must be finite, got {number}")
    return number


def _reals(values: object, path: Path, name: str, count: int) -> list[float]:
    """A list (or 1-D array) of exactly ``count`` finite numbers."""
    if isinstance(values, np.ndarray) and values.ndim == 1:
        values = list(values)
    if not isinstance(values, (list, tuple)) or len(values) != count:
        raise MapFormatError(f"{path}: '{name}' must be a list of {count} numbers, got {values!r}")
    return [_real(v, path, f"{name}[{i}]") for i, v in enumerate(values)]


def _resolution(value: object, path: Path, name: str) -> float:
    """A cell size in metres: finite and at least :data:`MIN_RESOLUTION_M`."""
    resolution = _real(value, path, name)
    if resolution < MIN_RESOLUTION_M:
        raise MapFormatError(f"{path}: '{name}' must be a cell size >= {MIN_RESOLUTION_M} m (> 0), got {resolution}")
    return resolution


_PGM_COMMENT = re.compile(rb"#[^\r\n]*")


def _read_pgm(path: Path) -> np.ndarray:
    """Read a binary (P5) or ASCII (P2) PGM, 8 or 16 bit, into an ``(H, W)`` array of 0..255 floats.

    ``#`` comments may stand anywhere in the header (and, in a P2 file, among the values, as
    netpbm allows). The pixel block must be complete and no value above ``maxval``: a short block
    or a wrong maxval means a broken file. What follows a complete block is ignored: whitespace
    (the trailing newline many map tools write) silently, anything else with a logged warning.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MapFormatError(f"{path}: cannot read image ({exc})") from exc
    tokens: list[bytes] = []
    pos = 0
    # Header: magic, width, height, maxval, with '#' comments, then one whitespace byte.
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if pos < len(data) and data[pos : pos + 1] == b"#":
            while pos < len(data) and data[pos : pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos : pos + 1].isspace() and data[pos : pos + 1] != b"#":
            pos += 1
        if start == pos:
            raise MapFormatError(f"{path}: truncated PGM header")
        tokens.append(data[start:pos])
    magic = tokens[0]
    if magic not in (b"P5", b"P2"):
        raise MapFormatError(f"{path}: not a PGM image (magic {magic!r}; only P5/P2 are supported)")
    try:
        width, height, maxval = (int(t) for t in tokens[1:4])
    except ValueError as exc:
        raise MapFormatError(f"{path}: bad PGM header values {tokens[1:4]!r}") from exc
    if width <= 0 or height <= 0 or not 0 < maxval < 65536:
        raise MapFormatError(f"{path}: bad PGM size {width}x{height} or maxval {maxval}")
    count = width * height
    if data[pos : pos + 1] == b"#":  # a comment right after maxval ends at the delimiting newline
        while pos < len(data) and data[pos : pos + 1] not in (b"\n", b"\r"):
            pos += 1
    if magic == b"P5":
        pos += 1
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype("u1")
        need = count * dtype.itemsize
        have = len(data) - pos
        if have < need:
            raise MapFormatError(f"{path}: PGM pixel data truncated ({have} of {need} bytes for {width}x{height})")
        if data[pos + need :].strip():
            log.warning("%s: %d bytes after the %dx%d pixels ignored (wrong size in the header?)", path, have - need, width, height)
        pixels = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
    else:
        values = _PGM_COMMENT.sub(b" ", data[pos:]).split()
        if len(values) < count:
            raise MapFormatError(f"{path}: PGM pixel data truncated ({len(values)} of {count} values for {width}x{height})")
        try:
            pixels = np.array(values[:count], dtype=np.int64)
        except (ValueError, OverflowError) as exc:
            raise MapFormatError(f"{path}: bad ASCII PGM pixel value") from exc
        if len(values) > count:
            log.warning("%s: %d values after the %dx%d pixels ignored (wrong size in the header?)", path, len(values) - count, width, height)
    if pixels.min() < 0 or pixels.max() > maxval:
        raise MapFormatError(f"{path}: PGM pixel values must lie in 0..{maxval} (maxval), found {pixels.min()}..{pixels.max()}")
    return pixels.reshape(height, width).astype(np.float64) * (255.0 / maxval)


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """A map image as ``(shade, alpha)``: the mean of its colour channels and its opacity, both
    ``(H, W)`` in [0, 1] (alpha None without an alpha channel). PGM by :func:`_read_pgm`; PNG,
    BMP, TIFF and the rest by Pillow (8 or 16 bit, grey, palette or colour)."""
    if path.suffix.lower() == ".pgm":
        return _read_pgm(path) / 255.0, None
    try:
        from PIL import Image
    except ImportError as exc:  # a base dependency; only a broken install lacks it
        raise MapFormatError(f"{path}: reading a {path.suffix} map image needs Pillow (pip install pillow)") from exc
    try:
        with Image.open(path) as img:
            img.load()
            mode = img.mode
            if mode in ("1", "P", "PA", "La", "RGBa", "CMYK", "YCbCr", "LAB", "HSV"):
                has_alpha = mode in ("PA", "La", "RGBa") or "transparency" in img.info
                img = img.convert("RGBA" if has_alpha else ("L" if mode == "1" else "RGB"))
                mode = img.mode
            if mode.startswith("I"):  # 16-bit grey ("I;16", "I;16B") or its 32-bit container "I"
                return np.clip(np.asarray(img, dtype=np.float64) / 65535.0, 0.0, 1.0), None
            if mode not in ("L", "LA", "RGB", "RGBA"):
                raise MapFormatError(f"{path}: unsupported image mode {mode!r} (use a grey or colour image)")
            pixels = np.asarray(img, dtype=np.float64) / 255.0
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise MapFormatError(f"{path}: cannot read image ({exc})") from exc
    if pixels.ndim == 2:
        return pixels, None
    colour, alpha = (pixels[..., :-1], pixels[..., -1]) if mode in ("LA", "RGBA") else (pixels, None)
    return colour.mean(axis=-1), alpha


def _threshold(meta: Mapping[str, object], key: str, default: float, path: Path) -> float:
    value = _real(meta.get(key, default), path, key)
    if not 0.0 <= value <= 1.0:
        raise MapFormatError(f"{path}: '{key}' must be in [0, 1], got {value}")
    return value


def _ros_cells(shade: np.ndarray, alpha: np.ndarray | None, mode: str, negate: bool, occ_th: float, free_th: float) -> tuple[np.ndarray, np.ndarray]:
    """``(occupied, unknown)`` of a map image as ROS 2 map_server (``map_io``) reads it, then as
    Nav2's static layer takes it (a cell is an obstacle at cost 100, unknown at -1):

    * ``trinary``: ``p = 1 - shade`` (``shade`` when negated; the alpha channel, if any, averaged
      in as a fourth channel, as map_server does); ``p > occupied_thresh`` occupied, ``p <
      free_thresh`` free, unknown between.
    * ``scale``: a pixel that is not opaque is unknown; ``p > occupied_thresh`` (or a scaled cost
      that rounds to 100) occupied; everything else free (a cost below lethal).
    * ``raw``: the value ``round(255 shade)`` itself; above 100 unknown (255 is -1 in ROS), at
      least ``100 occupied_thresh`` occupied, free below; ``negate`` does not apply.
    """
    if mode == "raw":
        value = np.rint(shade * 255.0)
        unknown = value > 100.0
        return (value >= occ_th * 100.0) & ~unknown, unknown
    if mode == "trinary" and alpha is not None:
        shade = (3.0 * shade + alpha) / 4.0
    p = shade if negate else 1.0 - shade
    occupied = p > occ_th
    if mode == "trinary":
        return occupied, (p >= free_th) & ~occupied
    unknown = alpha < 1.0 if alpha is not None else np.zeros(p.shape, dtype=bool)
    span = occ_th - free_th
    scaled = np.rint((p - free_th) / span * 100.0) if span > 0 else np.zeros_like(p)
    occupied = (occupied | ((p >= free_th) & (scaled >= 100.0))) & ~unknown
    return occupied, unknown


def read_ros_map(yaml_path: str | Path) -> MapLayers:
    """Read a ROS map_server ``map.yaml`` and its image (PGM, or PNG and the other formats Pillow
    reads), honouring ``mode``, ``negate``, the thresholds and ``origin`` (:func:`_ros_cells`).

    The YAML is read as strictly as a configuration (:func:`cfu.configuration.read_yaml`: no
    duplicated keys, no aliases).
    """
    yaml_path = Path(yaml_path)
    try:
        meta = read_yaml(yaml_path)
    except ConfigError as exc:
        raise MapFormatError(f"{yaml_path}: cannot parse ({exc.detail})") from exc
    if not isinstance(meta, dict):
        raise MapFormatError(f"{yaml_path}: expected a mapping of map_server keys")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapFormatError(f"{yaml_path}: missing key '{key}'")
    resolution = _resolution(meta["resolution"], yaml_path, "resolution")
    origin = _reals(meta["origin"], yaml_path, "origin", 3)
    if abs(origin[2]) > 1e-9:
        raise MapFormatError(f"{yaml_path}: 'origin' yaw {origin[2]} is not supported (only 0)")
    negate = meta.get("negate", 0)
    if type(negate) not in (int, bool) or negate not in (0, 1):
        raise MapFormatError(f"{yaml_path}: 'negate' must be 0 or 1, got {negate!r}")
    occ_th = _threshold(meta, "occupied_thresh", 0.65, yaml_path)
    free_th = _threshold(meta, "free_thresh", 0.196, yaml_path)
    if occ_th < free_th:
        raise MapFormatError(f"{yaml_path}: 'occupied_thresh' {occ_th} must be >= 'free_thresh' {free_th}")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise MapFormatError(f"{yaml_path}: unknown 'mode' {mode!r} (trinary, scale or raw)")
    if not isinstance(meta["image"], str) or not meta["image"]:
        raise MapFormatError(f"{yaml_path}: 'image' must be a file name, got {meta['image']!r}")
    image = Path(meta["image"])
    if not image.is_absolute():
        image = yaml_path.parent / image
    shade, alpha = _read_image(image)
    occupied, unknown = _ros_cells(shade, alpha, mode, bool(negate), occ_th, free_th)
    return MapLayers(occupied, unknown, GridGeometry(occupied.shape, resolution, (origin[0], origin[1])))


def load_ros_map(yaml_path: str | Path, unknown_is_occupied: bool = True) -> OccupancyGrid:
    """A ROS map (:func:`read_ros_map`) as an occupancy grid; unknown cells are obstacles by
    default (the robot must not drive into space nobody has seen)."""
    return read_ros_map(yaml_path).grid(unknown_is_occupied)


def save_ros_map(yaml_path: str | Path, grid: OccupancyGrid) -> Path:
    """Write ``grid`` as a ROS map_server map: ``<name>.yaml`` and ``<name>.pgm`` (binary P5,
    0 = occupied, 254 = free, trinary thresholds). Returns the YAML's path."""
    yaml_path = Path(yaml_path)
    pgm = yaml_path.with_suffix(".pgm")
    h, w = grid.occupied.shape
    pixels = np.where(grid.occupied, 0, 254).astype(np.uint8)
    pgm.write_bytes(f"P5\n# cfu-onboard\n{w} {h}\n255\n".encode() + pixels.tobytes())
    ox, oy = grid.geometry.origin_xy_m
    yaml_path.write_text(
        f"image: {pgm.name}\nmode: trinary\nresolution: {grid.resolution_m:.6g}\norigin: [{ox:.6g}, {oy:.6g}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    return yaml_path


def write_tasks(path: str | Path, tasks: list[MapTask], comment: str = "") -> None:
    """A task file (``docs/tasks.md``): one line ``sx sy syaw gx gy [gyaw]`` per task [m, rad, map
    frame], in full float precision; ``comment`` (lines) goes on top."""
    lines = [f"# {c}" for c in comment.splitlines()] + ["# sx sy syaw gx gy [gyaw]  (m, m, rad, m, m, rad; map frame)"]
    for t in tasks:
        values = (*t.start, *t.goal) + (() if t.goal_yaw is None else (t.goal_yaw,))
        lines.append(" ".join(repr(float(v)) for v in values))
    Path(path).write_text("\n".join(lines) + "\n")


def read_tasks(path: str | Path) -> list[MapTask]:
    """Tasks from a task file (``docs/tasks.md``): ``sx sy syaw gx gy [gyaw]`` per line, spaces or
    commas between; ``#`` starts a comment; blank lines are skipped. Errors name the file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFormatError(f"{path}: cannot read the task file ({exc})") from exc
    tasks = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            vals = [float(v) for v in line.replace(",", " ").split()]
        except ValueError:
            vals = []
        if len(vals) not in (5, 6) or not all(math.isfinite(v) for v in vals):
            raise MapFormatError(f"{path}:{n}: expected 'sx sy syaw gx gy [gyaw]' (5 or 6 finite numbers), got {line!r}")
        goal_yaw = vals[5] if len(vals) == 6 else None
        tasks.append(MapTask((vals[0], vals[1], vals[2]), (vals[3], vals[4]), f"{path.name}:{n}", goal_yaw))
    if not tasks:
        raise MapFormatError(f"{path}: no task in the file")
    return tasks


def read_movingai_scenario(path: str | Path, grid: OccupancyGrid) -> list[MapTask]:
    """Tasks of a MovingAI scenario (``.scen``, version 1) on its map ``grid`` (as
    :func:`load_movingai_map` loaded it): per line ``bucket map width height sx sy gx gy optimal``,
    cells counted from the top-left corner, converted to the centres of those cells in metres (y
    up). A scenario has no headings: the start faces the goal, any goal heading is an arrival.
    The map's size must match the scenario's ``width`` and ``height``."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFormatError(f"{path}: cannot read ({exc})") from exc
    h, w = grid.geometry.shape
    tasks = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        if line.split()[0].lower() == "version":
            if line.split()[1:] not in (["1"], ["1.0"]):
                raise MapFormatError(f"{path}:{n}: scenario {line.strip()!r} is not supported (only version 1)")
            continue
        parts = line.split("\t") if "\t" in line else line.split()
        try:
            width, height, sx, sy, gx, gy = (int(v) for v in parts[2:8])
        except ValueError:
            parts = []
        if len(parts) != 9:
            raise MapFormatError(f"{path}:{n}: expected 'bucket map width height start_x start_y goal_x goal_y optimal_length', got {line.strip()!r}")
        if (width, height) != (w, h):
            raise MapFormatError(f"{path}:{n}: the scenario's map is {width}x{height} cells, the map is {w}x{h} (another map's scenario?)")
        if not (0 <= sx < w and 0 <= gx < w and 0 <= sy < h and 0 <= gy < h):
            raise MapFormatError(f"{path}:{n}: start ({sx}, {sy}) or goal ({gx}, {gy}) lies off the {w}x{h} map")
        start, goal = grid.geometry.pixel_to_world(np.array([sy, gy]), np.array([sx, gx]))
        heading = math.atan2(goal[1] - start[1], goal[0] - start[0]) if (sx, sy) != (gx, gy) else 0.0
        tasks.append(MapTask((float(start[0]), float(start[1]), heading), (float(goal[0]), float(goal[1])), f"{path.name}:{n}"))
    if not tasks:
        raise MapFormatError(f"{path}: no task in the scenario")
    return tasks


MOVINGAI_FREE = frozenset(".GS")
MOVINGAI_BLOCKED = frozenset("@OTW")


def _movingai_header(lines: list[str], path: Path) -> tuple[int, int, int]:
    """``(height, width, index of the 'map' line)`` from a MovingAI header."""
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip().lower() != "map":
        parts = lines[i].split()
        if len(parts) == 2:
            name = parts[0].lower()
            if name in header:
                raise MapFormatError(f"{path}:{i + 1}: header line '{name}' repeated")
            header[name] = parts[1]
        elif parts:
            raise MapFormatError(f"{path}:{i + 1}: bad header line {lines[i]!r}")
        i += 1
    if i == len(lines):
        raise MapFormatError(f"{path}: no 'map' line")
    try:
        height, width = int(header["height"]), int(header["width"])
    except (KeyError, ValueError) as exc:
        raise MapFormatError(f"{path}: header needs integer 'height' and 'width'") from exc
    if height < 1 or width < 1:
        raise MapFormatError(f"{path}: header 'height' {height} and 'width' {width} must be >= 1")
    return height, width, i


def load_movingai_map(path: str | Path, cell_size_m: float) -> OccupancyGrid:
    """Load a MovingAI benchmark ``.map`` (octile): '.', 'G', 'S' passable; '@', 'O', 'T', 'W' not.

    The grid must be exactly the header's ``height`` rows of ``width`` cells (trailing blank
    lines aside): a header that disagrees with its rows means a truncated or spliced file.
    """
    path = Path(path)
    cell_size_m = _resolution(cell_size_m, path, "cell_size_m")
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise MapFormatError(f"{path}: cannot read ({exc})") from exc
    height, width, i = _movingai_header(lines, path)
    first = i + 1  # index of the first map row
    rows = lines[first : first + height]
    if len(rows) != height:
        raise MapFormatError(f"{path}: header 'height' is {height}, found {len(rows)} map rows")
    extra = [n for n, ln in enumerate(lines[first + height :], start=first + height) if ln.strip()]
    if extra:
        raise MapFormatError(f"{path}:{extra[0] + 1}: more map rows than the header's 'height' {height}")
    for r, row in enumerate(rows):
        if len(row) != width:
            raise MapFormatError(f"{path}:{first + r + 1}: row has {len(row)} cells, expected {width}")
        bad = set(row) - MOVINGAI_FREE - MOVINGAI_BLOCKED
        if bad:
            raise MapFormatError(f"{path}:{first + r + 1}: unknown terrain {sorted(bad)!r}")
    occ = np.isin(np.array(list("".join(rows))), sorted(MOVINGAI_BLOCKED))
    return OccupancyGrid(occ.reshape(height, width), GridGeometry((height, width), cell_size_m, (0.0, 0.0)))


def save_npz(path: str | Path, grid: OccupancyGrid, **extra: np.ndarray) -> None:
    """Save a grid (and optional arrays) as a compressed ``.npz``."""
    np.savez_compressed(
        path,
        occupied=np.packbits(grid.occupied, axis=None),
        shape=np.array(grid.geometry.shape),
        resolution_m=np.array(grid.geometry.resolution_m),
        origin_xy_m=np.array(grid.geometry.origin_xy_m),
        **extra,  # type: ignore[arg-type]  # numpy's stub matches a **dict against its allow_pickle flag
    )


NPZ_GRID_KEYS = ("occupied", "shape", "resolution_m", "origin_xy_m")


def _npz_shape(value: np.ndarray, path: Path) -> tuple[int, int]:
    if value.dtype.kind not in "iu" or value.shape != (2,) or (value < 1).any():
        raise MapFormatError(f"{path}: 'shape' must be two positive integers (rows, cols), got {value!r}")
    return int(value[0]), int(value[1])


def _npz_occupancy(value: np.ndarray, shape: tuple[int, int], path: Path) -> np.ndarray:
    """The occupancy as ``(H, W)`` bool: packed bits as :func:`save_npz` writes them, or a 2-D 0/1 array."""
    cells = shape[0] * shape[1]
    if value.ndim == 1:  # np.packbits(..., axis=None)
        if value.dtype != np.uint8 or value.size != -(-cells // 8):
            raise MapFormatError(
                f"{path}: 'occupied' packed bits must be {-(-cells // 8)} uint8 bytes for shape {shape}, "
                f"got {value.size} {value.dtype}"
            )
        return np.unpackbits(value)[:cells].reshape(shape).astype(bool)
    if value.shape != shape:
        raise MapFormatError(f"{path}: 'occupied' has shape {value.shape}, 'shape' says {shape}")
    if value.dtype != bool and (value.dtype.kind not in "iu" or not np.isin(value, (0, 1)).all()):
        raise MapFormatError(f"{path}: 'occupied' must be boolean (or 0/1 integers), got {value.dtype}")
    return value.astype(bool)


def load_npz(path: str | Path) -> tuple[OccupancyGrid, dict[str, np.ndarray]]:
    """Inverse of :func:`save_npz`; returns the grid and the extra arrays. The geometry is validated."""
    path = Path(path)
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):  # a .npy under a .npz name
            raise ValueError("a single array, not an archive of named arrays")
        with archive:
            data = {k: archive[k] for k in archive.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise MapFormatError(f"{path}: cannot read as .npz ({exc})") from exc
    missing = [k for k in NPZ_GRID_KEYS if k not in data]
    if missing:
        raise MapFormatError(f"{path}: not a saved occupancy grid (missing {missing})")
    shape = _npz_shape(data.pop("shape"), path)
    resolution = _resolution(data.pop("resolution_m"), path, "resolution_m")
    origin = _reals(data.pop("origin_xy_m"), path, "origin_xy_m", 2)
    occupied = _npz_occupancy(data.pop("occupied"), shape, path)
    return OccupancyGrid(occupied, GridGeometry(shape, resolution, (origin[0], origin[1]))), data


UNKNOWN_RULES = ("occupied", "free")
#: A map's settings file: ``<stem>.settings.yaml`` beside ``<stem>.yaml`` / ``.map`` / ``.npz``.
SETTINGS_SUFFIX = ".settings.yaml"


@dataclass(frozen=True)
class MapSettings:
    """How a map file becomes the simulated world and the robot's prior map: the keys of its
    settings file (:data:`SETTINGS_SUFFIX`, ``docs/tasks.md``), all optional.

    The world is what the car collides with and its LiDAR sees; the prior is the map its global
    planner routes on (``prior``: another map file in the same map frame, relative to the settings
    file; default: the map itself). Unknown cells (ROS map images) are obstacles in the world and
    free for the planner by default, as Nav2 plans through unknown space (``allow_unknown``).
    """

    cell_size_m: float | None = field(default=None, metadata={"range": (MIN_RESOLUTION_M, None)})  # MovingAI .map files
    unknown: str = field(default="occupied", metadata={"choices": UNKNOWN_RULES})  # the world's unknown cells
    planner_unknown: str = field(default="free", metadata={"choices": UNKNOWN_RULES})  # the prior's unknown cells
    prior: str | None = None  # the planner's map file (resolved to a path when read)


def map_settings_path(map_path: str | Path) -> Path:
    """Where a map's settings file is: ``<folder>/<stem>.settings.yaml``."""
    map_path = Path(map_path)
    return map_path.with_name(map_path.stem + SETTINGS_SUFFIX)


def read_map_settings(map_path: str | Path, default_cell_size_m: float | None = None) -> MapSettings:
    """The settings of the map at ``map_path`` (defaults without a settings file), with ``prior``
    resolved to a path; ``default_cell_size_m`` (``--cell-size``) for a MovingAI map (or prior)
    whose settings give none. Errors name the settings file and the key."""
    map_path = Path(map_path)
    path = map_settings_path(map_path)
    settings = MapSettings()
    if path.exists():
        try:
            settings = load_yaml(path, MapSettings)
        except ConfigError as exc:
            raise MapFormatError(str(exc)) from exc
        if settings.prior is not None:
            prior = Path(settings.prior)
            settings = replace(settings, prior=str(prior if prior.is_absolute() else path.parent / prior))
    movingai = map_path.suffix.lower() == ".map" or (settings.prior is not None and Path(settings.prior).suffix.lower() == ".map")
    if settings.cell_size_m is not None and not movingai:
        raise MapFormatError(f"{path}: cell_size_m: only MovingAI .map maps need a cell size ({map_path.name} carries its resolution)")
    if settings.cell_size_m is None and movingai:
        settings = replace(settings, cell_size_m=default_cell_size_m)
    return settings


def read_map(path: str | Path, cell_size_m: float | None = None) -> tuple[MapLayers, MapTask | None]:
    """Read any supported map by its extension: ``.yaml`` (ROS), ``.npy`` (BARN), ``.map``
    (MovingAI, with ``cell_size_m``), ``.npz``; its cells and the task it carries (if any)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return read_ros_map(path), None
    task: MapTask | None
    if suffix == ".npy":
        grid, task = load_barn_grid(path)
        return MapLayers.known(grid), task
    if suffix == ".map":
        if cell_size_m is None:
            raise MapFormatError(
                f"{path}: a MovingAI map needs a cell size: 'cell_size_m' in {map_settings_path(path).name}, or --cell-size on the command line"
            )
        return MapLayers.known(load_movingai_map(path, cell_size_m)), None
    if suffix == ".npz":
        grid, extra = load_npz(path)
        task = None
        if "start" in extra and "goal" in extra:
            start = _reals(extra["start"], path, "start", 3)
            goal = _reals(extra["goal"], path, "goal", 2)
            task = MapTask((start[0], start[1], start[2]), (goal[0], goal[1]), path.stem)
        return MapLayers.known(grid), task
    raise MapFormatError(f"{path}: unknown map format '{suffix}' (use .yaml, .npy, .map or .npz)")


def load_map(path: str | Path, cell_size_m: float | None = None, unknown_is_occupied: bool = True) -> tuple[OccupancyGrid, MapTask | None]:
    """:func:`read_map` as an occupancy grid, unknown cells taken as obstacles (by default) or free."""
    layers, task = read_map(path, cell_size_m)
    return layers.grid(unknown_is_occupied), task
