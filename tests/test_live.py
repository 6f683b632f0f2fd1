"""The live view (onboard/live.py): a Foxglove WebSocket server with the run log's channels, fed off
the control loop's thread. Real sockets, the real foxglove-sdk server, a real WebSocket client
(onboard/live_client.py), the lockstep simulator through the CLI, and mcap_ros2's decoder on the
bytes that arrive."""

import json
import socket
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("foxglove", reason="the live extra (foxglove-sdk) is not installed")

from mcap_ros2._dynamic import generate_dynamic

from onboard import channels
from onboard.cli import main
from onboard.config import ConfigError, LiveSection, config_from_dict, load_config
from onboard.live import LiveUnavailable, LiveView, start_live
from onboard.live_client import ConnectionClosed, FoxgloveClient, Message

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.yaml"
LAYOUT = ROOT / "config" / "foxglove-layout.json"
TIMEOUT_S = 180.0  # generous bounds on a slow, shared CPU: never timing assertions


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sim_config_file(tmp_path: Path, **live) -> Path:
    """config/sim.yaml with a ``live:`` section."""
    import yaml

    data = yaml.safe_load(SIM.read_text())
    data["live"] = live
    path = tmp_path / "sim.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def topics() -> set[str]:
    return {c.topic for c in channels.CHANNELS}


def test_the_lockstep_sim_with_live_serves_every_channel_with_the_logs_schemas_and_bytes(tmp_path, capsys):
    """`cfu-onboard --sim --lockstep --live PORT`: a WebSocket client sees every channel advertised
    with its ROS 2 schema (ros2msg, cdr), subscribes to all, and receives messages on each that
    mcap_ros2 decodes; the run waits for it (live.wait_for_viewer_s)."""
    port = free_port()
    cfg = sim_config_file(tmp_path, wait_for_viewer_s=TIMEOUT_S, max_rate_hz=50.0)
    result: dict = {}
    run = threading.Thread(target=lambda: result.setdefault("rc", main(["--sim", "--lockstep", "--config", str(cfg), "--live", str(port),
                                                                         "--run-dir", str(tmp_path / "run"), "--time-limit", "20"])))
    run.start()
    got: dict[str, list[Message]] = {}
    try:
        with FoxgloveClient.connect("127.0.0.1", port, timeout_s=TIMEOUT_S) as client:
            advertised = client.wait_for_channels(topics(), timeout_s=TIMEOUT_S)
            by_topic = {c["topic"]: c for c in advertised.values()}
            for spec in channels.CHANNELS:
                ch = by_topic[spec.topic]
                assert (ch["schemaName"], ch["schemaEncoding"], ch["encoding"]) == (spec.schema_name, "ros2msg", "cdr")
                assert ch["schema"] == spec.schema_text
            client.subscribe(advertised)
            deadline = time.monotonic() + TIMEOUT_S
            while set(got) < topics() and time.monotonic() < deadline:
                try:
                    m = client.receive(timeout_s=5.0)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the run ended, and the server with it
                    break
                if isinstance(m, Message):
                    got.setdefault(m.topic, []).append(m)
    finally:
        run.join(TIMEOUT_S)
    assert not run.is_alive() and result.get("rc") in (0, 1), result
    assert set(got) == topics(), f"no message on {sorted(topics() - set(got))}"
    # The bytes are the run log's: the MCAP holds messages the viewer got (same topic, log time and
    # CDR bytes) on every channel, and mcap_ros2 decodes each with the advertised schema.
    logged = logged_messages(tmp_path / "run")
    for spec in channels.CHANNELS:
        decode = generate_dynamic(spec.schema_name, spec.schema_text)[spec.schema_name]
        for m in got[spec.topic]:
            decode(m.data)
        same = [m for m in got[spec.topic] if logged.get((spec.topic, m.log_time_ns)) == m.data]
        assert same, f"{spec.topic}: none of {len(got[spec.topic])} messages is in the MCAP"
    frames = {decode_frame(spec, got[spec.topic][-1].data) for spec in channels.CHANNELS} - {None}
    assert frames <= {"map", "base_link", "laser", ""}, frames  # REP-105's names


