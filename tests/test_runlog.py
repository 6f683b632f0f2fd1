"""The crash log survives (docs/safety.md, "Operator, configuration, model and storage"): a crash
loop's first run and every run that latched a fault outlive the ordinary runs in a folder of
bounded size, and every file replays on its own. Lockstep runs: no clock is read."""

import base64
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from onboard.config import RobotConfig, load_config
from onboard.replay import read_log, replay, replay_ok
from onboard.runlog import RunLog, classify_run, run_files
from onboard.sim import run_lockstep, sim_config

ROOT = Path(__file__).resolve().parents[1]
PART_BYTES = 1 << 18  # 256 KiB: a part every ~0.8 s of a 1600-beam LiDAR at 10 Hz with the ROS 2 channels
BUDGET_BYTES = 6 * PART_BYTES


def _config():
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = sim_config(replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), goal_xy_m=(3.0, 5.4))))
    mpc = cfg.control.mpc
    mpc = replace(mpc, budget=512, vehicle=replace(mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc),
                   log=replace(cfg.log, max_bytes=PART_BYTES, max_total_bytes=BUDGET_BYTES))


class Crash(Exception):
    pass


def _crash_at(t_s):
    def hook(sim, t):
        if t >= t_s:
            raise Crash("the process dies (no summary)")
    return hook


def _blind_at(t_s):
    def hook(sim, t):
        sim.faults.lidar_blind = t >= t_s
    return hook


@pytest.mark.slow
def test_seven_starts_keep_the_first_crash_and_the_fault_and_every_kept_file_replays(tmp_path):
    folder = tmp_path / "last-run"  # one folder for every start, as on the robot
    cfg = _config()
    # start 1 crashes (the original crash), 2 and 3 crash the same way (a crash loop), 4 runs long
    # (3 rollovers and more), 5 latches a fault, 6 and 7 are ordinary.
    plan = [("crash", 1.5), ("crash", 1.0), ("crash", 1.0), ("ok", 3.0), ("fault", 2.0), ("ok", 1.5), ("ok", 1.5)]
    rollovers = 0
    for kind, t in plan:
        if kind == "crash":
            with pytest.raises(Crash):
                run_lockstep(cfg, folder, time_limit_s=t + 1.0, hooks=_crash_at(t))
        else:
            res = run_lockstep(cfg, folder, time_limit_s=t, hooks=_blind_at(1.0) if kind == "fault" else None)
            assert bool(res.summary.faults.get("fault:lidar blind")) == (kind == "fault")
        rollovers += max(f.part for f in run_files(folder) if f.run == run_files(folder)[-1].run)
    files = run_files(folder)
    runs = {f.run for f in files}
    outcome = {run: classify_run([f for f in files if f.run == run][-1].path) for run in runs}
    assert 1 in runs and outcome[1] == "crash"  # the first crash's log is there
    assert 5 in runs and outcome[5] == "fault" and outcome[7] == "ok"
    assert 2 not in runs and 3 not in runs  # the crash loop's repeats went first
    assert sum(f.size for f in files) <= BUDGET_BYTES
    assert all(f.size <= PART_BYTES for f in files)
    assert rollovers >= 3
    assert (folder / "run.mcap").resolve() == files[-1].path and files[-1].run == 7
    compared = {False: 0, True: 0}
    for f in files:
        rows = read_log(f.path)
        # a later part begins with the config record; a first one has the simulator's record before it
        head = rows[0] if f.part else next(r for r in rows[:2] if r["type"] == "config")
        assert head["type"] == "config" and head["part"] == f.part and head["run"] == f.run
        report = replay(f.path)
        planned = [r for r in rows if r["type"] == "cycle" and "planned" in r and r.get("nav") != "backup"]
        assert replay_ok(report) and report["cycles_compared"] == len(planned), (f.path.name, report)
        compared[f.part > 0] += report["cycles_compared"]
    assert compared[False] > 0 and compared[True] > 0  # first parts (exact) and later parts both replayed


def test_retention_deletes_ordinary_runs_first_and_keeps_the_first_crash_and_the_faults(tmp_path):
    """Retention alone, with small synthetic runs: 1 crash, 2-3 its repeats, 4 a fault, 5-9 ordinary."""
    path = tmp_path / "run.mcap"
    part = 1 << 16
    budget = 5 * part
    cfg = RobotConfig()
    rng = np.random.default_rng(0)
    for run in range(1, 10):
        log = RunLog(path, max_bytes=part, max_total_bytes=budget)
        log.header(cfg, None)
        for j in range(60):
            log.write("filler", j=j, pad=base64.b64encode(rng.bytes(750)).decode())  # ~1 kB that zstd cannot shrink
        if run >= 4:
            log.write("summary", outcome="stopped", faults={"fault:pose jump": 1} if run == 4 else {"brake": 3})
        log.close()
    files = run_files(tmp_path)
    kept = {f.run for f in files}
    assert {1, 4, 9} <= kept and not {2, 3} & kept
    assert sum(f.size for f in files) <= budget
    # the kept crash and fault are their last parts at least; every file begins with the config record
    assert classify_run([f for f in files if f.run == 1][-1].path) == "crash"
    assert all(read_log(f.path)[0]["type"] == "config" for f in files)


def test_a_start_adopts_the_former_run_jsonl_files(tmp_path):
    for name, n in (("run.jsonl", 3), ("run.jsonl.1", 2), ("run.jsonl.2", 1)):
        (tmp_path / name).write_text(json.dumps({"type": "marker", "n": n}) + "\n")
    log = RunLog(tmp_path / "run.mcap")
    log.close()
    files = run_files(tmp_path)
    assert [read_log(f.path)[0].get("n") for f in files[:3]] == [1, 2, 3]  # oldest first
    assert [f.path.suffix for f in files] == [".jsonl"] * 3 + [".mcap"]
    assert files[-1].run == 4 and (tmp_path / "run.mcap").is_symlink()
