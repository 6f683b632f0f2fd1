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
a map is configured, within ``operator.max_goal_distance_m`` of the robot without one, a route of
at most ``operator.max_route_points``); a refused one changes nothing and says why. Every request,
malformed ones included, gets a reply, and it and its outcome are logged (with the client's uid,
from ``SO_PEERCRED``) and written to the run log.

The socket cannot stall the control loop (``operator`` in the configuration, :class:`OperatorSection`):

* the event loop only parses, and only bounded input: a line of at most ``max_request_bytes``
  (a longer one is read to its end and discarded), JSON at most ``max_json_depth`` deep, numbers of
  at most 18 digits and finite, an object with a ``"cmd"`` string;
* a goal's or a route's checks and its planning run in a worker thread, one at a time, within
  ``plan_timeout_s``: a goal or route while one is planning gets "busy" (the first one wins; a
  timed-out plan's result is dropped, and the socket stays busy until its thread returns);
* at most ``max_connections`` clients (one more gets a reply and is closed), each closed after
  ``idle_timeout_s`` without a request; the requests of each user (uid) limited to
  ``requests_per_s`` in bursts of ``request_burst`` (a refused request gets a reply, and its
  connection is not read again for one token's time: a flood costs the loop a reply per token).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, cast

import numpy as np

from drivers._util import settle_future

from .config import OperatorSection

__all__ = ["CommandServer", "CommandError", "default_socket_path", "send_command", "read_route_file", "parse_request", "route_points", "MAX_WAYPOINTS"]

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 4 << 20  # the most any configuration allows (operator.max_request_bytes)
MAX_WAYPOINTS = 100_000  # the most any configuration allows in a route (operator.max_route_points)
MAX_INT_DIGITS = 18
_KNOWN_KEYS = ("cmd", "x", "y", "yaw", "xy_tolerance", "yaw_tolerance")
DEFAULT_LIMITS = OperatorSection()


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


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ValueError(f"an integer of {len(text.lstrip('-'))} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _finite_float(text: str) -> float:
    if len(text) > 64:
        raise ValueError(f"a number of {len(text)} characters (at most 64)")
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is not finite")
    return value


def _no_constant(name: str):
    raise ValueError(f"{name} is not finite")


def _depth_over(obj, limit: int) -> bool:
    """Whether ``obj`` (parsed JSON) nests deeper than ``limit`` (iterative: no recursion limit)."""
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (list, dict)):
            if depth > limit:
                return True
            children = item.values() if isinstance(item, dict) else item
            stack.extend((c, depth + 1) for c in children if isinstance(c, (list, dict)))
    return False


def parse_request(line: bytes, limits: OperatorSection = DEFAULT_LIMITS) -> dict:
    """One request line -> its JSON object, within ``limits`` (bytes, depth, digits); raises
    :class:`CommandError` naming what is wrong. Cheap enough for the event loop: its cost is
    bounded by ``limits.max_request_bytes``."""
    if len(line) > limits.max_request_bytes:
        raise CommandError(f"request of {len(line)} bytes: at most {limits.max_request_bytes} (operator.max_request_bytes)")
    try:
        text = line.decode("utf-8")
        req = json.loads(text, parse_int=_bounded_int, parse_float=_finite_float, parse_constant=_no_constant)
    except RecursionError:
        raise CommandError(f"not JSON we accept: nested deeper than {limits.max_json_depth} (operator.max_json_depth)") from None
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError, the number guards, Python's int-string limit
        raise CommandError(f"not JSON: {exc}") from None
    if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
        raise CommandError('a request is a JSON object with a "cmd" string')
    # A route's waypoints are checked to be exactly [[x, y], ...] (depth 2) in the planning thread
    # (route_points); the rest, small, here.
    if _depth_over({k: v for k, v in req.items() if k != "waypoints"}, limits.max_json_depth):
        raise CommandError(f"not JSON we accept: nested deeper than {limits.max_json_depth} (operator.max_json_depth)")
    return req


def route_points(pts, what: str = "route") -> np.ndarray:
    """Waypoints ``[[x, y], ...]`` -> ``(N, 2)`` float array, every value finite (vectorised; the
    first bad point is named)."""
    try:
        arr = np.asarray(pts, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 2:
        for i, p in enumerate(pts):
            _finite_xy(p, f"{what}[{i}]")
        raise CommandError(f"{what}: expected a list of [x, y]")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if len(bad):
        i = int(bad[0])
        raise CommandError(f"{what}[{i}]: ({arr[i, 0]}, {arr[i, 1]}) is not finite")
    return arr


def _loggable(req: dict) -> dict:
    """What of a request goes to the logs: the known keys, short (never a whole route)."""
    out = {k: (v if not isinstance(v, str) else v[:40]) for k, v in req.items() if k in _KNOWN_KEYS and not isinstance(v, (list, dict))}
    if isinstance(req.get("waypoints"), list):
        out["waypoints"] = len(req["waypoints"])
    return out


def peer_credentials(writer) -> str:
    """``"uid U pid P"`` of the process at the other end of a UNIX socket (``SO_PEERCRED``)."""
    sock = writer.get_extra_info("socket")
    try:
        pid, uid, _gid = struct.unpack("3i", sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
    except (OSError, AttributeError, struct.error):
        return "uid ?"
    return f"uid {uid} pid {pid}"


class _TokenBucket:
    """``rate_per_s`` requests a second in bursts of ``burst``."""

    def __init__(self, rate_per_s: float, burst: int, now_s: float):
        self.rate, self.burst = rate_per_s, float(burst)
        self.tokens, self.t = float(burst), now_s

    def take(self, now_s: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now_s - self.t) * self.rate)
        self.t = now_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class _LineReader:
    """Lines of at most ``max_bytes`` from a stream; a longer one is read to its newline (at most
    ``discard_bytes``) and dropped, so that its sender still gets its reply."""

    def __init__(self, reader: asyncio.StreamReader, max_bytes: int, discard_bytes: int):
        self.reader, self.max_bytes, self.discard_bytes = reader, max_bytes, discard_bytes
        self.buf = bytearray()
        self.eof = False

    async def next(self, timeout_s: float) -> tuple[bytes | None, int]:
        """``(line, 0)``; ``(None, n)`` for a line of over ``max_bytes`` (``n`` bytes seen);
        ``(None, 0)`` at the end of the stream. Raises ``asyncio.TimeoutError`` when idle."""
        dropped = 0
        while True:
            i = self.buf.find(b"\n")
            if i >= 0:
                line = bytes(self.buf[:i])
                del self.buf[:i + 1]
                if dropped or len(line) > self.max_bytes:
                    return None, dropped + len(line) + 1
                return line, 0
            if len(self.buf) > self.max_bytes:
                dropped += len(self.buf)
                self.buf.clear()
                if dropped > self.discard_bytes:
                    self.eof = True  # no newline in sight: reply and close
                    return None, dropped
            if self.eof:
                if dropped:
                    return None, dropped
                line, self.buf = bytes(self.buf), bytearray()
                return (line if line.strip() else None), 0
            chunk = await asyncio.wait_for(self.reader.read(1 << 16), timeout_s)
            if not chunk:
                self.eof = True
            self.buf += chunk


class CommandServer:
    """Serves the commands of the module docstring for a running :class:`onboard.runtime.Runtime`.

    ``navigator`` turns a goal into a mission (a route from the global planner when a map is
    configured); it runs in a worker thread, one at a time and within ``limits.plan_timeout_s``,
    so the control loop never waits for it. ``limits``: the configuration's ``operator`` section.
    """

    def __init__(self, path: str | Path, runtime, navigator, run_log=None, mode: int = 0o660,
                 limits: OperatorSection = DEFAULT_LIMITS, clock: Callable[[], float] = time.monotonic):
        self.path = Path(path)
        self.runtime = runtime
        self.navigator = navigator
        self.run_log = run_log
        self.mode = mode
        self.limits = limits
        self.clock = clock
        self._server: asyncio.AbstractServer | None = None
        self._job: asyncio.Future | None = None  # the planning job in flight (one at a time)
        self._job_started_s = 0.0
        self._buckets: dict[str, _TokenBucket] = {}  # per "uid U" (a handful of users)
        self._too_many = (json.dumps({"ok": False, "message": f"too many connections (at most {limits.max_connections}, "
                                                               "operator.max_connections): try again later"}) + "\n").encode()
        self.connections = 0
        self.peak_connections = 0
        self.handled = 0
        self.refused_connections = 0
        self.rate_limited = 0
        self.busy = 0

    async def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()  # a stale socket of a previous run
        old = os.umask(0o777 & ~self.mode)  # never world-accessible, not even for an instant
        try:
            # A short listen backlog: the loop accepts at most this many connections per iteration
            # (asyncio's accept loop), and a flood beyond it waits in the clients' connect().
            self._server = await asyncio.start_unix_server(self._serve, path=str(self.path), limit=1 << 16,
                                                           backlog=2 * self.limits.max_connections)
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
        lim = self.limits
        if self.connections >= lim.max_connections:
            # As cheap as it can be (a connection flood must not cost the loop): one write, close.
            self.refused_connections += 1
            if self.refused_connections == 1 or self.refused_connections % 100 == 0:
                log.warning("command socket: connection from %s refused: %d open (operator.max_connections); %d refused so far",
                            peer_credentials(writer), self.connections, self.refused_connections)
            writer.write(self._too_many)
            writer.close()
            return
        who = peer_credentials(writer)
        self.connections += 1
        self.peak_connections = max(self.peak_connections, self.connections)
        lines = _LineReader(reader, lim.max_request_bytes, 4 * lim.max_request_bytes)
        # One bucket per client uid, not per connection: reconnecting does not refill it.
        bucket = self._buckets.setdefault(who.split(" pid")[0], _TokenBucket(lim.requests_per_s, lim.request_burst, self.clock()))
        refused_in_a_row = 0
        try:
            while True:
                try:
                    line, dropped = await lines.next(lim.idle_timeout_s)
                except asyncio.TimeoutError:
                    log.info("command socket: %s idle for %g s, closed", who, lim.idle_timeout_s)
                    await self._reply(writer, {"ok": False, "message": f"idle for {lim.idle_timeout_s:g} s (operator.idle_timeout_s): closed"})
                    return
                if line is None and not dropped:
                    return
                if not bucket.take(self.clock()):
                    self.rate_limited += 1
                    refused_in_a_row += 1
                    if refused_in_a_row == 1:
                        log.warning("command socket: %s over %g requests/s (operator.requests_per_s): refused", who, lim.requests_per_s)
                    await self._reply(writer, {"ok": False, "message": f"rate limited: at most {lim.requests_per_s:g} requests/s, "
                                                                       f"bursts of {lim.request_burst} (operator.requests_per_s)"})
                    # Read this connection's next line no sooner than a token could be there: a
                    # flood costs the loop at most a reply per token, and the sender's writes block.
                    await asyncio.sleep(1.0 / lim.requests_per_s)
                    continue
                if refused_in_a_row:
                    log.info("command socket: %s: %d requests refused by the rate limit", who, refused_in_a_row)
                refused_in_a_row = 0
                if line is None:
                    reply = self._refused(f"request of over {dropped} bytes: at most {lim.max_request_bytes} (operator.max_request_bytes)", who)
                else:
                    reply = await self.handle_line(line, who)
                await self._reply(writer, reply)
                if lines.eof and not lines.buf:
                    return
        except (ConnectionError, asyncio.IncompleteReadError):
            return
        finally:
            self.connections -= 1
            try:
                writer.close()
            except RuntimeError:  # the loop is already closed (a handler still waiting at exit)
                pass

    @staticmethod
    async def _reply(writer: asyncio.StreamWriter, reply: dict) -> None:
        try:
            writer.write((json.dumps(reply) + "\n").encode())
            await asyncio.wait_for(writer.drain(), 5.0)  # a client that does not read is not waited for
        except (ConnectionError, asyncio.TimeoutError):
            pass

    def _refused(self, message: str, who: str, req: dict | None = None) -> dict:
        self.handled += 1
        self._log(req or {"cmd": "?"}, {"ok": False, "message": message}, who)
        return {"ok": False, "message": message}

    def _log(self, req: dict, reply: dict, who: str) -> None:
        level = logging.INFO if reply.get("ok") else logging.WARNING
        cmd = req.get("cmd")
        log.log(level, "command %s from %s: %s", cmd[:40] if isinstance(cmd, str) else cmd, who or "?", reply.get("message", "ok"))
        if self.run_log is not None:
            self.run_log.write("command", request=_loggable(req), client=who, ok=reply.get("ok"), message=reply.get("message"))

    async def handle_line(self, line: bytes, who: str = "") -> dict:
        """One request -> its reply (also usable without a socket). Never raises."""
        self.handled += 1
        req = {"cmd": "?"}
        try:
            req = parse_request(line, self.limits)
            reply = await self._dispatch(req, who)
        except CommandError as exc:
            reply = {"ok": False, "message": str(exc)}
        except Exception as exc:  # noqa: BLE001 - a command never takes the runtime down
            log.exception("command failed")
            reply = {"ok": False, "message": f"internal error: {type(exc).__name__}: {exc}"}
        self._log(req, reply, who)
        return reply

    async def _dispatch(self, req: dict, who: str = "") -> dict:
        cmd = req["cmd"]
        rt = self.runtime
        if cmd == "status":
            return {"ok": True, "message": rt.status_text(), "status": self.status()}
        if cmd == "rearm":
            return {"ok": True, "message": rt.request_rearm(who=who or "socket")}
        if cmd == "cancel":
            rt.core.cancel()
            return {"ok": True, "message": "mission cancelled: braking, waiting for a goal"}
        if cmd == "goal":
            xy = _finite_xy((req.get("x"), req.get("y")), "goal")
            pose_goal = GoalSpec(xy, _optional_number(req, "yaw", None), _optional_number(req, "xy_tolerance", (0.0, 100.0)),
                                 _optional_number(req, "yaw_tolerance", (0.0, math.pi)))
            mission = await self._plan(pose_goal, None)
        elif cmd == "route":
            pts = req.get("waypoints")
            if not isinstance(pts, list) or not pts:
                raise CommandError("route: 'waypoints' must be a non-empty list of [x, y]")
            if len(pts) > self.limits.max_route_points:
                raise CommandError(f"route: {len(pts)} waypoints, at most {self.limits.max_route_points} (operator.max_route_points)")
            mission = await self._plan(None, pts)
        else:
            raise CommandError(f"unknown command {cmd[:40]!r} (goal, route, rearm, cancel, status)")
        rt.core.set_mission(mission)
        return {"ok": True, "message": self._describe(mission)}

    async def _plan(self, goal, raw_route):
        """The mission for a goal or a route, checked and planned in a worker thread (one at a
        time: "busy" while one is in flight) within ``plan_timeout_s``."""
        timeout = self.limits.plan_timeout_s
        if self._job is not None and not self._job.done():
            self.busy += 1
            raise CommandError(f"busy: a goal or route is being planned ({self.clock() - self._job_started_s:.1f} s so far, "
                               f"at most {timeout:g} s): nothing changed, try again")
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._job, self._job_started_s = fut, self.clock()

        def work():
            try:
                res, exc = self._mission_for(goal, raw_route), None
            except BaseException as e:  # noqa: BLE001 - handed to the awaiting coroutine
                res, exc = None, e
            try:
                loop.call_soon_threadsafe(settle_future, fut, res, exc)
            except RuntimeError:  # the loop is gone (the service stopped meanwhile)
                pass

        # A daemon thread: an exit never waits for a hung plan (the runtime's plan worker does the same).
        threading.Thread(target=work, name="command-plan", daemon=True).start()
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout)
        except asyncio.TimeoutError:
            fut.add_done_callback(lambda f: f.cancelled() or f.exception())  # its late result is dropped
            raise CommandError(f"planning took over {timeout:g} s (operator.plan_timeout_s): refused, nothing changed") from None

    def _mission_for(self, goal: GoalSpec | tuple[float, float] | None, raw_route):
        route = None
        if raw_route is not None:
            route = route_points(raw_route)
            goal = (float(route[-1, 0]), float(route[-1, 1]))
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
        try:
            s.sendall(data)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the service refused the request and closed: its reply may be waiting all the same
        buf = b""
        while not buf.endswith(b"\n"):
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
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


def _check_within_reach(state: dict, goal_xy, route, max_m: float) -> None:
    """Without a map: the goal and every waypoint within ``max_m`` of the robot's pose."""
    pose = state["pose"]() if callable(state.get("pose")) else None
    if pose is None:
        raise CommandError(f"no pose yet: without a map a goal must be within {max_m:g} m of the robot (operator.max_goal_distance_m)")
    here = np.array(pose[:2], float)
    pts = np.asarray(goal_xy, float)[None, :] if route is None else np.vstack([np.asarray(route, float), np.asarray(goal_xy, float)[None, :]])
    d = np.hypot(*(pts - here).T)
    far = int(np.argmax(d))
    if d[far] > max_m:
        what = "goal" if route is None or far == len(pts) - 1 else f"route[{far}]"
        raise CommandError(f"{what} ({pts[far, 0]:.2f}, {pts[far, 1]:.2f}) is {d[far]:.1f} m from the robot: without a map at most "
                           f"{max_m:g} m (operator.max_goal_distance_m)")


class Navigator(Protocol):
    """What :func:`make_navigator` returns: ``(goal, route) -> Mission`` with its ``state`` (the
    pose and mission-goal callables the runtime fills in) and ``replan`` (None without a map)."""

    state: dict[str, Any]
    replan: Callable[..., Any] | None

    def __call__(self, goal: Any, route: Any) -> Any: ...


def make_navigator(config, grid=None) -> Navigator:
    """``(goal, route) -> Mission``: a given route is checked and used; a goal alone gets a route
    from the global planner on ``grid`` (the configured map) or none without a map. With a map
    the goal must be free and every waypoint inside it; without one the goal and every waypoint
    must lie within ``operator.max_goal_distance_m`` of the robot's pose (``state["pose"]``, a
    callable returning ``(x, y[, yaw])`` or None: no pose yet, no goal)."""
    from cfu.mission import Mission
    from cfu.navigator import plan_car_route
    from cfu.planning import GlobalPlanner

    ctl = config.control
    planner = GlobalPlanner(grid, ctl.planner) if grid is not None else None
    max_goal_m = config.operator.max_goal_distance_m
    state: dict[str, Any] = {"pose": None}

    def navigate(goal, route):
        spec = goal if isinstance(goal, GoalSpec) else GoalSpec(tuple(goal))
        goal_xy = spec.xy
        target = goal_xy if spec.yaw is None else (*goal_xy, spec.yaw)
        if planner is not None:
            planner.check_free(goal_xy, "goal")
            if route is not None:
                for i, p in enumerate(route):
                    planner.check_inside(p, f"route[{i}]")
        else:
            _check_within_reach(state, goal_xy, route, max_goal_m)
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

    nav = cast(Navigator, navigate)
    nav.state = state
    nav.replan = replan if planner is not None else None
    return nav
