"""The command socket of a running service and ``cfu-onboard ctl``: every command, and refused input
that changes nothing (docs/safety.md, row "operator")."""

import asyncio
import json
import os
import stat
from dataclasses import replace
from pathlib import Path

import pytest

from cfu.maps import load_map
from onboard.commands import MAX_WAYPOINTS, CommandServer, make_navigator, read_route_file, send_command
from onboard.config import load_config
from onboard.core import ControlCore
from onboard.planner import build_controller

ROOT = Path(__file__).resolve().parents[1]
OFFICE = ROOT / "config" / "worlds" / "office.yaml"


class _Runtime:
    """What the command server needs of a running runtime."""

    def __init__(self, core):
        self.core = core
        self.rearms = 0

    def status_text(self) -> str:
        return self.core.status_text()

    def request_rearm(self, who: str = "") -> str:
        self.rearms += 1
        self.rearmed_by = who
        return self.core.safety.request_rearm(0.0, who)


@pytest.fixture()
def served(tmp_path):
    """A command server over a real UNIX socket, with the office map and a pose in a room."""
    cfg = load_config(ROOT / "config" / "sim_route.yaml")
    cfg = replace(cfg, control=replace(cfg.control, controller="mppi"))
    controller, _ = build_controller(cfg)
    core = ControlCore(cfg, controller)
    core.on_pose(0.0, 1.675, 10.875, 0.0)
    grid, _ = load_map(OFFICE)
    nav = make_navigator(cfg, grid)
    nav.state["pose"] = lambda: (core.poses.latest.x_m, core.poses.latest.y_m)
    rt = _Runtime(core)
    path = tmp_path / "run" / "control.sock"
    loop = asyncio.new_event_loop()
    server = CommandServer(path, rt, nav)
    loop.run_until_complete(server.start())

    def call(request: dict) -> dict:
        fut = loop.run_in_executor(None, send_command, path, request)
        return loop.run_until_complete(fut)

    def raw(data: bytes) -> bytes:
        import socket

        def exchange():
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(10)
                s.connect(str(path))
                s.sendall(data)
                return s.recv(4096)

        return loop.run_until_complete(loop.run_in_executor(None, exchange))

    call.raw = raw
    yield call, core, rt, path
    loop.run_until_complete(server.stop())
    loop.close()


def test_the_socket_is_for_the_service_user_and_group_only(served):
    _, _, _, path = served
    mode = stat.S_IMODE(os.stat(path).st_mode)
    assert mode == 0o660 and stat.S_ISSOCK(os.stat(path).st_mode)


def test_goal_gets_a_route_from_the_global_planner(served):
    call, core, _, _ = served
    reply = call({"cmd": "goal", "x": 15.725, "y": 10.975})
    assert reply["ok"] and "route" in reply["message"]
    assert core.mission is not None and core.mission.route is not None and core.mission.length_m > 15.0
    status = call({"cmd": "status"})["status"]
    assert status["goal"] == pytest.approx([15.725, 10.975]) and status["route_m"] > 15.0


def test_a_goal_pose_with_its_own_tolerances_and_bad_ones_refused(served):
    call, core, _, _ = served
    reply = call({"cmd": "goal", "x": 15.725, "y": 10.975, "yaw": 1.2, "xy_tolerance": 0.2, "yaw_tolerance": 0.3})
    assert reply["ok"] and "facing 1.20 rad" in reply["message"], reply
    m = core.mission
    assert m.goal_yaw == pytest.approx(1.2) and m.xy_tolerance_m == 0.2 and m.yaw_tolerance_rad == 0.3
    assert call({"cmd": "status"})["status"]["goal_yaw"] == pytest.approx(1.2)
    for bad, words in (({"yaw": "north"}, "'yaw' must be a finite number"), ({"yaw_tolerance": 4.0}, "'yaw_tolerance' 4.0 is outside"),
                       ({"xy_tolerance": 0.0}, "'xy_tolerance' 0.0 is outside")):
        reply = call({"cmd": "goal", "x": 15.725, "y": 10.975, **bad})
        assert not reply["ok"] and words in reply["message"], reply
    assert core.mission is m  # a refused goal changes nothing


