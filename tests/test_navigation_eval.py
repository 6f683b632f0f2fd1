"""The paired navigation evaluation: tasks, rejection, pairing, sign tests, keys, tables."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cfu.cli import main
from cfu.evaluation.common import ResultStore
from cfu.evaluation.navigation_eval import NavEvalConfig, plan_navigation
from cfu.evaluation.paired import navigation_summary, sign_test_p
from cfu.evaluation.report import write_tables
from cfu.evaluation.tasks import find_maps, read_task_file, task_rejection, write_task_file
from cfu.maps import GridGeometry, MapFormatError, MapTask, OccupancyGrid

FOOTPRINT = NavEvalConfig().controller.cost.footprint.points()


def _room(block: tuple[int, int, int, int] = (30, 50, 50, 60)) -> np.ndarray:
    """A 6 m x 4 m room at 0.05 m (80 x 120 cells, row 0 at the top) with walls and one block."""
    occ = np.zeros((80, 120), bool)
    occ[:2], occ[-2:], occ[:, :2], occ[:, -2:] = True, True, True, True
    r0, r1, c0, c1 = block
    occ[r0:r1, c0:c1] = True
    return occ


def _write_ros_map(folder: Path, occ: np.ndarray, tasks: list[MapTask] | None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pixels = np.where(occ, 0, 254).astype(np.uint8)
    (folder / "map.pgm").write_bytes(f"P5\n{occ.shape[1]} {occ.shape[0]}\n255\n".encode() + pixels.tobytes())
    (folder / "map.yaml").write_text("image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    if tasks is not None:
        write_task_file(folder / "map.tasks", tasks, "test tasks")
    return folder / "map.yaml"


def _rows(store: ResultStore) -> list[dict]:
    return [r for r in store if "rejected" not in r]


def test_sign_test_numbers_on_a_constructed_store(tmp_path):
    store = ResultStore(tmp_path / "navigation" / "rows.jsonl")
    # 20 paired tasks: both succeed 5, only A 8, only B 2, neither 5.
    pattern = [(True, True)] * 5 + [(True, False)] * 8 + [(False, True)] * 2 + [(False, False)] * 5
    for i, (a, b) in enumerate(pattern):
        for c, ok in (("cfu-mppi", a), ("mppi", b)):
            store.add({"key": f"polygon|none|lidar|m{i}|t0|r0|{c}|256", "suite": "polygon", "route": "none", "perception": "lidar", "map": f"m{i}", "task": "t0",
                       "trial": 0, "controller": c, "budget": 256, "outcome": "success" if ok else "collision", "cycle_ms_median": 20.0 if c == "cfu-mppi" else 5.0,
                       "path_length_m": 3.0})
    table = write_tables(tmp_path, "navigation", {"rejected": [], "notes": []})
    pair = table["polygon|none|lidar"]["pairs"][0]
    assert (pair["a"], pair["b"], pair["n"], pair["both"], pair["only_a"], pair["only_b"], pair["neither"]) == ("cfu-mppi", "mppi", 20, 5, 8, 2, 5)
    assert pair["p_value"] == pytest.approx(112 / 1024)  # 2 * P(Bin(10, 1/2) <= 2)
    assert pair["diff_pts"] == pytest.approx(30.0) and pair["success_a_pct"] == 65.0 and pair["success_b_pct"] == 35.0
    assert pair["cycle_a_ms"] == 20.0 and pair["cycle_b_ms"] == 5.0
    md = (tmp_path / "navigation" / "table.md").read_text()
    assert "| 256 | CFU-MPPI vs MPPI | 20 | 65.0 | 35.0 | 30.0 | 5 | 8 | 2 | 5 | 0.109 | 20 / 5 |" in md
    assert "paper 51.4" in md  # the paper's polygon number beside ours
    assert sign_test_p(10, 0) == pytest.approx(2 / 1024) and sign_test_p(0, 0) == 1.0 and sign_test_p(3, 3) == pytest.approx(1.0)
    # A pair missing one controller's episode is left out of the pairs, not counted as a failure.
    rows = _rows(store) + [{**_rows(store)[0], "key": "x", "map": "extra", "controller": "cfu-mppi"}]
    assert navigation_summary(rows)["polygon|none|lidar"]["pairs"][0]["n"] == 20


def _bar_store(tmp_path, mppi_failures: int) -> dict:
    """40 paired tasks in two suites: CFU-MPPI succeeds on all, CU-MPPI fails 12, MPPI ``mppi_failures``."""
    store = ResultStore(tmp_path / "navigation" / "rows.jsonl")
    for i in range(40):
        suite = "polygon" if i < 20 else "indoor"
        for c, fails in (("cfu-mppi", 0), ("cu-mppi", 12), ("mppi", mppi_failures)):
            store.add({"key": f"{suite}|none|lidar|m{i}|t0|r0|{c}|256", "suite": suite, "route": "none", "perception": "lidar", "map": f"m{i}", "task": "t0",
                       "trial": 0, "controller": c, "budget": 256, "outcome": "collision" if i < fails else "success", "cycle_ms_median": 5.0,
                       "path_length_m": 3.0})
    return write_tables(tmp_path, "navigation", {"rejected": [], "notes": []})


def test_the_acceptance_bar_is_checked_per_budget_and_baseline(tmp_path):
    bar = _bar_store(tmp_path, mppi_failures=5)["all|none|lidar"]["bar"]
    checks = {c["baseline"]: c for c in bar["checks"]}
    assert checks["cu-mppi"]["diff_pts"] == pytest.approx(30.0) and checks["cu-mppi"]["p_value"] == pytest.approx(2 / 4096) and checks["cu-mppi"]["met"]
    assert checks["mppi"]["diff_pts"] == pytest.approx(12.5) and not checks["mppi"]["met"] and not bar["met"]
    md = (tmp_path / "navigation" / "table.md").read_text()
    assert "**not met**; short against MPPI at 256 (12.5 pts" in md
    assert _bar_store(tmp_path / "b", mppi_failures=6)["all|none|lidar"]["bar"]["met"]  # 15 points: at the bar
    assert "**met**." in (tmp_path / "b" / "navigation" / "table.md").read_text()


def test_task_rejection_checks_start_footprint_and_goal_clearance():
    grid = OccupancyGrid(_room(), GridGeometry((80, 120), 0.05))  # block: x in [2.5, 3.0], y in [1.5, 2.5]
    assert task_rejection(grid, MapTask((1.0, 2.0, 0.0), (5.0, 2.0)), FOOTPRINT, 0.25) is None
    assert "footprint" in task_rejection(grid, MapTask((2.3, 2.0, 0.0), (5.0, 2.0)), FOOTPRINT, 0.25)  # nose in the block
    assert task_rejection(grid, MapTask((2.3, 2.0, math.pi), (5.0, 2.0)), FOOTPRINT, 0.25) is None  # facing away: free
    assert "occupied" in task_rejection(grid, MapTask((1.0, 2.0, 0.0), (2.7, 2.0)), FOOTPRINT, 0.25)
    assert "clearance" in task_rejection(grid, MapTask((1.0, 2.0, 0.0), (5.75, 2.0)), FOOTPRINT, 0.25)  # 0.15 m from the wall


def test_task_file_round_trip_and_errors(tmp_path):
    tasks = [MapTask((1.0, 2.5, 0.123456789), (4.25, -1.0)), MapTask((-3.5, 0.0, -3.0), (0.1, 0.2))]
    path = tmp_path / "a.tasks"
    write_task_file(path, tasks, "two tasks\nfor a test")
    back = read_task_file(path)
    assert [(t.start, t.goal) for t in back] == [(t.start, t.goal) for t in tasks]
    path.write_text("# comment\n1 2 0 3 4  # trailing comment\n\n1 2 3\n")
    with pytest.raises(MapFormatError, match=r"a.tasks:4: expected 'sx sy syaw gx gy \[gyaw\]'"):
        read_task_file(path)


def test_movingai_map_without_cell_size_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "map").mkdir()
    (tmp_path / "maps" / "map" / "arena.map").write_text("type octile\nheight 3\nwidth 3\nmap\n...\n.@.\n...\n")
    assert find_maps(tmp_path / "maps") == [tmp_path / "maps" / "map" / "arena.map"]
    code = main(["eval", "navigation", "--maps", str(tmp_path / "maps"), "--controllers", "mppi", "--budgets", "16", "--workers", "1", "--out", str(tmp_path / "out")])
    assert code == 2  # the one map is skipped: nothing to run
    err = capsys.readouterr().err
    assert "skipped map/arena.map" in err and "'cell_size_m' in arena.settings.yaml, or --cell-size" in err and "Traceback" not in err


def test_user_maps_pair_reject_and_key_by_relative_path(tmp_path, capsys):
    """Two maps both called map.yaml in different folders, one rejected task: every controller
    runs the same accepted tasks, the rejected one is recorded for none, keys do not collide,
    and a second run with another map neither reuses nor prints the first one's rows."""
    good, bad_start, bad_goal = MapTask((1.0, 2.0, 0.0), (2.0, 1.0)), MapTask((2.6, 2.0, 0.0), (1.0, 1.0)), MapTask((1.0, 2.0, 0.0), (0.12, 2.0))
    maps = tmp_path / "maps"
    _write_ros_map(maps / "a", _room(), [good, bad_start])
    _write_ros_map(maps / "b", _room((10, 20, 10, 20)), [good, bad_goal])
    out = tmp_path / "out"
    args = ["eval", "navigation", "--controllers", "mppi,log-mppi", "--budgets", "16,32", "--max-time", "1", "--workers", "1", "--out", str(out)]
    assert main(args + ["--maps", str(maps)]) == 0
    store = ResultStore(out / "navigation-maps" / "rows.jsonl")
    rows = _rows(store)
    rejected = [r for r in store if "rejected" in r]
    assert len(rejected) == 2 and {r["map"].split("@")[0] for r in rejected} == {"a/map.yaml", "b/map.yaml"}
    map_ids = {r["map"] for r in rows}
    assert {m.split("@")[0] for m in map_ids} == {"a/map.yaml", "b/map.yaml"}  # the same stem, two maps
    ran = {(c, b): {(r["map"], r["task"], r["trial"]) for r in rows if r["controller"] == c and r["budget"] == b} for c in ("mppi", "log-mppi") for b in (16, 32)}
    assert len(rows) == 8 and all(v == ran[("mppi", 16)] for v in ran.values()) and len(ran[("mppi", 16)]) == 2
    assert not any(r["task"] == rej["task"] and r["map"] == rej["map"] for r in rows for rej in rejected)
    seeds = {(r["map"], r["task"]): set() for r in rows}
    for r in rows:
        seeds[(r["map"], r["task"])].add(r["seed"])
    assert all(len(s) == 1 for s in seeds.values())  # one seed per task, whatever the controller
    summary = json.loads((out / "navigation-maps" / "summary.json").read_text())
    assert summary["table"]["maps|none|lidar"]["cells"]["mppi"]["16"]["episodes"] == 2
    assert len(summary["meta"]["rejected"]) == 2
    md = (out / "navigation-maps" / "table.md").read_text()
    assert "paper" not in md.replace("as the paper", "") and "Rejected before any controller ran (2 tasks" in md
    # A second run with another map into the same --out: its own rows only.
    capsys.readouterr()
    other = tmp_path / "other"
    _write_ros_map(other / "a", _room((60, 70, 90, 100)), [good])
    assert main(args + ["--maps", str(other)]) == 0
    printed = capsys.readouterr().out
    assert "2 done" not in printed and "0 done, 4 to run" in printed
    summary = json.loads((out / "navigation-maps" / "summary.json").read_text())
    assert summary["table"]["maps|none|lidar"]["cells"]["mppi"]["16"]["episodes"] == 1
    assert summary["meta"]["rejected"] == []
    assert len(_rows(ResultStore(out / "navigation-maps" / "rows.jsonl"))) == 12  # the first run's rows are kept
    # The same maps with a route: the table shows routed and goal only side by side, and only those.
    assert main(args + ["--maps", str(other), "--route", "plan"]) == 0
    summary = json.loads((out / "navigation-maps" / "summary.json").read_text())
    assert set(summary["table"]) >= {"maps|none|lidar", "maps|plan|lidar"}
    assert summary["table"]["maps|none|lidar"]["cells"]["mppi"]["16"]["episodes"] == 1
    assert summary["table"]["maps|plan|lidar"]["cells"]["mppi"]["16"]["episodes"] == 1
    md = (out / "navigation-maps" / "table.md").read_text()
    assert "following a global route" in md and "goal only" in md