def logged_messages(run_dir: Path) -> dict[tuple[str, int], bytes]:
    """``{(topic, log time): bytes}`` of a run folder's MCAP (mcap's own reader)."""
    from mcap.reader import make_reader

    out = {}
    for part in sorted(run_dir.glob("run-*.mcap")):
        with open(part, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                out[(channel.topic, message.log_time)] = message.data
    return out


def decode_frame(spec, data: bytes) -> str | None:
    """The message's ``header.frame_id`` (None for a type without a header)."""
    msg = generate_dynamic(spec.schema_name, spec.schema_text)[spec.schema_name](data)
    header = getattr(msg, "header", None)
    return None if header is None else header.frame_id


def lockstep_records(tmp_path: Path, name: str, live: LiveView | None = None, time_limit_s: float = 30.0) -> list[dict]:
    """A lockstep run of config/sim.yaml with a run log (its records offered to ``live``), on past
    the arrival (7.5 s) to ``time_limit_s``; the commands it sent, cycle by cycle."""
    from onboard.lockstep import LockstepSim
    from onboard.planner import build_controller
    from onboard.runlog import RunLog
    from onboard.sim import load_world, sim_config

    cfg = sim_config(load_config(SIM))
    world = load_world(cfg)
    controller, _ = build_controller(cfg)
    run_log = RunLog.for_config(tmp_path / name, cfg.log)
    if live is not None:
        run_log.subscribe(live.offer)
    sim = LockstepSim(cfg, controller, world.grid, world.mission, 0.02, run_log)
    try:
        res = sim.run(time_limit_s, stop_on_arrival=False)
    finally:
        sim.close()
    return [{k: r[k] for k in ("t", "steer_rad", "speed_mps") if k in r} for r in res.records]


class _Stuck:
    """Channels whose conversion never returns (until released): a publisher that cannot keep up."""

    def __init__(self):
        self.release = threading.Event()
        self.entered = threading.Event()

    def messages(self, kind, record, default_stamp_ns=0):
        self.entered.set()
        self.release.wait(TIMEOUT_S)
        return []

    def as_channels(self):
        return channels.CHANNELS, self.messages, channels.encode


@pytest.fixture(scope="module")
def plain_commands(tmp_path_factory) -> list[dict]:
    """The commands of the lockstep run without a live view."""
    return lockstep_records(tmp_path_factory.mktemp("plain"), "plain")


def test_a_publisher_that_cannot_keep_up_never_slows_or_changes_the_lockstep_loop(tmp_path, plain_commands):
    """The hand-off is one slot per record kind, newest wins: with the publisher stuck in its first
    conversion the run still ends, sends the commands a run without the view sends, and every
    record after the first batch but the newest of each kind is counted as dropped."""
    stuck = _Stuck()
    with LiveView("127.0.0.1", 0, channels=stuck.as_channels()) as live, FoxgloveClient.connect("127.0.0.1", live.port) as client:
        client.subscribe(client.wait_for_channels(topics()))
        assert live.wait_for_viewer(TIMEOUT_S, settle_s=0.2)
        commands = lockstep_records(tmp_path, "live", live)
        stats = live.stats()
        assert stuck.entered.is_set()  # the publisher did take a batch, and is stuck in it
        stuck.release.set()
    assert commands == plain_commands
    kinds = stats["offered_by_kind"]
    assert stats["offered"] > 500 and {"scan", "pose", "cycle"} <= set(kinds)
    assert stats["dropped"] >= stats["offered"] - 2 * len(kinds)  # at most a first batch and one pending per kind got through
    assert stats["dropped_by_kind"]["pose"] > 0 and stats["dropped_by_kind"]["cycle"] > 0


def test_a_viewer_that_stops_reading_does_not_hold_the_publisher_or_the_loop(tmp_path, plain_commands):
    """A viewer with a tiny receive window subscribes to everything and stops reading: the
    publisher goes on publishing (the server drops the viewer's backlog: when it reads again it
    gets a fraction of what was published), and the run's commands are those of a run without the
    view."""
    with LiveView("127.0.0.1", 0, max_rate_hz=200.0, backlog_messages=16) as live:
        with FoxgloveClient.connect("127.0.0.1", live.port, receive_buffer_bytes=4096) as client:
            client.subscribe(client.wait_for_channels(topics()))
            assert live.wait_for_viewer(TIMEOUT_S, settle_s=0.2)
            commands = lockstep_records(tmp_path, "live", live)  # the viewer reads nothing meanwhile
            time.sleep(0.5)  # the publisher's last batch
            stats = live.stats()
            received = 0
            try:
                while True:  # what reaches the viewer now: its socket buffers and the server's backlog
                    received += isinstance(client.receive(timeout_s=2.0), Message)
            except TimeoutError:
                pass
    assert commands == plain_commands
    assert stats["errors"] == 0
    # The premise: more was published than a socket's send buffer takes (Linux: tcp_wmem's 4 MB at most).
    assert stats["published_bytes"] > 4 << 20, (received, stats)
    assert received < stats["published"] / 2, (received, stats)


def test_without_a_run_folder_the_live_view_still_gets_the_records(tmp_path, monkeypatch):
    """The robot with ``log.run_dir`` empty and ``--live``: a run log of records only
    (``RunLog.records_only``) feeds the view and writes nothing."""
    from onboard.lockstep import LockstepSim
    from onboard.planner import build_controller
    from onboard.runlog import RunLog
    from onboard.sim import load_world, sim_config

    monkeypatch.chdir(tmp_path)
    cfg = sim_config(load_config(SIM))
    world = load_world(cfg)
    controller, _ = build_controller(cfg)
    run_log = RunLog.records_only(cfg.log)
    live = start_live(LiveSection(enabled=True, port=0), run_log)  # as the robot's CLI does
    assert live is not None
    with live, FoxgloveClient.connect("127.0.0.1", live.port) as client:
        wanted = {cid for cid, c in client.wait_for_channels(topics()).items() if c["topic"] in {"/ackermann_cmd", "/cfu/rollouts"}}
        client.subscribe(wanted)
        assert live.wait_for_viewer(TIMEOUT_S, settle_s=0.2)
        sim = LockstepSim(cfg, controller, world.grid, world.mission, 0.02, run_log)
        try:
            sim.run(3.0)
        finally:
            sim.close()
        seen = set()
        while seen != {"/ackermann_cmd", "/cfu/rollouts"}:
            m = client.receive(TIMEOUT_S)
            if isinstance(m, Message):
                seen.add(m.topic)
        kinds = live.stats()["offered_by_kind"]
    assert {"config", "scan", "pose", "cycle", "summary"} <= set(kinds)
    assert list(tmp_path.iterdir()) == []  # no file, no folder


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="OS thread names and priorities are read from /proc")
def test_the_publisher_is_a_named_thread_below_the_loops_priority():
    """``top -H`` shows it as "live"; nice 10 more than the process (the loop's threads)."""
    import os

    def nice_of(stat: str) -> int:
        return int(stat.rsplit(")", 1)[1].split()[16])  # field 19 of /proc/<pid>/task/<tid>/stat

    base = nice_of(Path("/proc/self/stat").read_text())
    with LiveView("127.0.0.1", 0):
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            tasks = {(t / "comm").read_text().strip(): t for t in Path(f"/proc/{os.getpid()}/task").iterdir()}
            if "live" in tasks or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        assert "live" in tasks
        want = min(19, base + 10)
        while nice_of((tasks["live"] / "stat").read_text()) != want and time.monotonic() < deadline:
            time.sleep(0.01)  # it names itself first, then lowers its priority
        assert nice_of((tasks["live"] / "stat").read_text()) == want