def test_route_file_rearm_cancel_status(served, tmp_path):
    call, core, rt, _ = served
    f = tmp_path / "route.txt"
    f.write_text("# x y\n1.7 10.0\n1.7 8.8\n3.0 7.5\n")
    reply = call({"cmd": "route", "waypoints": read_route_file(f)})
    assert reply["ok"] and core.mission.goal.tolist() == [3.0, 7.5] and len(core.mission.route) == 3
    reply = call({"cmd": "rearm"})
    assert reply["ok"] and rt.rearms == 1
    assert call({"cmd": "cancel"})["ok"] and core.mission is None
    assert call({"cmd": "status"})["status"]["goal"] is None


@pytest.mark.parametrize("request_, words", [
    ({"cmd": "goal", "x": float("nan"), "y": 3.0}, "not finite"),
    ({"cmd": "goal", "x": "far", "y": 3.0}, "two numbers"),
    ({"cmd": "goal", "x": 200.0, "y": 3.0}, "outside the map"),
    ({"cmd": "goal", "x": 0.02, "y": 5.0}, "obstacle"),
    ({"cmd": "route", "waypoints": []}, "non-empty list"),
    ({"cmd": "route", "waypoints": [[1.0, 2.0], [1.0]]}, "route[1]"),
    ({"cmd": "route", "waypoints": [[0.0, 0.0]] * (MAX_WAYPOINTS + 1)}, "at most"),
    ({"cmd": "fly"}, "unknown command"),
    ({"x": 1.0}, '"cmd"'),
])
def test_bad_commands_are_refused_and_change_nothing(served, request_, words):
    call, core, _, _ = served
    call({"cmd": "goal", "x": 15.725, "y": 10.975})
    before = core.mission
    reply = call(request_)
    assert not reply["ok"] and words in reply["message"]
    assert core.mission is before


def test_junk_bytes_on_the_socket_get_an_answer_not_a_crash(served):
    call, core, _, path = served
    reply = json.loads(call.raw(b"\xff\xfe not json\n"))
    assert not reply["ok"] and "not JSON" in reply["message"]
    assert call({"cmd": "status"})["ok"]


def test_ctl_exits_2_without_a_running_service(tmp_path, capsys):
    from onboard.cli import main

    assert main(["ctl", "--socket", str(tmp_path / "none.sock"), "status"]) == 2
    assert "no running cfu-onboard" in capsys.readouterr().err
    bad = tmp_path / "route.txt"
    bad.write_text("1 2\n3\n")
    assert main(["ctl", "--socket", str(tmp_path / "none.sock"), "route", str(bad)]) == 2
    assert "route.txt:2" in capsys.readouterr().err


# -- the socket cannot defeat safety or stall the loop (issue 28, docs/safety.md "operator") ------------

import logging
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from onboard.config import OperatorSection

DEADMAN_S = 0.2  # safety.deadman_timeout_s: the longest silence of the control loop the robot tolerates
TICK_S = 0.05  # the stand-in control loop's period (on the same event loop as the server)


