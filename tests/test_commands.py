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
