"""``cfu-onboard report``: a lockstep run with an injected fault, drawn from its run log.

One short run (the attack suite's room, a route around its block, the Vicon silent for 0.6 s)
is made once for the module; the tests read its log through the report, check that the figure's
panels hold the logged data and that the fault shows on the timeline, and feed the report logs
that are no run log, empty, torn, without cycles or without the optional fields.
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from attack_helpers import attack_config

from onboard.cli import main
from onboard.replay import read_log
from onboard.report import ReportError, build_figure, find_log, load_run, reason_kind, write_report
from onboard.sim import run_lockstep

pytest.importorskip("matplotlib", reason="the viz extra (not in the robot install)")

ROUTE = [(1.0, 2.5), (3.0, 1.0), (7.0, 1.0), (10.0, 2.5)]  # around the block in the middle of the room
PAUSE_S = (1.5, 2.1)  # the Vicon sends nothing: the pose goes stale, the robot brakes, the fault latches
FROZEN_S = (2.6, 3.0)  # the LiDAR repeats its last revolution: "lidar frozen" latches until the re-arm


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """The run folder of a 4.5 s lockstep run whose pose source pauses during ``PAUSE_S`` and whose
    LiDAR freezes during ``FROZEN_S`` (the sim re-arms by itself once each cause is gone)."""
    root = tmp_path_factory.mktemp("report")
    cfg = attack_config(root, budget=256)

    def hooks(sim, t):
        sim.faults.vicon_paused = PAUSE_S[0] <= t < PAUSE_S[1]
        sim.faults.lidar_frozen = FROZEN_S[0] <= t < FROZEN_S[1]

    run_lockstep(cfg, root / "run", time_limit_s=4.5, route_xy=np.array(ROUTE), hooks=hooks)
    return root / "run"


def _rows(folder: Path) -> list[dict]:
    """The run's records, whatever form its log has (find_log: the folder's ``run.*`` link)."""
    return read_log(find_log(folder))


def _cycles(folder: Path) -> list[dict]:
    return [r for r in _rows(folder) if r["type"] in ("cycle", "held")]


def _jsonl(rows: list[dict]) -> str:
    """Records as a JSON-lines log (the form every version of read_log reads)."""
    return "".join(json.dumps(r, separators=(",", ":")) + "\n" for r in rows)


def test_the_sims_end_writes_the_report_and_it_shows_the_fault(run):
    from PIL import Image

    with Image.open(run / "report.png") as im:
        assert im.size == (1800, 1100)
    numbers = json.loads((run / "report.json").read_text())
    cycles = _cycles(run)
    assert numbers["cycles"] == len(cycles) > 30
    t0, period = cycles[0]["t"], 0.1
    spans = {f["name"]: (f["start_s"] + t0, f["end_s"] + t0) for f in numbers["faults"]}
    assert len(spans) == len(numbers["faults"])  # each fault latched once
    # The pose is stale 0.25 s (pose.stale_after_s) into the pause, at the next cycle; the fault
    # holds until the first cycle with the pose back (the sim re-arms at once).
    start, end = spans["stale:pose"]
    assert PAUSE_S[0] + 0.25 < start <= PAUSE_S[0] + 0.25 + period + 1e-6
    assert PAUSE_S[1] - 1e-6 <= end <= PAUSE_S[1] + period + 1e-6
    assert numbers["brakes_by_reason"]["stale: pose"] == sum(c["reason"] == "stale: pose" for c in cycles) >= 3
    # A frozen LiDAR latches a fault that outlasts its cause: "not armed: lidar frozen" brakes.
    start, end = spans["lidar frozen"]
    assert FROZEN_S[0] < start < FROZEN_S[1] + period and end - start >= period - 1e-6
    assert all(start - 1e-6 <= c["t"] < end for c in cycles if c["reason"] == "not armed: lidar frozen")
    with open(run / "report.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(cycles)
    assert [float(r["cmd_speed_mps"]) for r in rows] == pytest.approx([c["cmd"][1] for c in cycles])
    assert any(k.startswith("critic_") for k in rows[0])


def test_the_figure_holds_the_logged_data(run):
    s = load_run(run)
    assert s.map_source.endswith("attack_room.yaml")  # the world the sim record names
    fig = build_figure(s)
    axes = {ax.get_title(): ax for ax in fig.axes if ax.get_title()}
    assert {"trajectory", "speed", "steering", "cycle time", "faults and brakes", "critics of the chosen rollout"} <= set(axes)
    cycles = _cycles(run)
    t = np.array([c["t"] for c in cycles]) - cycles[0]["t"]
    lines = {ln.get_label(): ln for ln in axes["speed"].get_lines()}
    assert np.allclose(lines["commanded"].get_xdata(), t)
    assert np.allclose(lines["commanded"].get_ydata(), [c["cmd"][1] for c in cycles])
    measured = [c.get("speed", np.nan) for c in cycles]
    assert np.allclose(lines["measured"].get_ydata(), measured, equal_nan=True)
    steer = {ln.get_label(): ln for ln in axes["steering"].get_lines()}
    assert np.allclose(steer["commanded"].get_ydata(), [c["cmd"][0] for c in cycles])
    cycle = {ln.get_label(): ln for ln in axes["cycle time"].get_lines()}
    assert np.allclose(cycle["compute"].get_ydata(), [c.get("compute_ms", np.nan) for c in cycles], equal_nan=True)
    budget_ax = next(ax for ax in fig.axes if ax.get_ylabel().startswith("budget"))
    assert np.nanmax(budget_ax.get_lines()[0].get_ydata()) == max(c["budget"] for c in cycles if "budget" in c)
    labels = [tick.get_text() for tick in axes["faults and brakes"].get_yticklabels()]
    assert {"fault: stale:pose", "fault: lidar frozen", "brake: stale: pose"} <= set(labels)
    assert not any(label.startswith("brake: not armed") for label in labels)  # those are the fault rows
    critic_names = set(next(c for c in cycles if c.get("critics"))["critics"]["chosen"])
    critics = {ln.get_label(): ln for ln in axes["critics of the chosen rollout"].get_lines()}
    assert set(critics) == critic_names
    name = sorted(critic_names)[0]
    assert np.allclose(critics[name].get_ydata(), [(c.get("critics") or {}).get("chosen", {}).get(name, np.nan) for c in cycles],
                       equal_nan=True)
    route = {ln.get_label(): ln for ln in axes["trajectory"].get_lines()}["route"]
    assert np.allclose(np.column_stack([route.get_xdata(), route.get_ydata()]), ROUTE)
    faults = [ln for ln in axes["trajectory"].get_lines() if ln.get_label() == "fault latched"]
    assert faults and 1.2 < faults[0].get_xdata()[0] < 5.0  # latched on the way, between the start and the block


def test_the_cli_writes_into_out_and_a_log_file_gets_its_own_folder(run, tmp_path, capsys):
    assert main(["report", str(run), "--out", str(tmp_path / "out")]) == 0
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"report.png", "report.csv", "report.json"}
    part = find_log(run).resolve()  # the part the link names
    copy = tmp_path / part.name
    shutil.copy(part, copy)
    assert main(["report", str(copy)]) == 0
    assert (tmp_path / f"report-{copy.stem}" / "report.png").stat().st_size > 50_000
    printed = capsys.readouterr().out.split()
    assert {Path(p).name for p in printed[-3:]} == {"report.png", "report.csv", "report.json"}


def test_a_folder_reports_every_part_of_its_current_run_and_a_file_itself(run, tmp_path):
    rows = _rows(run)
    cut = [i for i, r in enumerate(rows) if r["type"] == "cycle"][20]
    header = next(r for r in rows if r["type"] == "config")
    stamp = "run-00003-20260101T000000Z"
    parts = [rows[:cut], [{**header, "part": 1, "continues": f"{stamp}-000.jsonl"}] + rows[cut:]]
    (tmp_path / "run-00002-20251231T000000Z-000.jsonl").write_text(json.dumps(header) + "\n")  # an earlier run: not this one
    for i, part in enumerate(parts):
        (tmp_path / f"{stamp}-{i:03d}.jsonl").write_text(_jsonl(part))
    (tmp_path / "run.jsonl").symlink_to(f"{stamp}-001.jsonl")
    whole = load_run(tmp_path, load_map=False)
    assert len(whole.t_s) == len(_cycles(run)) and any("2 parts" in n for n in whole.notes)
    assert len(load_run(tmp_path / "run.jsonl", load_map=False).t_s) == len(whole.t_s)
    alone = load_run(tmp_path / f"{stamp}-001.jsonl", load_map=False)
    assert len(alone.t_s) == len(whole.t_s) - sum(r["type"] in ("cycle", "held") for r in parts[0])


def test_without_the_map_the_background_is_the_scans_in_the_world_frame(run, tmp_path):
    log = tmp_path / "run-00001-20260101T000000Z-000.jsonl"
    rows = _rows(run)
    for r in rows:  # the world moved away: the log names a map that is not there
        if r["type"] == "sim":
            r["world"] = str(tmp_path / "gone.yaml")
        if r["type"] == "config":
            r["config"]["sim"]["world"] = str(tmp_path / "gone.yaml")
    log.write_text(_jsonl(rows))
    s = load_run(log)
    assert s.grid is None and s.map_source == "scan returns" and any("gone.yaml not found" in n for n in s.notes)
    pts = s.scan_points_m
    assert pts is not None and len(pts) > 200
    # Returns land on the room's walls (the inner faces at 0.15 m and 14 x 5 m less 0.15) and on the
    # block, within 0.4 m (pose noise, motion within a revolution, the frozen revolutions): a wrong
    # frame (the pose's heading, the pose at the scan) would smear them across the floor.
    m = 0.4
    on_wall = (pts[:, 0] < 0.15 + m) | (pts[:, 0] > 13.85 - m) | (pts[:, 1] < 0.15 + m) | (pts[:, 1] > 4.85 - m)
    on_block = (pts[:, 0] > 5.0 - m) & (pts[:, 0] < 5.5 + m) & (pts[:, 1] > 1.75 - m) & (pts[:, 1] < 3.25 + m)
    assert on_block.sum() > 10
    assert (on_wall | on_block).mean() > 0.95


def test_an_old_log_without_the_optional_fields_still_reports(run, tmp_path):
    log = tmp_path / "old.jsonl"
    dropped = ("critics", "compute_ms", "plan_ms", "budget", "speed_cap", "pose")
    rows = [{k: v for k, v in r.items() if k not in dropped} for r in _rows(run)
            if r["type"] in ("cycle", "pose")]  # no config, sim, scans or summary either
    log.write_text(_jsonl(rows))
    result = write_report(log, tmp_path / "out")
    assert (tmp_path / "out" / "report.png").stat().st_size > 50_000
    notes = " ".join(result["notes"])
    for missing in ("no config record", "no per-critic costs", "no summary record", "no compute times", "no scans"):
        assert missing in notes
    assert result["outcome"] is None and result["cycles"] == len(_cycles(run))


def test_a_torn_log_reports_the_cycles_before_the_tear(run, tmp_path):
    text = _jsonl(_rows(run))
    cut = text.index('"type":"cycle"', len(text) // 2)
    (tmp_path / "torn.jsonl").write_text(text[: cut + 40])  # a cycle record cut half-way (a crash)
    result = write_report(tmp_path / "torn.jsonl", tmp_path / "out")
    assert 10 < result["cycles"] < len(_cycles(run))
    assert any("did not end cleanly" in n for n in result["notes"])


@pytest.mark.parametrize("case", ["missing", "empty", "binary", "other-json", "no-cycles", "torn-header", "empty-folder"])
def test_bad_input_is_one_line_naming_the_problem_and_exit_2(case, run, tmp_path, capsys):
    path = tmp_path / "log.jsonl"
    expected = {"missing": "no such file", "empty": "empty file", "binary": "not a run log", "other-json": "not a run log",
                "no-cycles": "no control cycle", "torn-header": "not a run log, or torn", "empty-folder": "no run log in this folder"}[case]
    text = _jsonl(_rows(run))
    if case == "empty":
        path.write_text("")
    elif case == "binary":
        path.write_bytes(bytes(range(256)) * 8)
    elif case == "other-json":
        path.write_text('{"a": 1}\n[1, 2]\n')
    elif case == "no-cycles":
        path.write_text(text[: text.index('{"type":"cycle"')])
    elif case == "torn-header":
        path.write_text(text[:30])  # the first record cut
    elif case == "empty-folder":
        path = tmp_path / "folder"
        path.mkdir()
    assert main(["report", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"cfu-onboard report: {path}") and expected in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(ReportError, match=expected):
        write_report(path, tmp_path / "out")


def test_without_matplotlib_the_numbers_are_written_and_the_missing_extra_named(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # the robot's install: no viz extra
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    assert main(["report", str(run), "--out", str(tmp_path)]) == 2
    assert "cfu-onboard[viz]" in capsys.readouterr().err
    assert {p.name for p in tmp_path.iterdir()} == {"report.csv", "report.json"}


def test_report_has_help(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["report", "--help"])
    assert exit_.value.code == 0 and "usage: cfu-onboard report" in capsys.readouterr().out


def test_brake_reasons_count_once_whatever_their_figures():
    assert reason_kind("late plan (240 ms)") == reason_kind("late plan (101 ms)") == "late plan"
    assert reason_kind("collision ahead (0.42 m)") == "collision ahead"
    assert reason_kind("stale: lidar, pose") == "stale: lidar, pose"
    assert reason_kind("compute overload: braking while it lasts (1.2 s)") == "compute overload: braking while it lasts"