class _Socket:
    """A command server on its own event loop with a stand-in control loop (a coroutine that ticks
    every ``TICK_S``), and clients in threads. ``busy``: the loop thread's CPU time between two
    ticks, the time the socket's work held the loop (what the deadman would see on an idle robot
    computer), so the tests hold on a loaded machine too; ``gaps``: the wall-clock gaps, for the
    eye (benchmarks/bench_socket.py measures them in real time)."""

    def __init__(self, tmp_path, navigator=None, limits=None, pose=(1.0, 2.5, 0.0)):
        limits = limits or OperatorSection()
        cfg = load_config(ROOT / "config" / "sim.yaml")
        cfg = replace(cfg, control=replace(cfg.control, controller="mppi", map=""), operator=limits)
        controller, _ = build_controller(cfg)
        self.core = ControlCore(cfg, controller)
        if pose is not None:
            self.core.on_pose(0.0, *pose)
        if navigator is None:
            navigator = make_navigator(cfg, None)
            navigator.state["pose"] = lambda: None if self.core.poses.latest is None else (self.core.poses.latest.x_m, self.core.poses.latest.y_m)
        self.rt = _Runtime(self.core)
        self.path = tmp_path / "c.sock"
        self.loop = asyncio.new_event_loop()
        self.server = CommandServer(self.path, self.rt, navigator, limits=limits)
        self.loop.run_until_complete(self.server.start())
        self.gaps: list[float] = []
        self.busy: list[float] = []
        self.loop_thread = None

    async def _ticker(self, stop: asyncio.Event):
        self.loop_thread = threading.get_ident()
        last, cpu = time.monotonic(), time.thread_time()
        while not stop.is_set():
            await asyncio.sleep(TICK_S)
            now, cpu_now = time.monotonic(), time.thread_time()
            self.gaps.append(now - last)
            self.busy.append(cpu_now - cpu)
            last, cpu = now, cpu_now

    def run(self, *clients):
        """Run the client functions (each in its own thread) while the loop ticks; their results.
        What exists now is frozen out of the collector, as the runtime does after its warm-up: a
        full collection of the whole test session's objects in the loop thread is not the socket's
        work (0.33 s of loop CPU once in the whole suite)."""
        import gc

        gc.freeze()
        async def main():
            stop = asyncio.Event()
            tick = asyncio.ensure_future(self._ticker(stop))
            with ThreadPoolExecutor(len(clients)) as pool:
                results = await asyncio.gather(*(self.loop.run_in_executor(pool, c) for c in clients))
            stop.set()
            await tick
            return results

        return self.loop.run_until_complete(main())

    def connect(self, timeout_s=10.0):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(timeout_s)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                s.connect(str(self.path))
                return s
            except BlockingIOError:  # the listen backlog is full: the server has not accepted yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.001)

    def close(self):
        self.loop.run_until_complete(self.server.stop())
        self.loop.close()


def _read_replies(s, n):
    buf = b""
    while buf.count(b"\n") < n:
        chunk = s.recv(1 << 16)
        if not chunk:
            break
        buf += chunk
    return [json.loads(line) for line in buf.splitlines()]


@pytest.fixture()
def sock(tmp_path):
    made = []

    def make(**kw):
        made.append(_Socket(tmp_path, **kw))
        return made[-1]

    yield make
    for m in made:
        m.close()


def test_malformed_requests_each_get_an_error_reply_and_a_log_line(sock, caplog):
    """A list, deep nesting, a 5000-digit number (Python's int-string limit), 1e999, NaN, bytes that
    are not UTF-8, an object without "cmd", a line over the limit: each gets its reply, on the same
    connection, and a warning in the log; the connection still serves a good request after them."""
    limits = OperatorSection(max_request_bytes=64 * 1024, requests_per_s=1000.0, request_burst=1000)
    srv = sock(limits=limits)
    bad = [b"[1, 2]", b"[" * 20_000 + b"]" * 20_000, b'{"cmd": "goal", "x": [[[[[[[[1]]]]]]]], "y": 0}',
           b'{"cmd": "goal", "x": 1' + b"7" * 5000 + b', "y": 0}', b'{"cmd": "goal", "x": 1e999, "y": 0}',
           b'{"cmd": "goal", "x": NaN, "y": 0}', b"\xff\xfe{}", b"{}", b'{"cmd": 5}', b'{"cmd": "x' + b"y" * 70_000 + b'"}', b"   "]
    expect = ['"cmd"', "nested deeper", "nested deeper", "digits", "not finite", "not finite", "not JSON", '"cmd"', '"cmd"',
              "at most 65536", "not JSON"]

    def client():
        with srv.connect() as s:
            s.sendall(b"\n".join(bad) + b'\n{"cmd": "status"}\n')
            return _read_replies(s, len(bad) + 1)

    caplog.set_level(logging.INFO, logger="onboard.commands")
    (replies,) = srv.run(client)
    assert len(replies) == len(bad) + 1
    for reply, words in zip(replies, expect):
        assert not reply["ok"] and words in reply["message"], (reply, words)
    assert replies[-1]["ok"] and "status" in replies[-1]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and r.getMessage().startswith("command ")]
    assert len(warnings) == len(bad) and all(f"uid {os.getuid()}" in r.getMessage() for r in warnings)
    assert srv.core.mission is None


