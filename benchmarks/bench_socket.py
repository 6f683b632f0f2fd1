#!/usr/bin/env python3
"""The operator socket under attack, in real time: the simulated robot runs (``onboard.sim.run_sim``:
the real asyncio runtime, drivers and fakes) with a command server on a temporary socket, and
clients in threads send, one phase after the other, what issue 28 measured:

    rearm every 0.2 s (the whole run), a route of 100,000 points and one of the configured maximum,
    11 goals a second from each of 4 clients, malformed lines, 3000 connections

Prints, per phase, the longest gap between two feeds of the deadman (a cycle's command or a held
one; the deadman fires at ``safety.deadman_timeout_s``), and the run's deadman trips and replies.

    PYTHONPATH=. python benchmarks/bench_socket.py [--map] [--config config/sim.yaml] [--json out.json]
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from itertools import pairwise
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

LEAD_S = 8.0  # the phases start this long after the run (the client process starts meanwhile; the loop settles)

PHASES = [("quiet", 2.0, 4.0), ("route 100k + max", 4.0, 7.0), ("4 x 11 goals/s", 7.0, 11.0), ("malformed", 11.0, 13.0),
          ("3000 connections", 13.0, 17.0)]


def _exchange(path, data: bytes, n_replies: int = 1, timeout_s: float = 20.0) -> list:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        while True:
            try:
                s.connect(str(path))
                break
            except BlockingIOError:
                time.sleep(0.001)
        try:
            s.sendall(data)
        except BrokenPipeError:
            pass
        buf = b""
        while buf.count(b"\n") < n_replies:
            try:
                chunk = s.recv(1 << 16)
            except (ConnectionResetError, TimeoutError):
                break
            if not chunk:
                break
            buf += chunk
    return [json.loads(x) for x in buf.splitlines()]


def clients(sock: Path, t0: float, max_route_points: int, start_pose) -> dict:
    """The attack's clients, in threads of their own process (the server's interpreter lock is not
    theirs to hold); ``t0``: the run's start on the system-wide monotonic clock."""
    counts: dict = {}
    lock = threading.Lock()

    def count(sent, got, kind="?"):
        with lock:
            c = counts.setdefault(kind, [0, 0])
            c[0] += sent
            c[1] += got

    def at(t):
        while time.monotonic() - t0 < t:
            time.sleep(0.01)

    def rearm_flood():
        while time.monotonic() - t0 < PHASES[-1][2]:
            count(1, len(_exchange(sock, b'{"cmd": "rearm"}\n')), "rearm")
            time.sleep(0.2)

    def routes():
        lines = [json.dumps({"cmd": "route", "waypoints": [[1.0 + 3.0 * i / n, 1.0] for i in range(n)]}).encode() + b"\n"
                 for n in (100_000, max_route_points)]
        at(4.0)
        for line in lines:
            count(1, len(_exchange(sock, line)), "route")

    def goals(k):
        at(7.0)
        x0, y0 = start_pose[:2]
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(30.0)
            s.connect(str(sock))
            n = 0
            while time.monotonic() - t0 < 10.0:
                s.sendall(json.dumps({"cmd": "goal", "x": x0 + 1.0 + 0.05 * n, "y": y0 + 0.1 * k}).encode() + b"\n")
                n += 1
                time.sleep(1.0 / 11.0)
            buf = b""
            while buf.count(b"\n") < n:
                chunk = s.recv(1 << 16)
                if not chunk:
                    break
                buf += chunk
            count(n, buf.count(b"\n"), "goal")

    def malformed():
        bad = [b"[1, 2]", b"[" * 20_000 + b"]" * 20_000, b'{"cmd": "goal", "x": 1' + b"7" * 5000 + b', "y": 0}', b"\xff\xfe", b"{}"]
        at(11.0)
        for line in bad:
            count(1, len(_exchange(sock, line + b"\n")), "malformed")

    def connections():
        at(13.0)
        socks = []
        for _ in range(3000):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            while True:
                try:
                    s.connect(str(sock))
                    break
                except BlockingIOError:
                    time.sleep(0.001)
            socks.append(s)
        counts["connections"] = len(socks)
        time.sleep(1.0)
        for s in socks:
            s.close()

    def guarded(fn, *a):
        def run():
            try:
                fn(*a)
            except Exception as exc:  # noqa: BLE001 - say what failed, keep the others going
                with lock:
                    counts.setdefault("errors", []).append(f"{fn.__name__}: {type(exc).__name__}: {exc}")
        return run

    threads = [threading.Thread(target=guarded(fn)) for fn in [rearm_flood, routes, malformed, connections]]
    threads += [threading.Thread(target=guarded(goals, k)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return counts


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--config", type=Path, default=Path("config/sim.yaml"))
    p.add_argument("--map", action="store_true", help="plan goals on the world's map (the global planner's load)")
    p.add_argument("--json", default=None)
    p.add_argument("--controller", default=None, help="e.g. mppi (lighter than the configured cfu-mppi)")
    p.add_argument("--clients", nargs=4, default=None, help=argparse.SUPPRESS)  # socket t0 max_route_points start_pose(json)
    args = p.parse_args()
    if args.clients:
        sock, t0, n, pose = args.clients
        print(json.dumps(clients(Path(sock), float(t0), int(n), json.loads(pose))))
        return
    from common import machine

    from onboard.commands import CommandServer, make_navigator
    from onboard.config import load_config
    from onboard.sim import run_sim

    cfg = load_config(args.config)
    cfg = replace(cfg, safety=replace(cfg.safety, brake_on_arrival=False), log=replace(cfg.log, log_scans=False),
                  control=replace(cfg.control, map=cfg.sim.world if args.map else "", controller=args.controller or cfg.control.controller))
    sock = Path(tempfile.mkdtemp(prefix="cfu-sock-")) / "control.sock"
    ticks: list[float] = []
    t0 = [0.0]
    proc = []
    max_points = getattr(cfg, "operator", None) and cfg.operator.max_route_points or 100_000  # (also runs on the code before the limits)

    def hooks(runtime, world):
        nav = make_navigator(cfg, None if not args.map else _grid(cfg))
        core = runtime.core
        nav.state["pose"] = lambda: None if core.poses.latest is None else (core.poses.latest.x_m, core.poses.latest.y_m, core.poses.latest.yaw_rad)
        limits = {"limits": cfg.operator} if hasattr(cfg, "operator") else {}
        runtime.command_server = CommandServer(sock, runtime, nav, **limits)

        t0[0] = time.monotonic() + LEAD_S
        proc.append(subprocess.Popen([sys.executable, __file__, "--clients", str(sock), repr(t0[0]), str(max_points),
                                      json.dumps(list(cfg.sim.start_pose))], stdout=subprocess.PIPE, env=os.environ))

        # What the deadman sees: every feed (a cycle's command or a held one while a plan computes).
        dm = runtime._deadman
        feed = dm.feed
        dm.feed = lambda: (ticks.append(time.monotonic()), feed())

    import asyncio

    res = asyncio.run(run_sim(cfg, tempfile.mkdtemp(prefix="cfu-bench-"), time_limit_s=LEAD_S + PHASES[-1][2] + 1.0, hooks=hooks))
    counts = json.loads(proc[0].communicate(timeout=60)[0] or "{}") if proc else {}
    rel = [t - t0[0] for t in ticks]
    out = {"machine": machine(), "map": args.map, "deadman_timeout_s": cfg.safety.deadman_timeout_s,
           "controller": cfg.control.controller, "deadman_trips": res.summary.deadman_trips, "latency_ms_max": res.summary.latency_ms_max,
           "requests_replies": counts, "phases": {}}
    for name, a, b in PHASES:
        gaps = [y - x for x, y in pairwise(rel) if a <= y < b]
        out["phases"][name] = {"max_gap_ms": round(1000 * max(gaps), 1) if gaps else None, "feeds": len(gaps)}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


def _grid(cfg):
    from cfu.maps import load_map

    grid, _ = load_map(cfg.sim.world)
    return grid


if __name__ == "__main__":
    main()
