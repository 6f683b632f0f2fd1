"""The simulated robot: the real runtime against the in-package fakes, closing the loop here.

* LiDAR: :class:`drivers.rplidar.FakeS2` on a pseudo-terminal, fed by ray casting in the world
  map from the plant's current pose (through the mounting transform), read by the real driver.
* Pose: :class:`drivers.vicon.FakeViconSender` over loopback UDP into the real receiver.
* Actuation: the real actuator on python-can's virtual bus into :class:`drivers.can.FakeEcu`,
  whose decoded commands drive a bicycle plant integrated at ``sim.plant_rate_hz`` (speed tracks
  the commanded speed with a first-order lag and acceleration limits; the servo is rate limited;
  a released throttle coasts; a brake decelerates).

Nothing in the runtime knows it is simulated: only the configuration's port, address and
channel differ. The run writes ``run.jsonl`` (scans, poses, commands), ``summary.json`` and
``trajectory.png`` into the run folder.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import shutil
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cfu.maps import OccupancyGrid, load_map
from cfu.perception import LidarSpec, compose_pose, simulate_scan

from .config import RobotConfig
from .planner import build_controller
from .runtime import RunLog, Runtime, RunSummary
from .sdnotify import Notifier

__all__ = ["Plant", "SimResult", "run_sim"]

log = logging.getLogger(__name__)


class Plant:
    """A kinematic single-track robot driven by what the fake ECU decoded, in its own thread."""

    def __init__(self, grid: OccupancyGrid, start: tuple[float, float, float], ecu, wheelbase_m: float, max_steer_rad: float, rate_hz: float, footprint_points: np.ndarray, speed_tau_s: float = 0.15, max_accel_mps2: float = 3.0, coast_decel_mps2: float = 1.0, brake_decel_mps2: float = 4.0, steer_rate_radps: float = 6.0):
        self.grid = grid
        self.ecu = ecu
        self.wheelbase_m = wheelbase_m
        self.max_steer_rad = max_steer_rad
        self.dt = 1.0 / rate_hz
        self.points = footprint_points
        self.speed_tau_s = speed_tau_s
        self.max_accel = max_accel_mps2
        self.coast = coast_decel_mps2
        self.brake = brake_decel_mps2
        self.steer_rate = steer_rate_radps
        self._lock = threading.Lock()
        self.x, self.y, self.theta = start
        self.v = 0.0
        self.steer = 0.0
        self.collided = False
        self.trajectory: list[tuple[float, float, float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="plant", daemon=True)

    def pose(self) -> tuple[float, float, float]:
        with self._lock:
            return self.x, self.y, self.theta

    def start(self) -> "Plant":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _collides(self, x: float, y: float, th: float) -> bool:
        c, s = math.cos(th), math.sin(th)
        pts = np.stack([x + c * self.points[:, 0] - s * self.points[:, 1], y + s * self.points[:, 0] + c * self.points[:, 1]], axis=-1)
        return bool(self.grid.occupied_at(pts, outside=True).any())

    def step(self, now: float) -> None:
        cmd = self.ecu.poll(now)
        dt = self.dt
        with self._lock:
            target_steer = max(-self.max_steer_rad, min(self.max_steer_rad, cmd.steer_rad))
            ds = max(-self.steer_rate * dt, min(self.steer_rate * dt, target_steer - self.steer))
            self.steer += ds
            if cmd.throttle_released:
                accel = -self.coast if self.v > 0 else 0.0
            elif cmd.braking:
                accel = -self.brake if self.v > 0 else 0.0
            elif cmd.speed_mps is not None:
                accel = (cmd.speed_mps - self.v) / self.speed_tau_s
            else:
                accel = float(cmd.accel_mps2 or 0.0)
            accel = max(-self.brake, min(self.max_accel, accel))
            if self.collided:
                self.v = 0.0
                return
            v = max(0.0, self.v + accel * dt)
            th = self.theta + v / self.wheelbase_m * math.tan(self.steer) * dt
            th = (th + math.pi) % (2 * math.pi) - math.pi
            x = self.x + v * math.cos(th) * dt
            y = self.y + v * math.sin(th) * dt
            if self._collides(x, y, th):
                self.collided = True
                self.v = 0.0
                return
            self.x, self.y, self.theta, self.v = x, y, th, v
            self.trajectory.append((now, x, y, th, v))

    def _run(self) -> None:
        next_t = time.monotonic()
        n = 0
        status_every = max(1, int(round(0.02 / self.dt)))  # the VESC's STATUS at 50 Hz
        while not self._stop.is_set():
            next_t += self.dt
            self.step(time.monotonic())
            n += 1
            if n % status_every == 0:
                try:
                    self.ecu.send_status(self.v)
                except Exception:  # noqa: BLE001 - a protocol without STATUS frames
                    pass
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()


@dataclass
class SimResult:
    success: bool
    collided: bool
    final_distance_m: float
    time_s: float
    path_length_m: float
    summary: RunSummary
    run_dir: Path

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "collided": self.collided,
            "final_distance_m": round(self.final_distance_m, 3),
            "time_s": round(self.time_s, 2),
            "path_length_m": round(self.path_length_m, 3),
            **{f"runtime_{k}": v for k, v in self.summary.to_dict().items()},
            "run_dir": str(self.run_dir),
        }


def _free_can_channel() -> str:
    return f"cfu-sim-{uuid.uuid4().hex[:8]}"


async def run_sim(config: RobotConfig, run_dir: str | Path, goal_xy: tuple[float, float] | None = None, time_limit_s: float | None = None, hooks=None) -> SimResult:
    """Run the simulated robot to the goal (or the time limit); ``hooks(runtime, world)`` lets tests inject faults."""
    import can

    from drivers.can import FakeEcu, make_actuator
    from drivers.rplidar import FakeS2, RPLidarS2
    from drivers.vicon import FakeViconSender, ViconReceiver

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    sim = config.sim
    world_path = Path(sim.world)
    if not world_path.is_absolute() and not world_path.exists():
        world_path = Path(__file__).resolve().parents[1] / world_path
    grid, _ = load_map(world_path)
    goal = tuple(goal_xy or config.control.goal_xy_m or sim.goal_xy_m)
    mount = np.array([config.lidar.mount.x_m, config.lidar.mount.y_m, config.lidar.mount.yaw_rad])

    tmp = Path(tempfile.mkdtemp(prefix="cfu-sim-"))
    link = str(tmp / "rplidar")
    cfg = replace(
        config,
        lidar=replace(config.lidar, driver=replace(config.lidar.driver, port=link)),
        safety=replace(config.safety, auto_rearm=True),
    )
    controller, session = build_controller(cfg)  # refuses a mismatched model before anything starts

    # The vehicle the controller believes in is the plant's vehicle.
    mpc = config.control.mpc
    channel = _free_can_channel()
    ecu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    act_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    act_cfg = config.actuator.actuator
    act_cfg = replace(act_cfg, vesc=replace(act_cfg.vesc, timeout_s=sim.ecu_timeout_s))
    ecu = FakeEcu(ecu_bus, act_cfg, timeout_s=sim.ecu_timeout_s)
    plant = Plant(grid, sim.start_pose, ecu, mpc.vehicle.wheelbase_m, mpc.vehicle.max_steer_rad, sim.plant_rate_hz, mpc.cost.footprint.points())
    lidar_spec = LidarSpec(n_beams=sim.lidar_points_per_rev, max_range_m=sim.lidar_max_range_m)

    def ranges() -> np.ndarray:
        sensor = compose_pose(np.array(plant.pose()), mount)
        return simulate_scan(grid, sensor, lidar_spec).ranges_m

    fake_lidar = FakeS2(ranges, points_per_rev=sim.lidar_points_per_rev, rate_hz=10.0, link_path=link, max_distance_m=sim.lidar_max_range_m)
    receiver = ViconReceiver(replace(config.pose.vicon, host="127.0.0.1", port=0))
    rng = np.random.default_rng(config.control.seed)

    def vicon_pose():
        x, y, th = plant.pose()
        n = sim.vicon_noise_m
        return (x + rng.normal(0, n), y + rng.normal(0, n), th + rng.normal(0, n))

    actuator = make_actuator(act_cfg, act_bus)
    run_log = RunLog(run_dir / "run.jsonl", cfg.log.log_scans, cfg.log.scan_decimation)
    run_log.write("sim", provider=session.provider if session else None, start_pose=list(sim.start_pose), world=str(world_path))
    runtime = Runtime(cfg, RPLidarS2(cfg.lidar.driver), receiver, actuator, controller, goal, Notifier(), run_log)
    sender = None
    summary = None
    t0 = time.monotonic()
    try:
        fake_lidar.start()
        await receiver.start()
        host, port = receiver.local_address[:2]
        sender = FakeViconSender("127.0.0.1", port, vicon_pose, rate_hz=sim.vicon_rate_hz, object_name=cfg.pose.vicon.object_name)
        sender.start()
        plant.start()

        def watch(rt, record):
            if plant.collided:
                rt.request_stop()

        runtime.on_cycle = watch
        if hooks is not None:
            hooks(runtime, {"plant": plant, "ecu": ecu, "lidar": fake_lidar, "vicon": sender})
        summary = await runtime.run(time_limit_s=time_limit_s or sim.time_limit_s, install_signals=threading.current_thread() is threading.main_thread())
    finally:
        elapsed = time.monotonic() - t0
        if summary is None:  # failed before the runtime ran: it did not close these
            await receiver.stop()
            run_log.close()
        if sender is not None:
            sender.close()
        # Let the plant coast to a stop under the brake before stopping it.
        await asyncio.sleep(0.2)
        plant.stop()
        fake_lidar.close()
        actuator.close()
        for bus in (ecu_bus, act_bus):
            bus.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    x, y, _ = plant.pose()
    dist = math.hypot(goal[0] - x, goal[1] - y)
    traj = np.array(plant.trajectory) if plant.trajectory else np.zeros((0, 5))
    length = float(np.hypot(*np.diff(traj[:, 1:3], axis=0).T).sum()) if len(traj) > 1 else 0.0
    success = (not plant.collided) and dist <= cfg.control.goal_tolerance_m + 0.05 and summary.outcome == "arrived"
    result = SimResult(success, plant.collided, dist, elapsed, length, summary, run_dir)
    (run_dir / "summary.json").write_text(json.dumps(result.to_dict(), indent=1))
    try:
        _plot(grid, traj, sim.start_pose, goal, run_dir / "trajectory.png", result)
    except ImportError:
        log.info("matplotlib not installed: no trajectory plot")
    return result


def _plot(grid: OccupancyGrid, traj: np.ndarray, start, goal, path: Path, result: SimResult) -> None:
    from cfu.plotting import _plt, grid_extent

    plt = _plt()
    h, w = grid.occupied.shape
    fig, ax = plt.subplots(figsize=(8, 8 * h / w + 0.6))
    ax.imshow(grid.occupied, cmap="Greys", extent=grid_extent(grid.geometry), origin="upper", interpolation="nearest")
    if len(traj):
        sc = ax.scatter(traj[:, 1], traj[:, 2], c=traj[:, 4], s=2, cmap="viridis", vmin=0)
        fig.colorbar(sc, ax=ax, fraction=0.03, label="speed [m/s]")
    ax.plot(start[0], start[1], "o", color="tab:blue", label="start")
    ax.plot(*goal, "*", color="gold", markeredgecolor="k", markersize=16, label="goal")
    s = result.summary
    ax.set_title(f"{'success' if result.success else 'failure'}: {result.time_s:.1f} s, {result.path_length_m:.1f} m, loop p50 {s.latency_ms_p50:.1f} / p99 {s.latency_ms_p99:.1f} ms, misses {s.deadline_misses}")
    ax.legend(loc="lower right")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