def test_a_slow_planner_runs_off_the_loop_one_at_a_time_under_a_goal_flood(sock):
    """4 clients send 11 goals a second each while every plan takes 0.6 s (a sleeping fake): the
    loop keeps ticking (its longest gap stays under the deadman), one plan runs at a time (the others
    get "busy" or "rate limited"), and every request gets a reply."""
    running, seen = [0], {"max": 0, "threads": set()}
    lock = threading.Lock()

    def slow(goal, route):
        with lock:
            running[0] += 1
            seen["max"] = max(seen["max"], running[0])
            seen["threads"].add(threading.get_ident())
        time.sleep(0.6)
        with lock:
            running[0] -= 1
        from cfu.mission import Mission

        return Mission(goal.xy, None, MissionConfigForTests())

    srv = sock(navigator=slow)
    n = 17  # 1.5 s at 11/s

    def client(k):
        def run():
            with srv.connect(timeout_s=20.0) as s:
                for i in range(n):
                    s.sendall(json.dumps({"cmd": "goal", "x": 2.0 + 0.1 * i, "y": 2.5 + k}).encode() + b"\n")
                    time.sleep(1.0 / 11.0)
                return _read_replies(s, n)
        return run

    results = srv.run(*(client(k) for k in range(4)))
    replies = [r for rs in results for r in rs]
    assert len(replies) == 4 * n  # every request answered
    words = [r["message"].split(":")[0] for r in replies if not r["ok"]]
    assert "busy" in words and "rate limited" in words, words
    assert sum(r["ok"] for r in replies) >= 2
    assert seen["max"] == 1 and srv.loop_thread not in seen["threads"]
    assert max(srv.busy) < DEADMAN_S, (max(srv.busy), max(srv.gaps))


class MissionConfigForTests:
    lookahead_m = 2.0
    horizon_m = 4.0
    search_window_m = 3.0
    block_check_m = 2.0
    block_occupancy = 0.5
    replan_interval_s = 2.0
    lead_out_m = 0.0


def test_routes_of_the_most_points_are_checked_off_the_loop_and_bigger_ones_refused_unparsed(sock, monkeypatch):
    """The configured maximum (10,000 points, ~0.2 MB) is parsed within the line limit and checked
    in the planning thread; the issue's 100,000 points (2.2 MB) is over ``max_request_bytes``: read
    to its end, refused without parsing, answered. The loop's longest gap stays under the deadman."""
    from onboard import commands

    srv = sock()
    big = [[1.0 + 10.0 * i / 10_000, 2.5] for i in range(10_000)]
    huge = [[1.0 + 10.0 * i / 100_000, 2.5] for i in range(100_000)]
    payloads = [json.dumps({"cmd": "route", "waypoints": big}).encode(), json.dumps({"cmd": "route", "waypoints": huge}).encode(),
                json.dumps({"cmd": "route", "waypoints": big + [[1.0, 2.5]]}).encode()]
    assert len(payloads[0]) < OperatorSection().max_request_bytes < len(payloads[1])
    threads = set()
    check = commands.route_points

    def spy(pts, what="route"):
        threads.add(threading.get_ident())
        return check(pts, what)

    monkeypatch.setattr(commands, "route_points", spy)

    def client():
        out = []
        for p in payloads:
            with srv.connect(timeout_s=20.0) as s:
                try:
                    s.sendall(p + b"\n")
                except BrokenPipeError:
                    pass
                out += _read_replies(s, 1)
        return out

    (replies,) = srv.run(client)
    assert replies[0]["ok"] and "10000 waypoints" in replies[0]["message"], replies[0]
    assert not replies[1]["ok"] and "at most 262144" in replies[1]["message"]
    assert not replies[2]["ok"] and "at most 10000" in replies[2]["message"]
    assert threads and srv.loop_thread not in threads
    assert len(srv.core.mission.route) == 10_000
    assert max(srv.busy) < DEADMAN_S, (max(srv.busy), max(srv.gaps))


