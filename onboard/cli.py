"""``cfu-onboard``: the robot runtime (also ``python -m onboard``).

    cfu-onboard --config config/robot.yaml [--goal X Y]   # on the robot (systemd runs this)
    cfu-onboard --sim [--config config/sim.yaml]          # the simulated robot, on this machine
    cfu-onboard replay runs/sim/run.jsonl                 # feed a run log back through the controller
    cfu-onboard check-config config/robot.yaml            # validate a configuration and exit

Exit status: 0 done (arrived or stopped), 1 runtime error, 2 bad configuration or model (the
actuator is never enabled then).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
import time
from pathlib import Path

__all__ = ["main"]

log = logging.getLogger("onboard")
REPO_CONFIG = Path(__file__).resolve().parents[1] / "config"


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
    p.add_argument("--goal", type=float, nargs=2, metavar=("X", "Y"), help="goal in the world frame [m] (overrides the configuration)")
    p.add_argument("--run-dir", type=Path, default=None, help="where the run log, summary and plot go (default: runs/<time>)")
    p.add_argument("--time-limit", type=float, default=None, help="stop after this many seconds")
    p.add_argument("-v", "--verbose", action="store_true")
    sub = p.add_subparsers(dest="command")
    r = sub.add_parser("replay", help="feed a run log's scans and poses back through the controller and compare the commands")
    r.add_argument("log", type=Path)
    c = sub.add_parser("check-config", help="validate a configuration file")
    c.add_argument("file", type=Path)
    return p


def _load(path: Path | None, sim: bool):
    from .config import ConfigError, load_config

    path = path or _default_config(sim)
    try:
        return load_config(path), path
    except ConfigError as exc:
        print(f"cfu-onboard: configuration error: {exc}", file=sys.stderr)
        return None, path


async def _run_robot(config, goal, run_dir: Path | None, time_limit: float | None) -> int:
    import can

    from cfu.inference import ModelMismatch
    from drivers.can import make_actuator
    from drivers.rplidar import RPLidarS2
    from drivers.vicon import ViconReceiver

    from .planner import build_controller
    from .runtime import RunLog, Runtime
    from .sdnotify import Notifier

    try:
        controller, session = build_controller(config)
    except (ModelMismatch, FileNotFoundError) as exc:
        print(f"cfu-onboard: model error: {exc}", file=sys.stderr)
        return 2
    log.info("sampler on %s", session.provider if session else "-")
    bus_cfg = config.actuator.bus
    bus = can.Bus(interface=bus_cfg.interface, channel=bus_cfg.channel, bitrate=bus_cfg.bitrate)
    actuator = make_actuator(config.actuator.actuator, bus)
    run_log = RunLog(run_dir / "run.jsonl", config.log.log_scans, config.log.scan_decimation) if run_dir else None
    notifier = Notifier()
    runtime = Runtime(config, RPLidarS2(config.lidar.driver), ViconReceiver(config.pose.vicon), actuator, controller, goal, notifier, run_log)
    try:
        summary = await runtime.run(time_limit_s=time_limit)
    finally:
        actuator.close()
        bus.shutdown()
    print(json.dumps(summary.to_dict(), indent=1))
    return 1 if summary.outcome == "error" else 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.command == "check-config":
        config, path = _load(args.file, False)
        if config is None:
            return 2
        print(f"{path}: ok")
        return 0
    if args.command == "replay":
        from .replay import replay

        report = replay(args.log)
        print(json.dumps(report, indent=1))
        return 0 if report["agreement"] >= 0.99 else 1
    config, path = _load(args.config, args.sim)
    if config is None:
        return 2
    goal = tuple(args.goal) if args.goal else None
    if args.sim:
        from .sim import run_sim

        from cfu.inference import ModelMismatch

        run_dir = args.run_dir or Path("runs") / time.strftime("sim-%Y%m%d-%H%M%S")
        try:
            result = asyncio.run(run_sim(config, run_dir, goal, args.time_limit))
        except (ModelMismatch, FileNotFoundError) as exc:
            print(f"cfu-onboard: model error: {exc}", file=sys.stderr)
            return 2
        s = result.summary
        print(f"simulated run on {config.sim.world}: {'SUCCESS' if result.success else 'FAILURE'}"
              f"{' (collision)' if result.collided else ''} - {result.time_s:.1f} s, path {result.path_length_m:.2f} m, "
              f"final distance {result.final_distance_m:.2f} m")
        print(f"control loop: {s.cycles} cycles, latency p50 {s.latency_ms_p50:.1f} ms / p99 {s.latency_ms_p99:.1f} ms, "
              f"deadline misses {s.deadline_misses}, skipped ticks {s.skipped_ticks}, CPU {s.cpu_percent:.0f}%")
        print(f"run log {result.run_dir / 'run.jsonl'}, plot {result.run_dir / 'trajectory.png'}, summary {result.run_dir / 'summary.json'}")
        return 0 if result.success else 1
    goal = goal or config.control.goal_xy_m
    return asyncio.run(_run_robot(config, goal, args.run_dir or (Path(config.log.run_dir) if config.log.run_dir else None), args.time_limit))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
