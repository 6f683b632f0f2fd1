"""``cfu-onboard``: the robot runtime (also ``python -m onboard``).

    cfu-onboard --config config/robot.yaml [--goal X Y]    # on the robot (systemd runs this)
    cfu-onboard --sim [--config config/sim.yaml]           # the simulated robot, in real time
    cfu-onboard --sim --lockstep                           # ... in simulated time (deterministic)
    cfu-onboard --sim --world MAP.yaml --start X Y YAW --goal X Y [--route FILE | --plan]
    cfu-onboard --sim --live [PORT]                        # ... watched in Foxglove (ws://127.0.0.1:8765)
    cfu-onboard ctl goal X Y | route FILE | rearm | cancel | status   # talk to the running service
    cfu-onboard replay runs/sim/run.mcap                   # feed a run log back through the controller
    cfu-onboard replay BAG --scan-topic /scan --pose-topic /pose   # what it would command on a rosbag / MCAP
    cfu-onboard log-to-jsonl runs/sim/run.mcap [OUT]       # a run log's records as JSON lines (the former form)
    cfu-onboard check-config config/robot.yaml             # validate a configuration and what it names
    cfu-onboard report runs/sim [--out DIR]                # the run's figure: map, speed, cycle time, faults, critics

Exit status: 0 done (arrived or stopped), 1 runtime error (or a simulated run that failed), 2 bad
configuration, model, map or command line (the actuator is never enabled then).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import math
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

__all__ = ["main"]

log = logging.getLogger("onboard")
REPO_CONFIG = Path(__file__).resolve().parents[1] / "config"


class StartupError(Exception):
    """A start-up problem that is the configuration's, the model's or the map's: exit 2."""


