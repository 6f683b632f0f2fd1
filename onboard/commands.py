"""The command socket of a running service, and ``cfu-onboard ctl``, its client.

The runtime listens on a UNIX stream socket (default ``$RUNTIME_DIRECTORY/control.sock``:
``/run/cfu-onboard/control.sock`` under systemd, whose ``RuntimeDirectoryMode=0750`` and the
socket's mode ``0660`` limit it to the service's user and group). One request per line, one
reply per line, both JSON::

    {"cmd": "goal", "x": 6.0, "y": 4.0}            -> {"ok": true, "message": "goal (6.00, 4.00): route 12.4 m"}
    {"cmd": "goal", "x": 6.0, "y": 4.0, "yaw": 1.57, "xy_tolerance": 0.2, "yaw_tolerance": 0.3}
                                                    -> a goal pose: arrive facing yaw [rad], within the tolerances [m, rad]
    {"cmd": "route", "waypoints": [[x, y], ...]}    -> {"ok": true, ...}
    {"cmd": "rearm"}                                -> {"ok": true, "message": "re-arm requested; ..."}
    {"cmd": "cancel"}                               -> the robot brakes and waits for a goal
    {"cmd": "status"}                               -> {"ok": true, "status": {...}}

Every request is validated before anything changes (finite numbers, inside the map and free when
a map is configured, a route of at most :data:`MAX_WAYPOINTS` points); a refused one changes
nothing and says why. Every request and its outcome is logged and written to the run log.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["CommandServer", "CommandError", "default_socket_path", "send_command", "read_route_file", "MAX_WAYPOINTS"]

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 4 << 20
MAX_WAYPOINTS = 100_000


class CommandError(ValueError):
    """A refused command; the message says why."""


def default_socket_path() -> Path:
    """``$RUNTIME_DIRECTORY/control.sock`` (systemd), else ``/run/cfu-onboard/control.sock``."""
    base = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0] or "/run/cfu-onboard"
    return Path(base) / "control.sock"


@dataclass(frozen=True)
class GoalSpec:
    """A goal as an operator gives it: ``xy`` [m], an optional heading ``yaw`` [rad] and tolerances
    (None: the configured ones, ``control.goal_tolerance_m`` and ``control.navigator``)."""

    xy: tuple[float, float]
    yaw: float | None = None
    xy_tolerance_m: float | None = None
    yaw_tolerance_rad: float | None = None


def _optional_number(req: dict, key: str, open_range: tuple[float, float] | None) -> float | None:
    """``req[key]`` as a finite float (None when absent), inside ``(lo, hi]`` when a range is given."""
    if req.get(key) is None:
        return None
    value = req[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CommandError(f"goal: {key!r} must be a finite number, got {value!r}")
    if open_range is not None and not open_range[0] < value <= open_range[1]:
        raise CommandError(f"goal: {key!r} {value} is outside ({open_range[0]}, {open_range[1]}]")
    return float(value)


def _finite_xy(value, what: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise CommandError(f"{what}: expected two numbers, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise CommandError(f"{what}: ({x}, {y}) is not finite")
    return x, y


def read_route_file(path: str | Path) -> list[tuple[float, float]]:
    """Waypoints from a file: lines of ``x y`` or ``x,y`` (``#`` comments), or a JSON list of pairs."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise CommandError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    stripped = text.strip()
    if stripped.startswith("["):
        try:
            data = json.loads(stripped)
        except json.JSONDecodeError as exc:
            raise CommandError(f"{path}: not valid JSON ({exc})") from exc
        pts = [_finite_xy(p, f"{path}[{i}]") for i, p in enumerate(data)]
    else:
        pts = []
        for n, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 2:
                raise CommandError(f"{path}:{n}: expected 'x y', got {line!r}")
            pts.append(_finite_xy(parts, f"{path}:{n}"))
    if not pts:
        raise CommandError(f"{path}: no waypoints")
    if len(pts) > MAX_WAYPOINTS:
        raise CommandError(f"{path}: {len(pts)} waypoints, at most {MAX_WAYPOINTS}")
    return pts


class CommandServer:
    """Serves the commands of the module docstring for a running :class:`onboard.runtime.Runtime`.

    ``navigator`` turns a goal into a mission (a route from the global planner when a map is
    configured); it runs in a worker thread so the control loop never waits for it.
    """

    def __init__(self, path: str | Path, runtime, navigator, run_log=None, mode: int = 0o660):
        self.path = Path(path)
        self.runtime = runtime
        self.navigator = navigator
        self.run_log = run_log
        self.mode = mode
        self._server: asyncio.AbstractServer | None = None
        self.handled = 0

    async def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()  # a stale socket of a previous run
        old = os.umask(0o777 & ~self.mode)  # never world-accessible, not even for an instant
        try:
            self._server = await asyncio.start_unix_server(self._serve, path=str(self.path), limit=MAX_REQUEST_BYTES)
        finally:
            os.umask(old)
        os.chmod(self.path, self.mode)
        log.info("command socket %s", self.path)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readline()
                except (asyncio.LimitOverrunError, ValueError):
                    await self._reply(writer, {"ok": False, "message": f"request over {MAX_REQUEST_BYTES} bytes"})
                    return
                if not line:
                    return
                reply = await self.handle_line(line)
                await self._reply(writer, reply)
        except (ConnectionError, asyncio.IncompleteReadError):
            return
        finally:
            writer.close()

    @staticmethod
    async def _reply(writer: asyncio.StreamWriter, reply: dict) -> None:
        writer.write((json.dumps(reply) + "\n").encode())
        await writer.drain()

    async def handle_line(self, line: bytes) -> dict:
        """One request -> its reply (also usable without a socket)."""
        self.handled += 1
        try:
            req = json.loads(line)
            if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
                raise CommandError('a request is a JSON object with a "cmd" string')
            reply = await self._dispatch(req)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            reply = {"ok": False, "message": f"not JSON: {exc}"}
            req = {"cmd": "?"}
        except CommandError as exc:
            reply = {"ok": False, "message": str(exc)}
        except Exception as exc:  # noqa: BLE001 - a command never takes the runtime down
            log.exception("command failed")
            reply = {"ok": False, "message": f"internal error: {type(exc).__name__}: {exc}"}
        level = logging.INFO if reply.get("ok") else logging.WARNING
        log.log(level, "command %s: %s", req.get("cmd"), reply.get("message", "ok"))
        if self.run_log is not None:
            self.run_log.write("command", request={k: v for k, v in req.items() if k != "waypoints"}, ok=reply.get("ok"), message=reply.get("message"))
        return reply

    async def _dispatch(self, req: dict) -> dict:
        cmd = req["cmd"]
        rt = self.runtime
        if cmd == "status":
            return {"ok": True, "message": rt.status_text(), "status": self.status()}
        if cmd == "rearm":
            return {"ok": True, "message": rt.request_rearm()}
        if cmd == "cancel":
            rt.core.cancel()
            return {"ok": True, "message": "mission cancelled: braking, waiting for a goal"}
        if cmd == "goal":
            xy = _finite_xy((req.get("x"), req.get("y")), "goal")
            pose_goal = GoalSpec(xy, _optional_number(req, "yaw", None), _optional_number(req, "xy_tolerance", (0.0, 100.0)),
                                 _optional_number(req, "yaw_tolerance", (0.0, math.pi)))
            mission = await asyncio.get_running_loop().run_in_executor(None, self._mission_for, pose_goal, None)
        elif cmd == "route":
            pts = req.get("waypoints")
            if not isinstance(pts, list) or not pts:
                raise CommandError("route: 'waypoints' must be a non-empty list of [x, y]")
            if len(pts) > MAX_WAYPOINTS:
                raise CommandError(f"route: {len(pts)} waypoints, at most {MAX_WAYPOINTS}")
            route = [_finite_xy(p, f"route[{i}]") for i, p in enumerate(pts)]
            mission = await asyncio.get_running_loop().run_in_executor(None, self._mission_for, route[-1], route)
        else:
            raise CommandError(f"unknown command {cmd!r} (goal, route, rearm, cancel, status)")
        rt.core.set_mission(mission)
        return {"ok": True, "message": self._describe(mission)}

    def _mission_for(self, goal: "GoalSpec | tuple[float, float]", route):
        try:
            return self.navigator(goal, route)
        except ValueError as exc:  # PlanningError and friends: name the problem, change nothing
            raise CommandError(str(exc)) from exc

    @staticmethod
    def _describe(mission) -> str:
        g = mission.goal
        text = f"goal ({g[0]:.2f}, {g[1]:.2f})" + (f" facing {mission.goal_yaw:.2f} rad" if mission.goal_yaw is not None else "")
        return text + (f": route {mission.length_m:.1f} m, {len(mission.route)} waypoints" if mission.route is not None else ": no route")

    def status(self) -> dict:
        core = self.runtime.core
        pose = core.poses.latest
        m = core.mission
        return {
            "armed": core.safety.armed,
            "faults": sorted(core.safety.faults),
            "budget": core.governor.budget,
            "pose": None if pose is None else [pose.x_m, pose.y_m, pose.yaw_rad],
            "goal": None if m is None else [float(v) for v in m.goal],
            "goal_yaw": None if m is None else m.goal_yaw,
            "route_m": None if m is None or m.route is None else round(m.length_m, 2),
            "arrived": core.arrived,
            "cycles": core.counters.cycles,
        }


def send_command(path: str | Path, request: dict, timeout_s: float = 30.0) -> dict:
    """Send one request to a running service and return its reply (the ``ctl`` client)."""
    path = Path(path)
    data = (json.dumps(request) + "\n").encode()
    if len(data) > MAX_REQUEST_BYTES:
        raise CommandError(f"request of {len(data)} bytes over {MAX_REQUEST_BYTES}")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise CommandError(f"{path}: no running cfu-onboard there ({exc.strerror or exc})") from exc
        except PermissionError as exc:
            raise CommandError(f"{path}: permission denied (run as the service's user or group)") from exc
        s.sendall(data)
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    try:
        return json.loads(buf)
    except json.JSONDecodeError as exc:
        raise CommandError(f"{path}: unreadable reply {buf[:200]!r}") from exc


def replan_route(planner, pose, goal, obstacles) -> np.ndarray:
    """A new route ``(N, 2)`` from ``pose`` (a :class:`onboard.estimation.StampedPose`, heading
    included) to ``goal`` ``(x, y[, yaw])`` around the ``obstacles (N, 2)`` the map does not know;
    with nothing new in the way (a recovery, or the car left its route) a fresh route from where
    it is. Raises :class:`cfu.planning.PlanningError` when there is none."""
    from cfu.navigator import plan_car_route

    start = (pose.x_m, pose.y_m, pose.yaw_rad)
    target = tuple(float(v) for v in goal)
    new = planner.unknown_obstacles(obstacles) if obstacles is not None else None
    return plan_car_route(planner, start, target, new if new is not None and len(new) else None)


def make_navigator(config, grid=None) -> Callable:
    """``(goal, route) -> Mission``: a given route is checked and used; a goal alone gets a route
    from the global planner on ``grid`` (the configured map) or none without a map."""
    from cfu.mission import Mission
    from cfu.navigator import plan_car_route
    from cfu.planning import GlobalPlanner

    ctl = config.control
    planner = GlobalPlanner(grid, ctl.planner) if grid is not None else None
    state = {"pose": None}

    def navigate(goal, route):
        spec = goal if isinstance(goal, GoalSpec) else GoalSpec(tuple(goal))
        goal_xy = spec.xy
        target = goal_xy if spec.yaw is None else (*goal_xy, spec.yaw)
        if planner is not None:
            planner.check_free(goal_xy, "goal")
            if route is not None:
                for i, p in enumerate(route):
                    planner.check_inside(p, f"route[{i}]")
        if route is None and planner is not None:
            pose = state["pose"]() if callable(state["pose"]) else None
            if pose is None:
                raise CommandError("no pose yet: cannot plan a route to the goal")
            # From the pose, heading included (where the pose source gives one): the car's planner.
            route = plan_car_route(planner, tuple(pose[:3]), target)
        return Mission(goal_xy, None if route is None else np.asarray(route), ctl.mission, spec.yaw, spec.xy_tolerance_m, spec.yaw_tolerance_rad)

    def replan(pose, obstacles, goal):
        mission_goal = state.get("mission_goal")
        target = mission_goal() if callable(mission_goal) and mission_goal() is not None else goal
        return replan_route(planner, pose, target, obstacles)

    navigate.state = state
    navigate.replan = replan if planner is not None else None
    return navigate