def test_the_live_section_refuses_a_network_host_unless_allowed():
    with pytest.raises(ConfigError, match=r"live\.host: '0\.0\.0\.0' is not a loopback address.*live\.allow_remote"):
        config_from_dict({"live": {"host": "0.0.0.0"}})
    assert config_from_dict({"live": {"host": "0.0.0.0", "allow_remote": True}}).live.host == "0.0.0.0"
    assert config_from_dict({"live": {"host": "::1"}}).live.host == "::1"
    with pytest.raises(ConfigError, match=r"live\.port: must be <= 65535"):
        config_from_dict({"live": {"port": 70000}})
    with pytest.raises(LiveUnavailable, match="allow_remote"):
        LiveView("192.168.1.10")


def test_a_port_in_use_is_a_clear_startup_error(tmp_path, capsys):
    with LiveView("127.0.0.1", 0) as first:
        with pytest.raises(LiveUnavailable, match=rf"live\.port: cannot serve ws://127\.0\.0\.1:{first.port}"):
            LiveView("127.0.0.1", first.port).start()
        cfg = sim_config_file(tmp_path, port=first.port)
        assert main(["--sim", "--lockstep", "--config", str(cfg), "--live", "--run-dir", str(tmp_path / "run"), "--time-limit", "1"]) == 2
        assert f"live.port: cannot serve ws://127.0.0.1:{first.port}" in capsys.readouterr().err