def _default_config(sim: bool) -> Path | None:
    for base in (Path("config"), REPO_CONFIG):
        p = base / ("sim.yaml" if sim else "robot.yaml")
        if p.exists():
            return p
    return None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cfu-onboard", description="CFU-MPPI robot runtime: RPLIDAR S2 + Vicon + CAN at 10 Hz.")
    p.add_argument("--config", type=Path, default=None, help="YAML configuration (default: config/robot.yaml, or config/sim.yaml with --sim)")
    p.add_argument("--sim", action="store_true", help="run the simulated robot: the real runtime against the protocol fakes")
    p.add_argument("--lockstep", action="store_true", help="with --sim: simulated time (plant, fakes and controller in lockstep; deterministic)")
    p.add_argument("--world", type=Path, default=None, help="with --sim: the world map (ROS map_server yaml, MovingAI .map, .npz)")
    p.add_argument("--cell-size", type=float, default=None, help="with --world: a MovingAI map's cell size [m]")
    p.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "YAW"), help="with --sim: the start pose [m, m, rad]")
    p.add_argument("--goal", type=float, nargs=2, metavar=("X", "Y"), help="goal in the world frame [m] (overrides the configuration)")
    p.add_argument("--route", type=Path, default=None, help="a route file ('x y' lines or a JSON list) to follow to the goal")
    p.add_argument("--plan", action="store_true", help="with --sim: plan a route to the goal on the world map")
    p.add_argument("--controller", default=None, help="override control.controller (mppi, log-mppi, cu-mppi, cu-logmppi, cfu-mppi, cfu-logmppi)")
    p.add_argument("--run-dir", type=Path, default=None, help="where the run log, summary and plot go (default: runs/<time>)")
    p.add_argument("--time-limit", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--live", type=int, nargs="?", const=-1, default=None, metavar="PORT",
                   help="serve the live view: a Foxglove WebSocket server on 127.0.0.1 (PORT, default live.port 8765; "
                        "the layout: config/foxglove-layout.json; the live: section for more)")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("replay", help="feed a run log's scans and poses back through the controller and compare the commands; "
                       "or a recording's (a rosbag, an MCAP: onboard/bags.py), writing what it would command")
    r.add_argument("log", type=Path, help="a run log: a run folder, its run.mcap link, or a part (.mcap, or .jsonl of earlier versions); "
                   "or a recording: a rosbag2 folder, .db3, .mcap or ROS 1 .bag")
    from .bags import add_bag_arguments

    add_bag_arguments(r)
    lj = sub.add_parser("log-to-jsonl", help="write a run log's records as JSON lines (the form of earlier versions)")
    lj.add_argument("log", type=Path, help="a run folder, its run.mcap link, or a part")
    lj.add_argument("out", type=Path, nargs="?", help="the JSON-lines file (default: beside the part, <part>.records.jsonl)")
    c = sub.add_parser("check-config", help="validate a configuration file and what it names (model, world, run folder, Vicon, CAN)")
    c.add_argument("file", type=Path, nargs="?", help="the configuration (YAML) to check")
    c.add_argument("--sim", action="store_true", help="check it as a simulator configuration")
    c.add_argument("--defaults", action="store_true", help="print every key at its default (YAML) and exit (reference: docs/config.md)")
    t = sub.add_parser("ctl", help="send a command to the running service (its command socket)")
    t.add_argument("--socket", type=Path, default=None, help="the command socket (default: $RUNTIME_DIRECTORY/control.sock or /run/cfu-onboard/control.sock)")
    ts = t.add_subparsers(dest="ctl_command", required=True)
    g = ts.add_parser("goal", help="drive to a goal (a route from the global planner when a map is configured)")
    g.add_argument("x", type=float, help="goal x [m, pose frame]")
    g.add_argument("y", type=float, help="goal y [m, pose frame]")
    g.add_argument("--yaw", type=float, default=None, help="arrive facing this heading [rad] (default: any heading)")
    g.add_argument("--xy-tolerance", type=float, default=None, help="[m] (default: control.goal_tolerance_m)")
    g.add_argument("--yaw-tolerance", type=float, default=None, help="[rad] (default: control.navigator.goal_yaw_tolerance_rad)")
    rt = ts.add_parser("route", help="follow the route in FILE ('x y' lines or a JSON list of pairs)")
    rt.add_argument("file", type=Path)
    ts.add_parser("rearm", help="clear latched faults once every source is fresh (a person decides)")
    ts.add_parser("cancel", help="drop the goal: brake and wait")
    ts.add_parser("status", help="faults, budget, pose, goal")
    rp = sub.add_parser("report", help="draw a run: trajectory over the map, speed and steering, cycle time and budget, faults, critics",
                        description="Draw a run from its log: report.png (the trajectory over the map with the route and where brakes "
                                    "and faults happened; speed, steering, cycle time and budget K, the fault timeline and the per-critic "
                                    "costs over time), report.csv (the plotted series) and report.json (counts). Exit 2 when RUN is no "
                                    "run log or holds no cycle, or without matplotlib (the viz extra: then only the CSV and JSON).")
    rp.add_argument("run", type=Path, help="a run folder (its current log), the run.* link, or one log file")
    rp.add_argument("--out", type=Path, default=None,
                    help="where the files go (default: the run folder; for a log file, report-<its name> beside it)")
    return p


def _load(path: Path | None, sim: bool, announce: bool = True):
    """The configuration at ``path``, checked as the robot's unless ``sim``: the safety limits
    (onboard.limits) included, each ``unsafe_overrides`` entry logged as a warning (``announce``)."""
    from .config import ConfigError, load_config
    from .limits import check_limits

    path = path or _default_config(sim)
    try:
        config = load_config(path)
    except ConfigError as exc:
        raise StartupError(f"configuration error: {exc}") from exc
    if not sim:
        s = config.safety
        if s.auto_rearm or s.arm_on_start:
            key = "safety.auto_rearm" if s.auto_rearm else "safety.arm_on_start"
            raise StartupError(f"configuration error: {path}: {key}: true is for the simulator only (--sim): on the robot a person re-arms")
        try:
            config.pose.vicon.check_exposure()
        except ValueError as exc:
            raise StartupError(f"configuration error: {path}: pose.vicon: {exc}") from exc
        try:
            overridden = check_limits(config)
        except ConfigError as exc:
            raise StartupError(f"configuration error: {exc.in_file(path)}") from exc
        if announce:
            for line in override_lines(overridden):
                log.warning("%s: %s", path, line)
    return config, path


