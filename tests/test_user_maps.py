"""``cfu eval navigation --maps`` on folders as users bring them: bad maps skipped, settings files
(cell size, unknown cells, a prior map), scenario files, sampling options and shortfalls, rows
that keep their task, and every failed episode drawn over its map."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cfu.cli import main
from cfu.errors import EvaluationError
from cfu.evaluation.common import ResultStore
from cfu.evaluation.navigation_eval import NavEvalConfig, plan_navigation
from cfu.evaluation.tasks import UserMapSettings, find_maps, load_grid, planner_grid, task_rejection, user_maps
from cfu.maps import GridGeometry, MapTask, OccupancyGrid, write_tasks

FOOTPRINT = NavEvalConfig().controller.cost.footprint.points()
GOOD = MapTask((1.0, 2.0, 0.0), (2.0, 1.0))


def _room(block: tuple[int, int, int, int] | None = (30, 50, 50, 60)) -> np.ndarray:
    """A 6 m x 4 m room at 0.05 m (80 x 120 cells, row 0 at the top) with walls and one block."""
    occ = np.zeros((80, 120), bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    if block is not None:
        r0, r1, c0, c1 = block
        occ[r0:r1, c0:c1] = True
    return occ


def _write_ros_map(folder: Path, occ: np.ndarray, tasks: list[MapTask] | None, name: str = "map", unknown: np.ndarray | None = None) -> Path:
    """A ROS map as map tools write it: the PGM ends with a newline after the pixels."""
    folder.mkdir(parents=True, exist_ok=True)
    pixels = np.where(occ, 0, 254).astype(np.uint8)
    if unknown is not None:
        pixels[unknown] = 205
    (folder / f"{name}.pgm").write_bytes(f"P5\n# CREATOR: map_saver\n{occ.shape[1]} {occ.shape[0]}\n255\n".encode() + pixels.tobytes() + b"\n")
    (folder / f"{name}.yaml").write_text(f"image: {name}.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    if tasks is not None:
        write_tasks(folder / f"{name}.tasks", tasks, "test tasks")
    return folder / f"{name}.yaml"


def _config(folder: Path, route: str = "none", **settings) -> NavEvalConfig:
    return NavEvalConfig(maps_dir=str(folder), controllers=("mppi",), budgets=(16,), route=route, map_settings=UserMapSettings(**settings))


def test_bad_maps_are_skipped_with_the_reason_and_the_run_goes_on(tmp_path, capsys):
    maps = tmp_path / "maps"
    _write_ros_map(maps / "good", _room(), [GOOD])
    (maps / "no_image").mkdir()
    (maps / "no_image" / "map.yaml").write_text("image: gone.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    (maps / "bad_yaml").mkdir()
    (maps / "bad_yaml" / "map.yaml").write_text("image: [unclosed\n")
    _write_ros_map(maps / "short", _room(), [GOOD])
    data = (maps / "short" / "map.pgm").read_bytes()
    (maps / "short" / "map.pgm").write_bytes(data[: len(data) - 100])  # really truncated
    _write_ros_map(maps / "bad_tasks", _room(), None)
    (maps / "bad_tasks" / "map.tasks").write_text("1 2 3\n")
    out = tmp_path / "out"
    code = main(["eval", "navigation", "--maps", str(maps), "--controllers", "mppi", "--budgets", "16", "--max-time", "1", "--workers", "1", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "skipping no_image/map.yaml: no_image/gone.pgm: cannot read image" in printed
    assert "skipping bad_yaml/map.yaml: cannot parse" in printed
    assert "skipping short/map.yaml: short/map.pgm: PGM pixel data truncated" in printed
    assert "skipping bad_tasks/map.yaml: bad_tasks/map.tasks:1: expected 'sx sy syaw gx gy [gyaw]'" in printed
    meta = json.loads((out / "navigation-maps" / "summary.json").read_text())["meta"]
    assert {s["map"] for s in meta["skipped_maps"]} == {"no_image/map.yaml", "bad_yaml/map.yaml", "short/map.yaml", "bad_tasks/map.yaml"}
    assert meta["tasks"] == 1
    assert "skipped bad_yaml/map.yaml" in (out / "navigation-maps" / "table.md").read_text()


def test_rows_keep_start_and_goal_and_every_failure_is_drawn(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    maps = tmp_path / "maps"
    tasks = [GOOD, MapTask((1.0, 1.0, 0.5), (5.0, 3.0), goal_yaw=-1.0)]
    _write_ros_map(maps / "a", _room(), tasks)
    out = tmp_path / "out"
    args = ["eval", "navigation", "--maps", str(maps), "--controllers", "mppi", "--budgets", "16,32", "--max-time", "0.5", "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    rows = [r for r in ResultStore(out / "navigation-maps" / "rows.jsonl") if "rejected" not in r and r["budget"] == 16]
    assert sorted((tuple(r["start"]), tuple(r["goal"])) for r in rows) == sorted(
        ((*t.start,), (*t.goal,) if t.goal_yaw is None else (*t.goal, t.goal_yaw)) for t in tasks)
    failed = [r for r in rows if r["outcome"] != "success"]
    # 0.5 s is too short to arrive. Only the largest budget keeps every trajectory; a failure keeps its path to draw it.
    assert len(failed) == 2 and all(r["trajectory"] for r in failed)
    folder = out / "navigation-maps" / "failures"
    names = sorted(p.name for p in folder.glob("*_mppi_16.png"))
    assert len(names) == len(failed) and all(n.startswith("a-map.yaml@") for n in names)
    assert len(list(folder.glob("*.png"))) == 4 and "failures: 4 plots" in capsys.readouterr().out
    # Another run into the same folder shows its own failures only.
    other = tmp_path / "other"
    _write_ros_map(other / "b", _room(), [GOOD])
    assert main(args[:3] + [str(other)] + args[4:]) == 0
    names = [p.name for p in folder.glob("*.png")]
    assert names and all(n.startswith("b-map.yaml@") for n in names)


def test_unknown_cells_and_a_prior_map_separate_the_world_from_the_planners_map(tmp_path):
    maps = tmp_path / "maps"
    unknown = np.zeros((80, 120), bool)
    unknown[2:78, 80:84] = True  # an unmapped band across the room, x in [4.0, 4.2]
    _write_ros_map(maps, _room(None), [MapTask((1.0, 2.0, 0.0), (5.0, 2.0))], unknown=unknown)
    (m,) = user_maps(maps, UserMapSettings(), 0.25)
    assert m.world.occupied[40, 81] and not m.planner.occupied[40, 81]  # defaults: an obstacle to drive into, free to plan through
    plan = plan_navigation(_config(maps, route="plan"))
    assert len(plan.tasks) == 1 and plan.rejected == []  # the route crosses the unknown band
    (maps / "map.settings.yaml").write_text("unknown: free\nplanner_unknown: occupied\n")
    (m2,) = user_maps(maps, UserMapSettings(), 0.25)
    assert not m2.world.occupied[40, 81] and m2.planner.occupied[40, 81] and m2.map_id != m.map_id
    with pytest.raises(EvaluationError, match=r"no runnable task \(1 rejected"):  # no route through the band now
        plan_navigation(_config(maps, route="plan"))
    # A prior map: the planner routes on it; the world has a wall the prior lacks. The prior is not a world itself.
    prior_occ = _room(None)
    world_occ = _room((2, 78, 60, 62))  # a wall across the room at x = 3.0 m, from wall to wall
    _write_ros_map(tmp_path / "b", world_occ, [MapTask((1.0, 2.0, 0.0), (5.0, 2.0))])
    _write_ros_map(tmp_path / "b", prior_occ, None, name="prior")
    (tmp_path / "b" / "map.settings.yaml").write_text("prior: prior.yaml\n")
    assert find_maps(tmp_path / "b") == [tmp_path / "b" / "map.yaml"]
    (m3,) = user_maps(tmp_path / "b", UserMapSettings(), 0.25)
    assert m3.world.occupied[40, 61] and not m3.planner.occupied[40, 61]
    assert planner_grid(m3.ref) is not load_grid(m3.ref)
    plan = plan_navigation(_config(tmp_path / "b", route="plan"))
    (task,) = plan.tasks
    assert task.route is not None and np.any(np.abs(task.route[:, 0] - 3.05) < 0.1)  # straight through the world's wall


def test_movingai_maps_with_their_own_cell_size_and_scenarios(tmp_path):
    maps = tmp_path / "maps"
    maps.mkdir()
    rows = ["." * 40] * 20
    rows[10] = "." * 18 + "@@@@" + "." * 18
    for name, cell in (("fine", 0.25), ("coarse", 0.5)):
        (maps / f"{name}.map").write_text("type octile\nheight 20\nwidth 40\nmap\n" + "\n".join(rows) + "\n")
        (maps / f"{name}.settings.yaml").write_text(f"cell_size_m: {cell}\n")
    lines = [f"{i % 3}\tcoarse.map\t40\t20\t{2 + i}\t2\t{30 - i}\t17\t30.0" for i in range(12)]
    (maps / "coarse.map.scen").write_text("version 1\n" + "\n".join(lines) + "\n")
    found = {m.relpath: m for m in user_maps(maps, UserMapSettings(cell_size_m=1.0, tasks_per_map=4, task_distance_m=(2.0, 8.0)), 0.25)}
    assert found["fine.map"].world.resolution_m == 0.25 and found["coarse.map"].world.resolution_m == 0.5  # not --cell-size 1.0
    coarse = found["coarse.map"]
    assert len(coarse.tasks) == 4 and "4 of its 12 tasks" in coarse.source and coarse.asked == 0
    first = coarse.tasks[0]
    assert first.start[:2] == pytest.approx((1.25, 8.75)) and first.goal == pytest.approx((15.25, 1.25))  # cells (2, 2) and (30, 17), y up
    assert first.start[2] == pytest.approx(math.atan2(1.25 - 8.75, 15.25 - 1.25))  # facing the goal
    assert found["fine.map"].source.startswith("sampled")


def test_sampling_options_and_a_shortfall_are_reported(tmp_path, capsys):
    maps = tmp_path / "maps"
    _write_ros_map(maps, _room(), None)
    out = tmp_path / "out"
    base = ["eval", "navigation", "--maps", str(maps), "--controllers", "mppi", "--budgets", "16", "--max-time", "0.5", "--workers", "1",
            "--out", str(out), "--tasks-per-map", "3"]
    assert main(base + ["--task-distance", "3", "5", "--task-detour", "2.5", "--task-clearance", "0.3", "--goal-yaw", "route"]) == 0
    rows = [r for r in ResultStore(out / "navigation-maps" / "rows.jsonl") if "rejected" not in r]
    assert rows and all(len(r["goal"]) == 3 for r in rows)  # goal headings from the route
    meta = json.loads((out / "navigation-maps" / "summary.json").read_text())["meta"]
    assert "detour <= 2.5, clearance 0.3 m" in next(iter(meta["task_sources"].values()))
    assert meta["task_shortfalls"] == []
    # Routes of 7-12 m: the 6 m x 4 m room has none, a 16 m x 4 m hall beside it has them; the room says so.
    hall = np.zeros((80, 320), bool)
    hall[:2], hall[-2:], hall[:, :2], hall[:, -2:] = True, True, True, True
    _write_ros_map(maps / "hall", hall, None)
    capsys.readouterr()
    assert main(base + ["--task-distance", "7", "12"]) == 0
    printed = capsys.readouterr().out
    meta = json.loads((out / "navigation-maps" / "summary.json").read_text())["meta"]
    (short,) = meta["task_shortfalls"]
    assert short["map"].startswith("map.yaml@") and (short["asked"], short["sampled"]) == (3, 0)
    assert "map.yaml@" in printed and "0 of the 3 tasks asked for could be sampled" in printed


def test_goal_clearance_is_measured_to_the_obstacle_edge():
    """A goal 0.25 m from a wall's cell centres is 0.225 m from its edge: too close for a 0.25 m robot."""
    grid = OccupancyGrid(_room(None), GridGeometry((80, 120), 0.05))  # walls: cells 0-1, x < 0.1 m
    near = MapTask((3.0, 2.0, 0.0), (0.325, 2.0))  # centre of cell 6: the SDF says 0.25 m
    assert float(grid.sdf_at(np.array([near.goal]))[0]) == pytest.approx(0.25)
    assert float(grid.clearance_at(np.array([near.goal]))[0]) == pytest.approx(0.225, abs=1e-5)
    assert "< robot radius 0.25 m" in task_rejection(grid, near, FOOTPRINT, 0.25)
    assert task_rejection(grid, MapTask((3.0, 2.0, 0.0), (0.375, 2.0)), FOOTPRINT, 0.25) is None  # 0.275 m from the edge


