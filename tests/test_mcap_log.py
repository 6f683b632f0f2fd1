"""The run log is MCAP (onboard.runlog): a lockstep run's file opens in readers that are not this
project's (mcap's own reader with mcap-ros2-support's decoder, and rosbags), with every channel,
its ROS 2 type, monotonic log times and REP-103 frames; it replays to the logged commands; a file
torn by a crash still classifies and replays up to its tear. No clock is read (lockstep)."""

import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from onboard import channels
from onboard.cli import main
from onboard.config import load_config
from onboard.replay import read_log, replay, replay_ok
from onboard.runlog import LINK_NAME, classify_run, read_records, run_files
from onboard.sim import run_lockstep, sim_config

ROOT = Path(__file__).resolve().parents[1]
ROBOT_LOCAL = {"/local_plan", "/cfu/local_map", "/ackermann_cmd", "/cfu/critics", "/cfu/cycle"}


def _config():
    """Plain MPPI at K = 512 and 1 m/s on the S-turn (the route from the world's planner): fast."""
    cfg = load_config(ROOT / "config" / "sim.yaml")
    cfg = sim_config(replace(cfg, sim=replace(cfg.sim, world=str(ROOT / "config" / "worlds" / "s_turn.yaml"), goal_xy_m=(3.0, 5.4))))
    mpc = cfg.control.mpc
    mpc = replace(mpc, budget=512, vehicle=replace(mpc.vehicle, max_speed_mps=1.0))
    return replace(cfg, control=replace(cfg.control, controller="mppi", mpc=mpc))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    res = run_lockstep(_config(), folder, time_limit_s=3.0)
    assert res.summary.cycles > 20
    return folder, (folder / LINK_NAME).resolve()


def test_mcaps_own_reader_finds_every_channel_with_its_schema_monotonic_times_and_rep103_frames(run):
    _, path = run
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and reader.get_header().profile == "ros2"
        found = {c.topic: (summary.schemas.get(c.schema_id), c.message_encoding) for c in summary.channels.values()}
        for c in channels.CHANNELS:
            schema, encoding = found[c.topic]
            assert (schema.name, schema.encoding, encoding) == (c.schema_name, "ros2msg", "cdr"), c.topic
        assert found["/cfu/record"] == (None, "json")
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert all(counts.get(c.topic, 0) > 0 for c in channels.CHANNELS), counts
        last: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):  # in the order written
            assert message.log_time >= last.get(channel.topic, 0), channel.topic  # each channel's times never go back
            last[channel.topic] = message.log_time
        assert set(last) == {c.topic for c in channels.CHANNELS} | {"/cfu/record"}
        frames: dict[str, set] = {}
        steps = _config().control.mpc.steps
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(topics=[c.topic for c in channels.CHANNELS]):
            t = channel.topic
            if t in ("/tf", "/tf_static"):
                frames.setdefault(t, set()).update((x.header.frame_id, x.child_frame_id) for x in decoded.transforms)
            elif t == "/cfu/rollouts":
                frames.setdefault(t, set()).update(m.header.frame_id for m in decoded.markers)
                clear, lines = decoded.markers  # a DELETEALL, then the thinned rollouts (K = 512) as one LINE_LIST
                assert (clear.action, lines.type) == (3, 5) and len(lines.points) == channels.ROLLOUTS_SHOWN * 2 * steps
            elif hasattr(decoded, "header"):
                frames.setdefault(t, set()).add(decoded.header.frame_id)
    assert frames["/scan"] == {"laser"}
    assert frames["/pose"] == frames["/plan"] == frames["/goal_pose"] == {"map"}
    assert frames["/tf"] == {("map", "base_link")} and frames["/tf_static"] == {("base_link", "laser")}
    assert frames["/cfu/rollouts"] == {"base_link"}
    assert all(frames[t] == {"base_link"} for t in ROBOT_LOCAL), {t: frames[t] for t in ROBOT_LOCAL}


def test_rosbags_reads_the_bare_mcap(run):
    # rosbags opens a .mcap file as rosbag2 storage by itself (rosbags.rosbag2.Reader: a file with
    # the '.mcap' suffix; no metadata.yaml needed); AnyReader takes its type definitions from it.
    from rosbags.highlevel import AnyReader

    _, path = run
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert {c.topic: c.schema_name for c in channels.CHANNELS}.items() <= types.items()
        seen: dict[str, int] = {}
        ros = [c for c in reader.connections if c.topic != "/cfu/record"]
        for conn, _t, raw in reader.messages(connections=ros):
            msg = reader.deserialize(raw, conn.msgtype)
            seen[conn.topic] = seen.get(conn.topic, 0) + 1
            if conn.topic == "/scan":
                assert len(msg.ranges) == 1600 and msg.header.frame_id == "laser"
            if conn.topic == "/ackermann_cmd":
                assert abs(msg.drive.steering_angle) <= 1.0
    assert set(seen) == {c.topic for c in channels.CHANNELS}


def test_the_mcap_replays_to_the_logged_commands_from_the_folder_the_link_or_the_part(run, capsys):
    folder, path = run
    report = replay(path)
    assert report["exact"] and report["cycles_compared"] > 20 and report["agreement"] >= 0.99, report
    assert read_log(folder) == read_log(folder / LINK_NAME) == read_log(path)
    assert main(["replay", str(folder)]) == 0
    assert json.loads(capsys.readouterr().out)["agreement"] >= 0.99