def override_lines(overridden) -> list[str]:
    """What a start and check-config print for each overridden safety limit."""
    return [f"UNSAFE OVERRIDE {b.describe()}; reason: {b.reason}" for b in overridden]


def _has_sim_section(path: Path) -> bool:
    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return False
    return isinstance(data, dict) and "sim" in data


def _ctl(args) -> int:
    from .commands import CommandError, default_socket_path, read_route_file, send_command

    path = args.socket or default_socket_path()
    try:
        if args.ctl_command == "goal":
            req = {"cmd": "goal", "x": args.x, "y": args.y}
            for key, value in (("yaw", args.yaw), ("xy_tolerance", args.xy_tolerance), ("yaw_tolerance", args.yaw_tolerance)):
                if value is not None:
                    req[key] = value
        elif args.ctl_command == "route":
            req = {"cmd": "route", "waypoints": read_route_file(args.file)}
        else:
            req = {"cmd": args.ctl_command}
        reply = send_command(path, req)
    except CommandError as exc:
        print(f"cfu-onboard ctl: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(reply, indent=1))
    return 0 if reply.get("ok") else 2


def check_config(path: Path, sim: bool) -> list[str]:
    """Everything a start would trip over, named: the configuration and its safety limits,
    onnxruntime and the model, the critics, the world (sim), the Vicon address, the CAN interface,
    the LiDAR port, the map and its route planner, the TensorRT cache folder, the run folder and
    the live view (foxglove-sdk, its port).
    Returns the problems (empty: ok)."""
    import os
    import socket

    problems = []
    try:
        config, _ = _load(path, sim, announce=False)
    except StartupError as exc:
        return [str(exc)]
    if not sim:
        from .limits import breaches

        for line in override_lines(b for b in breaches(config) if b.reason is not None):
            print(f"cfu-onboard: {path}: {line}", file=sys.stderr)
    from .planner import build_controller

    try:
        import onnxruntime  # noqa: F401 - the sampler's runtime: the robot has no other
    except ImportError as exc:
        problems.append(f"model.session: onnxruntime cannot be imported ({_why(exc)}): install NVIDIA's onnxruntime-gpu wheel with "
                        "numpy<2 on a Jetson (docs/jetson.md), else the cpu extra (pip install 'cfu-onboard[cpu]')")
    else:
        try:
            build_controller(config)
        except Exception as exc:  # noqa: BLE001 - reported, not raised
            problems.append(f"model/controller: {_why(exc)}")
        problems += _trt_cache_problems(config)
    if sim:
        from .sim import load_world

        try:
            load_world(config)
        except Exception as exc:  # noqa: BLE001
            problems.append(f"sim.world: {exc}")
    else:
        v = config.pose.vicon
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind((v.host, 0))
        except OSError as exc:
            problems.append(f"pose.vicon.host: cannot bind {v.host!r} ({exc.strerror or exc})")
        bus = config.actuator.bus
        if bus.interface == "socketcan" and not Path(f"/sys/class/net/{bus.channel}").exists():
            problems.append(f"actuator.bus.channel: no CAN interface {bus.channel!r} (is can-setup.service up?)")
        port = Path(config.lidar.driver.port)
        if not port.exists():
            problems.append(f"lidar.driver.port: {port} does not exist (is the S2 plugged in? the udev rule: docs/jetson.md)")
        elif not os.access(port, os.R_OK | os.W_OK):
            problems.append(f"lidar.driver.port: {port} is not readable and writable by this user (the dialout group: docs/jetson.md)")
    if config.control.map:
        problems += _map_problems(config)
    if config.live.enabled:
        problems += _live_problems(config.live)
    if config.log.run_dir:
        d = Path(config.log.run_dir)
        probe = d
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        if not probe.is_dir():
            problems.append(f"log.run_dir: {d} cannot be created ({probe} is not a folder)")
        elif not os.access(probe, os.W_OK):
            problems.append(f"log.run_dir: {d} is not writable ({probe})")
    return problems


def _why(exc: BaseException) -> str:
    """An exception as a message that is never empty (``ImportError()`` has no text)."""
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _map_problems(config) -> list[str]:
    """The map loads, and the route planner it needs is there (scikit-image; imported only where a
    route is planned, so a missing one would surface at the first goal, not at start)."""
    from cfu.maps import load_map

    try:
        grid, _ = load_map(config.control.map, config.control.map_cell_size_m or None)
    except Exception as exc:  # noqa: BLE001
        return [f"control.map: {_why(exc)}"]
    try:
        import skimage.graph  # noqa: F401 - the grid planner's minimum-cost path

        from cfu.planning import GlobalPlanner

        GlobalPlanner(grid, config.control.planner)
    except Exception as exc:  # noqa: BLE001
        return [f"control.planner: routes on control.map cannot be planned ({_why(exc)}): the robot install's dependencies "
                "(docs/jetson.md) include scikit-image"]
    return []


def _live_problems(live) -> list[str]:
    """``live.enabled``: foxglove-sdk is installed and ``live.host``:``live.port`` can be bound."""
    import socket

    from .live import INSTALL_HINT

    try:
        import foxglove  # noqa: F401 - the live extra
    except ImportError as exc:
        return [f"live.enabled: foxglove-sdk cannot be imported ({_why(exc)}): {INSTALL_HINT}"]
    try:
        with socket.socket(socket.AF_INET6 if ":" in live.host else socket.AF_INET) as s:
            s.bind((live.host, live.port))
    except OSError as exc:
        return [f"live.port: cannot bind {live.host}:{live.port} ({exc.strerror or exc})"]
    return []


def _trt_cache_problems(config) -> list[str]:
    """The TensorRT engine cache folder, where the TensorRT provider will be used: it must exist or
    be creatable, and be writable (systemd makes it only when the service starts)."""
    import os

    sess = config.model.session
    try:
        import onnxruntime as ort

        available = set(ort.get_available_providers())
    except ImportError:
        return []
    if "TensorrtExecutionProvider" not in sess.providers or "TensorrtExecutionProvider" not in available or not sess.trt_engine_cache_dir:
        return []
    d = Path(sess.trt_engine_cache_dir)
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        return [f"model.session.trt_engine_cache_dir: {d} cannot be created or written by this user "
                "(`sudo install -d -o cfu -g cfu /var/cache/cfu-onboard/trt`: docs/jetson.md)"]
    return []


async def _run_robot(config, goal, route, run_dir: Path | None, time_limit: float | None) -> int:
    from .planproc import PlanProcessError, start_planner

    try:
        planner, provider = start_planner(config)
    except (ValueError, FileNotFoundError) as exc:
        raise StartupError(f"model error: {exc}") from exc
    except PlanProcessError as exc:
        raise StartupError(f"control.plan_process: {exc}") from exc
    log.info("sampler on %s%s", provider or "-", " (planner process)" if config.control.plan_process else "")
    try:
        return await _run_robot_with(config, planner, goal, route, run_dir, time_limit)
    finally:
        planner.close()


async def _run_robot_with(config, planner, goal, route, run_dir, time_limit) -> int:
    import can

    from cfu.mission import Mission
    from drivers.can import make_actuator
    from drivers.rplidar import RPLidarS2
    from drivers.vicon import ViconReceiver

    from .commands import CommandServer, default_socket_path, make_navigator
    from .core import ControlCore
    from .live import LiveUnavailable, start_live
    from .runtime import RunLog, Runtime
    from .sdnotify import Notifier

    grid = None
    if config.control.map:
        from cfu.maps import load_map

        try:
            grid, _ = load_map(config.control.map, config.control.map_cell_size_m or None)
        except (ValueError, OSError) as exc:
            raise StartupError(f"control.map: {exc}") from exc
    navigator = make_navigator(config, grid)
    mission = None
    if goal is not None or route is not None:
        try:
            mission = Mission(goal or route[-1], route, config.control.mission) if (route is not None or grid is None) else None
        except ValueError as exc:
            raise StartupError(f"goal/route: {exc}") from exc
    bus_cfg = config.actuator.bus
    try:
        bus = can.Bus(interface=bus_cfg.interface, channel=bus_cfg.channel, bitrate=bus_cfg.bitrate)
    except (can.CanError, OSError, ValueError) as exc:
        raise StartupError(f"actuator.bus: cannot open {bus_cfg.interface} {bus_cfg.channel!r} ({exc})") from exc
    actuator = make_actuator(config.actuator.actuator, bus)
    live = None
    try:
        run_log = None
        if run_dir:
            lg = config.log
            try:
                run_log = RunLog.for_config(run_dir, lg)
            except OSError as exc:
                raise StartupError(f"log.run_dir: {run_dir}: {exc.strerror or exc}") from exc
        if run_log is None and config.live.enabled:  # no run folder: the live view still gets the records
            run_log = RunLog.records_only(config.log)
        try:
            live = start_live(config.live, run_log)
        except LiveUnavailable as exc:
            raise StartupError(str(exc)) from exc
        core = ControlCore(config, None, mission, planner=planner)
        runtime = Runtime(config, RPLidarS2(config.lidar.driver), ViconReceiver(config.pose.vicon), actuator, core, Notifier(), run_log)
        navigator.state["pose"] = lambda: None if core.poses.latest is None else (core.poses.latest.x_m, core.poses.latest.y_m, core.poses.latest.yaw_rad)
        navigator.state["mission_goal"] = lambda: None if core.mission is None else (
            tuple(core.mission.goal) if core.mission.goal_yaw is None else (*core.mission.goal, core.mission.goal_yaw))
        runtime.command_server = CommandServer(default_socket_path(), runtime, navigator, run_log, limits=config.operator)
        runtime.replanner = navigator.replan
        if mission is None and goal is not None:
            runtime.background.append(_first_route(runtime, navigator, goal))
        summary = await runtime.run(time_limit_s=time_limit)
    finally:
        if live is not None:
            live.close()
        actuator.close()
        bus.shutdown()
    print(json.dumps(summary.to_dict(), indent=1))
    return 1 if summary.outcome == "error" else 0


async def _first_route(runtime, navigator, goal) -> None:
    """With a map and a goal at start: plan the route once the first pose is in."""
    while runtime.core.poses.latest is None:  # noqa: ASYNC110 (the pose store has no event to wait on)
        await asyncio.sleep(0.1)
    try:
        mission = await asyncio.get_running_loop().run_in_executor(None, navigator, goal, None)
    except ValueError as exc:
        log.error("no route to the goal %s: %s (waiting for a command)", goal, exc)
        return
    runtime.core.set_mission(mission)
    log.info("route to %s: %.1f m", goal, mission.length_m)


def _replayed_line(run_dir: Path) -> str:
    """The run's plans replayed back to back in this process (the benchmark of its own cycles,
    :func:`onboard.replay.replay`'s ``timing``) against the run's compute; also into summary.json."""
    from .replay import replay

    quiet = logging.getLogger("onboard")
    level = quiet.level
    quiet.setLevel(logging.WARNING)  # the replay's controller start-up lines are the run's again
    try:
        rep = replay(run_dir)
    except (ValueError, OSError) as exc:
        return f"replay of the run's plans failed: {exc}"
    finally:
        quiet.setLevel(level)
    timing = rep["timing"]
    summary = run_dir / "summary.json"
    if summary.exists():
        data = json.loads(summary.read_text())
        data["replay"] = {"cycles": rep["cycles_compared"], "agreement": rep["agreement"], **timing}
        summary.write_text(json.dumps(data, indent=1))
    if not timing.get("replayed_planner_ms"):
        return "replay of the run's plans: no plan to time"
    ratio = timing["ratio_p50"]
    return (f"the same {rep['cycles_compared']} plans replayed back to back (agreement {rep['agreement']:.2f}): planner p50 "
            f"{timing['replayed_planner_ms']['p50']:.1f} ms; the run's planner {ratio.get('planner', math.nan):.2f}x that, "
            f"its compute {ratio['compute']:.2f}x")


def _sim(args, config) -> int:
    sim = config.sim
    updates: dict[str, Any] = {}
    if args.world is not None:
        updates["world"] = str(args.world)
        if args.cell_size is not None:
            updates["world_cell_size_m"] = args.cell_size
    if args.start is not None:
        updates["start_pose"] = tuple(args.start)
    if updates:
        config = replace(config, sim=replace(sim, **updates))
    if args.plan:
        config = replace(config, control=replace(config.control, map=config.sim.world))
    route = _route_arg(args)
    goal = tuple(args.goal) if args.goal else None
    run_dir = args.run_dir or Path("runs") / time.strftime("sim-%Y%m%d-%H%M%S")
    from .live import LiveUnavailable

    try:
        if args.lockstep:
            from .sim import run_lockstep

            result = run_lockstep(config, run_dir, goal, args.time_limit, route)
        else:
            from .sim import run_sim

            result = asyncio.run(run_sim(config, run_dir, goal, args.time_limit, route_xy=route))
    except (ValueError, FileNotFoundError, LiveUnavailable) as exc:
        raise StartupError(str(exc)) from exc
    s = result.summary
    b = s.budget
    print(f"simulated run on {config.sim.world}{' (lockstep)' if args.lockstep else ''}: {'SUCCESS' if result.success else 'FAILURE'}"
          f"{' (collision)' if result.collided else ''} - {result.time_s:.1f} s, path {result.path_length_m:.2f} m, "
          f"final distance {result.final_distance_m:.2f} m")
    print(f"control loop: {s.cycles} cycles, latency p50 {s.latency_ms_p50:.1f} ms / p99 {s.latency_ms_p99:.1f} ms, "
          f"compute p50 {s.compute_ms_p50:.1f} / p99 {s.compute_ms_p99:.1f} ms, deadline misses {s.deadline_misses}, "
          f"skipped ticks {s.skipped_ticks}, held ticks {s.held_ticks}, CPU {'n/a (simulated time)' if math.isnan(s.cpu_percent) else f'{s.cpu_percent:.0f}%'}")
    if b:
        print(f"budget: {b['budget']} of {b['max_budget']} at the end, lowest {b['lowest']}, {b['changes']} changes, "
              f"{b['cycles_degraded']} cycles degraded; faults {s.faults or 'none'}")
    assert result.run_dir is not None  # a simulated run writes one
    if not args.lockstep:
        print(_replayed_line(result.run_dir))
    figure = result.run_dir / "report.png"
    report = figure if figure.exists() else result.run_dir / "report.csv"  # no figure without matplotlib (the viz extra)
    print(f"run log {result.run_dir / 'run.mcap'}, report {report}, summary {result.run_dir / 'summary.json'}")
    return 0 if result.success else 1


def _with_live(config, port: int):
    """``--live [PORT]``: the live view on (at PORT, -1 = ``live.port``), foxglove-sdk checked now
    (exit 2 with the extra to install, before anything starts)."""
    from .live import INSTALL_HINT

    if port != -1 and not 0 <= port <= 65535:
        raise StartupError(f"--live: port must be in [0, 65535], got {port}")
    try:
        import foxglove  # noqa: F401 - the live extra
    except ImportError as exc:
        raise StartupError(f"--live: foxglove-sdk cannot be imported ({_why(exc)}): {INSTALL_HINT}") from exc
    live = replace(config.live, enabled=True, port=config.live.port if port == -1 else port)
    return replace(config, live=live)


def _route_arg(args) -> list | None:
    """The ``--route FILE`` waypoints, or None; a bad file is a start-up error (exit 2)."""
    if args.route is None:
        return None
    from .commands import CommandError, read_route_file

    try:
        return read_route_file(args.route)
    except CommandError as exc:
        raise StartupError(str(exc)) from exc


def _log_to_jsonl(log_path: Path, out: Path | None) -> int:
    """``cfu-onboard log-to-jsonl``: the records of a run log, one JSON object a line."""
    from .runlog import resolve_log, to_jsonl

    try:
        src = resolve_log(log_path)
    except FileNotFoundError as exc:
        raise StartupError(str(exc)) from exc
    out = out or src.with_name(src.stem + ".records.jsonl")  # (not a run-*.jsonl name: retention would count it as a run)
    if out.resolve() == src:
        raise StartupError(f"log-to-jsonl: {src} is already JSON lines; name another OUT")
    n = to_jsonl(src, out)
    print(f"{out}: {n} records from {src}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "check-config" and args.defaults:
            from .config_docs import defaults_yaml

            print(defaults_yaml(), end="")
            return 0
        if args.command == "check-config" and args.file is None:
            print("cfu-onboard check-config: give a configuration FILE (or --defaults)", file=sys.stderr)
            return 2
        if args.command == "check-config":
            problems = check_config(args.file, args.sim)
            for p in problems:
                print(f"cfu-onboard: {args.file}: {p}", file=sys.stderr)
            if problems and not args.sim and _has_sim_section(args.file):
                print(f"cfu-onboard: {args.file} has a sim section: checked as the robot's; "
                      f"`cfu-onboard check-config --sim {args.file}` checks it as the simulator's", file=sys.stderr)
            if not problems:
                print(f"{args.file}: ok")
            return 2 if problems else 0
        if args.command == "report":
            from .report import main as draw_report

            return draw_report(args.run, args.out)
        if args.command == "ctl":
            return _ctl(args)
        if args.command == "replay":
            from .bags import is_bag, main_bag

            if is_bag(args.log, args.scan_topic):
                return main_bag(args, _default_config(sim=False))
            from .replay import replay, replay_ok

            try:
                report = replay(args.log)
            except (FileNotFoundError, ValueError) as exc:  # no such log, or not a run log
                raise StartupError(f"replay: {exc}") from exc
            print(json.dumps(report, indent=1))
            return 0 if replay_ok(report) else 1
        if args.command == "log-to-jsonl":
            return _log_to_jsonl(args.log, args.out)
        config, path = _load(args.config, args.sim)
        if args.controller:
            from cfu.configuration import to_mapping

            from .config import ConfigError, config_from_dict

            data = to_mapping(config)
            data["control"]["controller"] = args.controller
            try:
                config = config_from_dict(data)
            except ConfigError as exc:
                raise StartupError(f"--controller: {exc}") from exc
        if args.live is not None:
            config = _with_live(config, args.live)
        if args.sim:
            return _sim(args, config)
        route = _route_arg(args)
        goal = tuple(args.goal) if args.goal else config.control.goal_xy_m
        route = route or (list(config.control.route_xy_m) if config.control.route_xy_m else None)
        run_dir = args.run_dir or (Path(config.log.run_dir) if config.log.run_dir else None)
        return asyncio.run(_run_robot(config, goal, route, run_dir, args.time_limit))
    except StartupError as exc:
        print(f"cfu-onboard: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