def test_connections_are_capped_and_idle_ones_closed(sock):
    """3000 connection attempts: ``max_connections`` (8) are served, every other one gets a reply
    and is closed; an idle connection is closed after ``idle_timeout_s`` with a reply. The loop's
    longest gap stays under the deadman."""
    srv = sock(limits=OperatorSection(idle_timeout_s=1.0))

    def client():
        socks, refused = [], 0
        for _ in range(3000):
            s = srv.connect()
            socks.append(s)
        t0 = time.monotonic()
        idle = []
        for s in socks:
            reply = _read_replies(s, 1)[0]
            if "too many connections" in reply["message"]:
                refused += 1
            else:
                assert "idle" in reply["message"], reply
                idle.append(time.monotonic() - t0)
            s.close()
        return refused, idle

    ((refused, idle),) = srv.run(client)
    # Never more than 8 open; a slot an idle connection freed may serve a later one (how many
    # depends on how fast the 3000 connect), but every attempt got its reply.
    assert srv.server.peak_connections == 8 and len(idle) >= 8 and refused + len(idle) == 3000 and refused >= 2900
    assert srv.server.refused_connections == refused and srv.server.connections == 0
    assert max(srv.busy) < DEADMAN_S, (max(srv.busy), max(srv.gaps))


def test_without_a_map_a_goal_is_bounded_by_its_distance_from_the_robot(sock):
    srv = sock()
    def call(req):
        return srv.run(lambda: send_command(srv.path, req))[0]
    reply = call({"cmd": "goal", "x": 1e6, "y": 1e6})
    assert not reply["ok"] and "operator.max_goal_distance_m" in reply["message"] and srv.core.mission is None
    reply = call({"cmd": "route", "waypoints": [[2.0, 2.5], [40.0, 2.5], [3.0, 2.5]]})
    assert not reply["ok"] and "route[1]" in reply["message"]
    assert call({"cmd": "goal", "x": 10.0, "y": 2.5})["ok"]  # 9 m ahead: within 15 m
    srv2 = sock(pose=None)
    reply = srv2.run(lambda: send_command(srv2.path, {"cmd": "goal", "x": 2.0, "y": 2.5}))[0]
    assert not reply["ok"] and "no pose yet" in reply["message"]


def test_a_plan_past_its_deadline_is_refused_and_the_socket_is_busy_until_it_returns(sock):
    release = threading.Event()

    def hung(goal, route):
        release.wait(10.0)
        from cfu.mission import Mission

        return Mission(goal.xy, None, MissionConfigForTests())

    srv = sock(navigator=hung, limits=OperatorSection(plan_timeout_s=0.3))

    def client():
        first = send_command(srv.path, {"cmd": "goal", "x": 2.0, "y": 2.5})
        second = send_command(srv.path, {"cmd": "goal", "x": 3.0, "y": 2.5})
        release.set()
        time.sleep(0.3)
        third = send_command(srv.path, {"cmd": "goal", "x": 4.0, "y": 2.5})
        return first, second, third

    ((first, second, third),) = srv.run(client)
    assert not first["ok"] and "operator.plan_timeout_s" in first["message"]
    assert not second["ok"] and second["message"].startswith("busy")
    assert third["ok"] and srv.core.mission.goal.tolist() == [4.0, 2.5]  # the late result was dropped
    assert max(srv.busy) < DEADMAN_S, (max(srv.busy), max(srv.gaps))


def test_rearm_over_the_socket_names_the_client_uid(sock):
    srv = sock()
    reply = srv.run(lambda: send_command(srv.path, {"cmd": "rearm"}))[0]
    assert reply["ok"] and srv.rt.rearmed_by.startswith(f"uid {os.getuid()} pid ")