def test_log_to_jsonl_writes_the_records_as_lines(run, tmp_path):
    folder, path = run
    out = tmp_path / "run.jsonl"
    assert main(["log-to-jsonl", str(folder / LINK_NAME), str(out)]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert rows == read_records(path) and {"config", "scan", "pose", "cycle", "summary"} <= {r["type"] for r in rows}
    assert replay(out)["agreement"] >= 0.99  # the old form still replays
    assert main(["log-to-jsonl", str(tmp_path / "nothing-here")]) == 2


def test_a_run_log_subscriber_gets_every_record_and_the_cycle_view(tmp_path, monkeypatch):
    import onboard.sim

    seen: list[tuple[str, dict]] = []
    made = onboard.sim._run_log

    def with_subscriber(config, run_dir):
        log = made(config, run_dir)
        log.subscribe(lambda kind, record: seen.append((kind, record)))
        log.subscribe(lambda kind, record: 1 / 0)  # a failing viewer: logged, the run goes on
        return log

    monkeypatch.setattr(onboard.sim, "_run_log", with_subscriber)
    cfg = _config()
    run_lockstep(cfg, tmp_path, time_limit_s=1.5)
    records = read_log(tmp_path)
    assert [k for k, _ in seen] == [r["type"] for r in records]
    views = [r[channels.VIEW_KEY] for k, r in seen if k == "cycle" and channels.VIEW_KEY in r]
    states = cfg.control.mpc.steps + 1
    assert views and all(v["rollouts_xy"].shape == (channels.ROLLOUTS_SHOWN, states, 2) and v["plan_states"].shape == (states, 4) for v in views)
    assert all(list(v["rollout_costs"]) == sorted(v["rollout_costs"]) for v in views)  # evenly spaced in cost rank: cheapest first
    assert all(channels.VIEW_KEY not in r for r in records)  # the arrays never reach the JSON record


class Crash(Exception):
    pass


def test_a_crash_leaves_a_torn_mcap_that_classifies_and_replays_up_to_the_tear(tmp_path):
    def crash(sim, t):
        if t >= 1.5:
            raise Crash("the process dies (no summary, no MCAP footer)")

    folder = tmp_path / "runs"
    with pytest.raises(Crash):
        run_lockstep(_config(), folder, time_limit_s=3.0, hooks=crash)
    (part,) = run_files(folder)
    assert classify_run(part.path) == "crash"
    with open(part.path, "rb") as f, pytest.raises(Exception):  # noqa: B017 - mcap's reader needs the footer this file lacks
        list(make_reader(f).iter_messages())
    rows = read_records(part.path)
    planned = [r for r in rows if r["type"] == "cycle" and "planned" in r]
    assert rows[0]["type"] == "sim" and rows[1]["type"] == "config" and len(planned) > 5
    report = replay(part.path)
    assert replay_ok(report) and report["cycles_compared"] == len(planned)
    # Cut anywhere (inside a chunk, inside a record header): what comes before the cut still reads and replays.
    size = part.path.stat().st_size
    for cut in (size - 7, size // 2 + 3, size // 3):
        torn = tmp_path / f"torn-{cut}" / part.path.name
        torn.parent.mkdir()
        shutil.copyfile(part.path, torn)
        with open(torn, "r+b") as f:
            f.truncate(cut)
        got = read_records(torn)
        assert 0 < len(got) <= len(rows) and got == rows[: len(got)]
        assert cut == size - 7 or len(got) < len(rows)
        assert classify_run(torn) == "crash"
        assert replay_ok(replay(torn))


def test_without_log_rollouts_the_file_has_none_and_a_subscriber_still_gets_them(tmp_path):
    import numpy as np

    from onboard.runlog import RunLog, iter_messages

    view = {"rollouts_xy": np.zeros((4, 3, 2), np.float32), "rollout_costs": np.arange(4.0), "plan_states": np.zeros((3, 4), np.float32)}
    got = []
    for rollouts in (True, False):
        log = RunLog(tmp_path / str(rollouts) / LINK_NAME, rollouts=rollouts)
        log.subscribe(lambda kind, record: got.append(record))
        log.write("cycle", t=1.0, planned=[0.0, 1.0], cmd=[0.0, 1.0], brake=False, armed=True, reason="", **{channels.VIEW_KEY: view})
        log.close()
        topics = {t for t, _, _ in iter_messages((tmp_path / str(rollouts) / LINK_NAME).resolve())}
        assert ("/cfu/rollouts" in topics) == rollouts and "/local_plan" in topics
    assert all(r[channels.VIEW_KEY]["rollouts_xy"] is view["rollouts_xy"] for r in got)


def test_records_without_a_time_are_logged_at_the_runs_clock(tmp_path):
    # On the robot the clock is monotonic (hours since boot): the config record and the summary
    # must sit at that time, or a viewer's timeline would run from 0 to the first scan.
    from onboard.config import RobotConfig
    from onboard.runlog import RunLog

    log = RunLog(tmp_path / LINK_NAME)
    now = [5000.0]
    log.clock_s = lambda: now[0]
    log.header(RobotConfig(), None)
    log.write("pose", stamp_s=5000.05, x_m=0.0, y_m=0.0, yaw_rad=0.0, frame=1)
    now[0] = 5001.0
    log.write("summary", outcome="stopped", faults={})
    log.close()
    with open((tmp_path / LINK_NAME).resolve(), "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        times = {c.topic: m.log_time for _, c, m in reader.iter_messages()}
    assert stats.message_start_time == 5_000_000_000_000 and stats.message_end_time == 5_001_000_000_000
    assert times["/tf_static"] == 5_000_000_000_000 and times["/diagnostics"] == 5_001_000_000_000
