"""The robot runtime: asyncio tasks for the LiDAR, the pose source and the 10 Hz control loop.

Each control tick (monotonic clock; a late tick is skipped, never queued, and counted):

1. the latest scan and pose, their ages checked by the safety layer (stale -> brake, hold
   steering, latch a fault until fresh data and a re-arm);
2. the scan put into the robot frame (mounting transform, pose at the scan's mid time) and
   rasterised into the local SDF/costmap;
3. CFU-MPPI through onnxruntime, in a worker thread so the event loop keeps serving the sensors;
4. the command limited (range, rate, slew, NaN) and sent over CAN; a healthy tick pings the
   systemd watchdog.

A thread-based deadman brakes if ticks stop (even if the event loop hangs); the actuator's own
timeout and the systemd watchdog are the layers below. Every exit path - SIGINT, SIGTERM, an
exception - brakes, stops the LiDAR and tells systemd.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import math
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .config import RobotConfig
from .estimation import PoseBuffer, SpeedEstimator, StampedPose
from .planner import Planner
from .safety import Command, Deadman, SafetySupervisor
from .sdnotify import Notifier

__all__ = ["Runtime", "RunSummary", "RunLog"]

log = logging.getLogger(__name__)


@dataclass
class RunSummary:
    outcome: str  # "arrived" | "stopped" | "time limit" | "error"
    cycles: int = 0
    skipped_ticks: int = 0
    deadline_misses: int = 0
    latency_ms_p50: float = math.nan
    latency_ms_p99: float = math.nan
    latency_ms_max: float = math.nan
    duration_s: float = 0.0
    path_length_m: float = 0.0
    brakes: int = 0
    faults: dict = field(default_factory=dict)
    deadman_trips: int = 0
    cpu_percent: float = math.nan
    error: str = ""

    def to_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


class RunLog:
    """JSON-lines record of a run (scans, poses, commands) that ``cfu-onboard replay`` reads back."""

    def __init__(self, path: str | Path, log_scans: bool = True, scan_decimation: int = 1):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w", buffering=1 << 16)
        self.log_scans = log_scans
        self.scan_decimation = scan_decimation
        self._scan_count = 0

    def write(self, kind: str, **fields) -> None:
        self._f.write(json.dumps({"type": kind, **fields}, separators=(",", ":")) + "\n")

    def scan(self, scan, force: bool = False) -> bool:
        """Log a scan (decimated unless ``force``); returns whether it was written."""
        if not force:
            self._scan_count += 1
            if not self.log_scans or (self._scan_count - 1) % self.scan_decimation:
                return False
        self.write(
            "scan",
            stamp_s=scan.stamp_s,
            duration_s=scan.duration_s,
            sequence=scan.sequence,
            ranges_m=[None if not math.isfinite(r) else float(r) for r in np.asarray(scan.ranges_m).tolist()],
            angles_rad=np.asarray(scan.angles_rad, dtype=np.float32).tolist(),
        )
        return True

    def close(self) -> None:
        self._f.close()


class Runtime:
    """Owns the control loop; the sensors and the actuator are given (real drivers or fakes)."""

    def __init__(self, config: RobotConfig, lidar, pose_source, actuator, controller, goal_xy: tuple[float, float] | None, notifier: Notifier | None = None, run_log: RunLog | None = None):
        self.config = config
        self.lidar = lidar
        self.pose_source = pose_source
        self.actuator = actuator
        self.planner = Planner(config, controller)
        self.goal_xy = goal_xy
        self.notifier = notifier or Notifier()
        self.run_log = run_log
        self.poses = PoseBuffer(config.pose.buffer_s)
        self.speed = SpeedEstimator(config.pose.speed_filter_tau_s)
        mpc = config.control.mpc
        self.safety = SafetySupervisor(
            max_steer_rad=mpc.vehicle.max_steer_rad,
            max_speed_mps=mpc.vehicle.max_speed_mps,
            max_steer_rate_radps=config.safety.max_steer_rate_radps,
            max_speed_step_mps=config.safety.max_speed_step_mps,
            period_s=config.period_s,
            stale_after_s={"lidar": config.lidar.stale_after_s, "pose": config.pose.stale_after_s},
            auto_rearm=config.safety.auto_rearm,
        )
        self.scan = None
        self.stop_event = asyncio.Event()
        self.arrived = False
        self.latencies: list[float] = []
        self.summary = RunSummary("stopped")
        self.last_command: Command | None = None
        self.watchdog_pings = 0
        self.on_cycle = None  # optional hook(runtime, cycle_record) for the simulator and tests
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan")
        self._deadman = Deadman(config.safety.deadman_timeout_s, self._deadman_brake)
        self._last_watchdog = -math.inf
        self._last_status = -math.inf
        self._path_length = 0.0
        self._last_xy: tuple[float, float] | None = None
        self._deadman_tripped = False
        self._logged_scans: set[int] = set()

    # -- tasks -------------------------------------------------------------------------------------

    async def _lidar_task(self) -> None:
        async for scan in self.lidar.scans():
            self.scan = scan
            if self.run_log and self.run_log.scan(scan):
                self._logged_scans.add(scan.sequence)

    async def _pose_task(self) -> None:
        async for p in self.pose_source.poses():
            if not all(map(math.isfinite, (p.x_m, p.y_m, p.yaw_rad))):
                continue
            sp = StampedPose(p.stamp_s, p.x_m, p.y_m, p.yaw_rad)
            self.poses.add(sp)
            self.speed.update_pose(sp)
            # Count displacement in steps of >= 2 cm so that pose noise does not add up.
            if self._last_xy is None:
                self._last_xy = (p.x_m, p.y_m)
            else:
                d = math.hypot(p.x_m - self._last_xy[0], p.y_m - self._last_xy[1])
                if d >= 0.02:
                    self._path_length += d
                    self._last_xy = (p.x_m, p.y_m)
            if self.run_log:
                self.run_log.write("pose", stamp_s=p.stamp_s, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, frame=p.frame_number)

    def _deadman_brake(self) -> None:
        # Called from the deadman thread: brake now, and leave a flag the next tick turns into a
        # latched fault (the supervisor itself is only touched on the event-loop thread).
        self._deadman_tripped = True
        self.actuator.brake()

    def _send(self, cmd: Command) -> None:
        if cmd.brake:
            self.actuator.brake()
            self.summary.brakes += 1
        else:
            accel = (cmd.speed_mps - self.speed.speed_mps) / self.config.period_s
            self.actuator.command(cmd.steer_rad, speed_mps=cmd.speed_mps, accel_mps2=accel)
        self.last_command = cmd

    def _compute(self, scan, at_scan: StampedPose, now_pose: StampedPose, speed: float):
        lm = self.planner.local_map(scan.ranges_m, scan.angles_rad, at_scan, now_pose)
        return self.planner.plan(lm, now_pose, speed, self.goal_xy)

    async def _control_task(self) -> None:
        period = self.config.period_s
        loop = asyncio.get_running_loop()
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now - next_t > period:
                skipped = int((now - next_t) // period)
                self.summary.skipped_ticks += skipped
                next_t += skipped * period
            delay = next_t - time.monotonic()
            if delay > 0:
                try:
                    await asyncio.wait_for(self.stop_event.wait(), timeout=delay)
                    break
                except asyncio.TimeoutError:
                    pass
            tick = time.monotonic()
            next_t += period
            await self._tick(loop, tick)
            done = time.monotonic()
            self.latencies.append(done - tick)
            if done - tick > period:
                self.summary.deadline_misses += 1
            self.summary.cycles += 1
            self._deadman.feed()
            healthy = done - tick <= 2 * period
            interval = self.notifier.ping_interval_s
            if healthy and interval is not None and done - self._last_watchdog >= interval:
                if self.notifier.watchdog():
                    self.watchdog_pings += 1
                self._last_watchdog = done
            if done - self._last_status >= 1.0:
                self._last_status = done
                self.notifier.status(self.status_text())
            if self.arrived and self.config.safety.brake_on_arrival:
                self.summary.outcome = "arrived"
                self.stop_event.set()

    async def _tick(self, loop, tick: float) -> None:
        telem = getattr(self.actuator, "telemetry", None)
        if telem is not None and getattr(telem, "speed_mps", None) is not None:
            self.speed.update_telemetry(float(telem.speed_mps), float(telem.stamp_s))
        scan, pose = self.scan, self.poses.latest
        stale = self.safety.update_sources(tick, {"lidar": scan.stamp_s if scan else None, "pose": pose.stamp_s if pose else None})
        record = {"t": tick, "stale": stale}
        if stale or self.goal_xy is None:
            cmd = self.safety.brake_command("stale: " + ", ".join(stale) if stale else "no goal")
        else:
            speed = self.speed.estimate(tick)
            at_scan = self.poses.at(scan.stamp_s - 0.5 * scan.duration_s) or pose
            try:
                result = await loop.run_in_executor(self._executor, self._compute, scan, at_scan, pose, speed)
            except Exception as exc:  # a failing cycle brakes, it does not kill the robot's safety
                log.exception("control cycle failed")
                self.safety.latch(f"cycle error: {type(exc).__name__}")
                result = None
            # The world may have moved on while the controller worked: check the sources again.
            done = time.monotonic()
            stale_now = self.safety.update_sources(done, {"lidar": scan.stamp_s, "pose": pose.stamp_s})
            if self._deadman_tripped:
                self._deadman_tripped = False
                self.safety.latch("deadman")
            if result is None:
                cmd = self.safety.brake_command("cycle error")
            elif stale_now or done - tick > 2 * self.config.period_s:
                record["stale"] = stale_now
                cmd = self.safety.brake_command("stale after planning" if stale_now else "planning overran two periods")
            elif result.arrived:
                self.arrived = True
                cmd = self.safety.brake_command("arrived")
            else:
                cmd = self.safety.guard(result.steer_rad, result.speed_mps)
                if self.run_log and self.run_log.log_scans and scan.sequence not in self._logged_scans:
                    self.run_log.scan(scan, force=True)  # replay needs every scan a plan used
                    self._logged_scans.add(scan.sequence)
                record.update(planned=[round(result.steer_rad, 6), round(result.speed_mps, 6)], speed=speed,
                              plan_ms=round(1000 * result.seconds.get("plan", 0.0), 3), pose=[pose.x_m, pose.y_m, pose.yaw_rad], pose_stamp_s=pose.stamp_s,
                              pose_at_scan=[at_scan.x_m, at_scan.y_m, at_scan.yaw_rad], scan_stamp_s=scan.stamp_s, scan_sequence=scan.sequence)
        self._send(cmd)
        record.update(cmd=[cmd.steer_rad, cmd.speed_mps], brake=cmd.brake, reason=cmd.reason, armed=self.safety.armed)
        if self.run_log:
            self.run_log.write("cycle", **record)
        if self.on_cycle is not None:
            self.on_cycle(self, record)

    def status_text(self) -> str:
        lat = np.array(self.latencies[-100:]) * 1000 if self.latencies else np.zeros(1)
        state = "armed" if self.safety.armed else ("fault: " + ",".join(sorted(self.safety.faults)) if self.safety.faults else "waiting")
        return f"{state}; cycles {self.summary.cycles}; misses {self.summary.deadline_misses}; p50 {np.median(lat):.1f} ms"

    # -- lifecycle ---------------------------------------------------------------------------------

    def request_stop(self) -> None:
        self.stop_event.set()

    async def run(self, time_limit_s: float | None = None, install_signals: bool = True) -> RunSummary:
        loop = asyncio.get_running_loop()
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.request_stop)
            loop.add_signal_handler(signal.SIGUSR1, lambda: self.safety.request_rearm(time.monotonic()))
        t0 = time.monotonic()
        cpu0 = time.process_time()
        tasks: list[asyncio.Task] = []
        if self.run_log:
            from cfu.configuration import to_mapping

            self.run_log.write("config", config=to_mapping(self.config), goal_xy_m=list(self.goal_xy) if self.goal_xy else None)
        try:
            self.actuator.brake()  # a known state before anything else
            await self.pose_source.start()
            await self.lidar.start()
            self._deadman.start()
            tasks = [asyncio.create_task(self._lidar_task(), name="lidar"), asyncio.create_task(self._pose_task(), name="pose")]
            control = asyncio.create_task(self._control_task(), name="control")
            tasks.append(control)
            self.notifier.ready(self.status_text())
            waiters = [control, *tasks[:2]]
            timeout = None if time_limit_s is None else max(0.0, time_limit_s)
            done, _ = await asyncio.wait(waiters, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if not done:
                self.summary.outcome = "time limit"
            for t in done:
                if t.exception() is not None:
                    raise t.exception()
        except Exception as exc:
            self.summary.outcome = "error"
            self.summary.error = f"{type(exc).__name__}: {exc}"
            log.exception("runtime failed")
        finally:
            self.stop_event.set()
            await self._shutdown(tasks)
            if install_signals:
                for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
                    loop.remove_signal_handler(sig)
            wall = time.monotonic() - t0
            self.summary.duration_s = wall
            self.summary.cpu_percent = 100.0 * (time.process_time() - cpu0) / max(wall, 1e-9)
            if self.latencies:
                lat = np.array(self.latencies) * 1000.0
                self.summary.latency_ms_p50 = float(np.percentile(lat, 50))
                self.summary.latency_ms_p99 = float(np.percentile(lat, 99))
                self.summary.latency_ms_max = float(lat.max())
            self.summary.path_length_m = self._path_length
            self.summary.faults = dict(self.safety.counters)
            self.summary.deadman_trips = self._deadman.trips
            if self.run_log:
                self.run_log.write("summary", **self.summary.to_dict())
                self.run_log.close()
        return self.summary

    async def _shutdown(self, tasks: list[asyncio.Task]) -> None:
        self.notifier.stopping()
        self.notifier.close()
        try:
            for _ in range(3):  # a few frames, in case one is lost
                self.actuator.brake()
        except Exception:  # noqa: BLE001 - keep shutting down
            log.exception("brake on shutdown failed")
        self._deadman.stop()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for stop in (self.lidar.stop, self.pose_source.stop):
            try:
                await asyncio.wait_for(stop(), timeout=2.0)
            except Exception:  # noqa: BLE001
                log.exception("stopping %s failed", stop)
        self._executor.shutdown(wait=False, cancel_futures=True)