def test_the_robot_setting_gives_both_route_modes_one_time_limit_and_runs_maps_as_users_have_them(tmp_path):
    from dataclasses import replace as _replace

    from PIL import Image

    from cfu.evaluation.navigation_eval import episode_items

    maps = tmp_path / "maps"
    task = MapTask((1.0, 1.0, 0.0), (5.0, 3.0))
    _write_ros_map(maps / "pgm", _room(), [task])  # the PGM ends with a newline after its pixels
    png = maps / "png"
    png.mkdir(parents=True)
    Image.fromarray(np.where(_room(), 0, 254).astype(np.uint8)).save(png / "map.png")
    (png / "map.yaml").write_text("image: map.png\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    write_tasks(png / "map.tasks", [task])
    unknown = np.zeros((80, 120), bool)
    unknown[2:20, 10:30] = True  # an unmapped corner (x 0.5-1.5 m, y 3.0-3.9 m), off the route
    _write_ros_map(maps / "unknown", _room(), [task], unknown=unknown)
    _write_ros_map(maps / "unknown", _room(None), None, name="prior")
    (maps / "unknown" / "map.settings.yaml").write_text("prior: prior.yaml\n")
    limits = {}
    for route in ("none", "plan"):
        cfg = _replace(_config(maps, route=route), arrival="robot")
        items = episode_items(plan_navigation(cfg), cfg, None)
        limits[route] = sorted(round(i.time_limit_s, 6) for i in items)
    assert limits["none"] == limits["plan"] and len(limits["plan"]) == 3
    assert all(v > 15.0 + math.hypot(4.0, 2.0) / 0.5 for v in limits["plan"])  # the route's length, longer than the straight line
    out = tmp_path / "out"
    code = main(["eval", "navigation", "--maps", str(maps), "--arrival", "robot", "--route", "plan", "--controllers", "mppi",
                 "--budgets", "128", "--workers", "1", "--out", str(out)])
    assert code == 0
    rows = [json.loads(line) for line in (out / "navigation-maps" / "rows.jsonl").read_text().splitlines()]
    runs = [r for r in rows if "outcome" in r]
    assert len(runs) == 3 and all(r["arrival"] == "robot" for r in runs)
    assert {r["map"].split("/")[0] for r in runs} == {"pgm", "png", "unknown"}
    assert [r["outcome"] for r in runs] == ["success"] * 3, [(r["map"], r["outcome"], r["events"]) for r in runs]