def test_check_config_names_a_live_port_in_use_and_a_missing_sdk(tmp_path, monkeypatch):
    from onboard.cli import check_config

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cfg = sim_config_file(tmp_path, enabled=True, port=port)
        assert any(p.startswith(f"live.port: cannot bind 127.0.0.1:{port}") for p in check_config(cfg, sim=True))
    assert not [p for p in check_config(cfg, sim=True) if p.startswith("live.")]  # free again
    monkeypatch.setitem(sys.modules, "foxglove", None)
    assert any(p.startswith("live.enabled: foxglove-sdk cannot be imported") and "cfu-onboard[live]" in p for p in check_config(cfg, sim=True))


def test_live_without_foxglove_sdk_names_the_extra(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "foxglove", None)  # import foxglove raises ImportError
    assert main(["--sim", "--lockstep", "--live", "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "--live: foxglove-sdk cannot be imported" in err and "pip install 'cfu-onboard[live]'" in err
    with pytest.raises(LiveUnavailable, match=r"cfu-onboard\[live\]"):
        LiveView("127.0.0.1", 0).start()
    assert main(["--sim", "--lockstep", "--live", "70000"]) == 2
    assert "--live: port must be in [0, 65535], got 70000" in capsys.readouterr().err


def test_a_late_viewer_gets_the_latest_of_each_kind_like_a_latched_topic():
    """Records offered before anyone looked (the route and the map are written once) reach a
    viewer that subscribes afterwards."""
    sent = []

    def messages(kind, record, default_stamp_ns=0):
        sent.append(kind)
        return [(spec.topic, 1, {}) for spec in channels.CHANNELS[:1]] if kind == "config" else []

    first = channels.CHANNELS[0]
    with LiveView("127.0.0.1", 0, channels=(channels.CHANNELS, messages, lambda topic, msg: b"\x00\x01\x00\x00route")) as live:
        live.offer("config", {"route": 1})
        time.sleep(0.2)  # nobody subscribed: nothing converted
        assert sent == []
        with FoxgloveClient.connect("127.0.0.1", live.port) as client:
            chans = client.wait_for_channels(topics())
            client.subscribe([cid for cid, c in chans.items() if c["topic"] == first.topic])
            m = client.receive(TIMEOUT_S)
            while not isinstance(m, Message):
                m = client.receive(TIMEOUT_S)
    assert (m.topic, m.data) == (first.topic, b"\x00\x01\x00\x00route")
    assert sent == ["config"]


def _schema_fields(schema_name: str, schema_text: str) -> dict[str, dict[str, str]]:
    """``{type: {field: field type}}`` of a ros2msg definition and the definitions it carries."""
    sections = {schema_name.replace("/msg/", "/"): []}
    current = sections[schema_name.replace("/msg/", "/")]
    for line in schema_text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("==="):
            continue
        if line.startswith("MSG: "):
            current = sections.setdefault(line[5:].strip().replace("/msg/", "/"), [])
            continue
        parts = line.split()
        if len(parts) >= 2 and "=" not in parts[1]:  # a constant is "type NAME=value"
            current.append((parts[1], parts[0]))
    return {t: dict(fields) for t, fields in sections.items()}


def _resolve(path: str, schema_name: str, schema_text: str) -> None:
    """Raise AssertionError unless the message path's fields (``drive.speed``, ``status[0].level``) exist."""
    import re

    types = _schema_fields(schema_name, schema_text)
    here = schema_name.replace("/msg/", "/")
    package = here.split("/")[0]
    for name in filter(None, re.sub(r"\[[^\]]*\]|\{[^}]*\}|@\w+", "", path).split(".")):
        fields = types.get(here)
        assert fields is not None and name in fields, f"{path}: no field {name!r} in {here} ({sorted(fields or {})})"
        t = re.sub(r"\[.*\]|<=\d+", "", fields[name])
        here = t.replace("/msg/", "/") if "/" in t else (f"{package}/{t}" if f"{package}/{t}" in types else t)
        if here == "Header":
            here = "std_msgs/Header"
        package = here.split("/")[0]


def layout_topics(layout: dict) -> dict[str, list[str]]:
    """``{topic: [message paths]}`` of every panel in a Foxglove layout (3D topics, plot series,
    raw messages, diagnostics, state transitions)."""
    out: dict[str, list[str]] = {}

    def add(message_path: str) -> None:
        topic, _, rest = message_path.partition(".")
        out.setdefault(topic, []).append(rest)

    for panel_id, cfg in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            for topic, settings in cfg.get("topics", {}).items():
                if settings.get("visible", True):
                    add(topic)
        for series in cfg.get("paths", []):
            add(series["value"])
        for key in ("topicPath", "topicToRender"):
            if key in cfg:
                add(cfg[key])
    return out


def test_the_foxglove_layout_shows_the_channels_it_names(tmp_path):
    """config/foxglove-layout.json: a layout Foxglove imports (configById + a mosaic of its panels),
    whose every topic is a live channel and every message path a field of that channel's schema;
    the 3D panel shows the scan, pose, route, executed plan, rollouts and local map."""
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "globalVariables", "userNodes", "layout"} <= set(layout)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    specs = {c.topic: c for c in channels.CHANNELS}
    named = layout_topics(layout)
    assert set(named) <= set(specs), f"the layout names topics that are no channel: {sorted(set(named) - set(specs))}"
    for topic, paths in named.items():
        for path in paths:
            _resolve(path, specs[topic].schema_name, specs[topic].schema_text)
    three_d = next(cfg for pid, cfg in layout["configById"].items() if pid.startswith("3D!"))
    shown = {specs[t].schema_name for t, s in three_d["topics"].items() if s.get("visible", True)}
    assert {"sensor_msgs/msg/LaserScan", "nav_msgs/msg/OccupancyGrid", "nav_msgs/msg/Path", "visualization_msgs/msg/MarkerArray"} <= shown
    paths_shown = [t for t, s in three_d["topics"].items() if specs[t].schema_name == "nav_msgs/msg/Path"]
    assert len(paths_shown) >= 2  # the route and the executed plan
    kinds = {pid.split("!")[0] for pid in layout["configById"]}
    assert {"3D", "Plot", "RawMessages"} <= kinds and kinds & {"DiagnosticSummary", "DiagnosticStatusPanel"}
    # The check itself catches a wrong field.
    with pytest.raises(AssertionError, match="no field 'speeed'"):
        cmd = next(c for c in channels.CHANNELS if c.schema_name.endswith("AckermannDriveStamped"))
        _resolve("drive.speeed", cmd.schema_name, cmd.schema_text)