def test_tiny_standard_run_completes_writes_tables_and_resumes(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["eval", "navigation", "--standard", "--families", "barn", "--tasks", "1", "--controllers", "cfu-mppi,mppi", "--budgets", "64",
            "--max-time", "2", "--workers", "1", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "1 tasks (0 rejected)" in printed and "= 2 episodes; 0 done, 2 to run" in printed and "fewer than the 300" in printed
    d = out / "navigation"
    for name in ("rows.jsonl", "summary.json", "table.md", "table.csv", "pairs.csv"):
        assert (d / name).exists(), name
    summary = json.loads((d / "summary.json").read_text())
    assert summary["meta"]["mode"] == "standard" and summary["meta"]["perceptions"] == ["lidar"]
    pair = summary["table"]["barn|none|lidar"]["pairs"][0]
    assert (pair["a"], pair["b"], pair["n"]) == ("cfu-mppi", "mppi", 1)
    assert "CFU-MPPI vs MPPI" in (d / "table.md").read_text()
    assert main(args) == 0
    assert "2 done, 0 to run" in capsys.readouterr().out
    # Other controller settings are other episodes: run afresh, their rows carry the settings' digest.
    (tmp_path / "paper_hybrid.yaml").write_text("warm_start_candidate: false\n")
    assert main(args + ["--controller-config", str(tmp_path / "paper_hybrid.yaml")]) == 0
    assert "0 done, 2 to run" in capsys.readouterr().out
    digest = json.loads((d / "summary.json").read_text())["meta"]["controller_config"]
    assert digest
    rows = [json.loads(line) for line in (d / "rows.jsonl").read_text().splitlines()]
    assert [r["controller_config"] for r in rows] == [None, None, digest, digest]
    (tmp_path / "bad.yaml").write_text("warm_start: false\n")
    assert main(args + ["--controller-config", str(tmp_path / "bad.yaml")]) == 2
    assert "--controller-config" in capsys.readouterr().err


def test_standard_config_reaches_300_paired_episodes():
    cfg = NavEvalConfig.standard()
    assert cfg.families == ("polygon", "barn", "indoor") and cfg.budgets == (256, 1024, 4096) and cfg.perceptions == ("lidar",)
    assert cfg.controllers == ("cfu-mppi", "cu-mppi", "mppi", "log-mppi")
    assert cfg.tasks_per_family * len(cfg.families) * cfg.trials >= 300
    assert NavEvalConfig.standard(tasks_per_family=1).tasks_per_family == 1


def test_family_plan_rejects_before_running(tmp_path):
    plan = plan_navigation(NavEvalConfig(families=("barn",), envs=2, route="plan"))
    assert len(plan.tasks) + len(plan.rejected) == 2
    assert all(t.route is not None and len(t.route) > 2 for t in plan.tasks)
    assert len({t.uid for t in plan.tasks}) == len(plan.tasks)


def test_replaying_a_stored_episode_reproduces_it_with_its_cycles(tmp_path):
    """scripts/replay_collisions.py runs an episode again from the run's settings and seed."""
    import importlib.util

    from cfu.evaluation.common import resolve_model
    from cfu.evaluation.navigation_eval import episode_items

    out = tmp_path / "out"
    assert main(["eval", "navigation", "--standard", "--families", "barn", "--tasks", "1", "--controllers", "cfu-mppi", "--budgets", "64",
                 "--max-time", "2", "--workers", "1", "--out", str(out)]) == 0
    spec = importlib.util.spec_from_file_location("replay_collisions", Path(__file__).parents[1] / "scripts" / "replay_collisions.py")
    replay = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(replay)
    meta = json.loads((out / "navigation" / "summary.json").read_text())["meta"]
    config = replay.nav_config(meta, None)
    (item,) = episode_items(plan_navigation(config), config, resolve_model(None))
    stored = ResultStore(out / "navigation" / "rows.jsonl").rows[item.key]
    again = replay.replay(item)
    assert (again["key"], again["outcome"], again["path_length_m"]) == (stored["key"], stored["outcome"], stored["path_length_m"])
    assert again["last_cycles"] and all(0.0 <= c["batch_free"] <= 1.0 and 0.0 <= c["init_free"] <= 1.0 for c in again["last_cycles"])
    assert again["trapped_s"] >= 0.0
