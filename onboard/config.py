"""The robot's configuration: one YAML file, validated into frozen dataclasses on load.

Unknown keys, wrong types and out-of-range values are refused with the dotted key named
(``control.rate_hz: must be >= 1, got 0``); the CLI exits with status 2 and never enables the
actuator. Units are SI and in every name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from cfu.configuration import ConfigError, from_mapping, load_yaml
from cfu.controllers import CONTROLLER_NAMES, ControllerConfig
from cfu.inference import SessionConfig
from cfu.perception import LocalMapSpec
from drivers.can import ActuatorConfig
from drivers.rplidar import RPLidarConfig
from drivers.vicon import ViconConfig

__all__ = [
    "MountConfig",
    "LidarSection",
    "PoseSection",
    "CanBusConfig",
    "ActuatorSection",
    "ModelSection",
    "ControlSection",
    "SafetySection",
    "LogSection",
    "SimSection",
    "RobotConfig",
    "load_config",
    "ConfigError",
]


@dataclass(frozen=True)
class MountConfig:
    """Pose of the LiDAR in the robot frame (REP-103: x forward, y left, yaw counter-clockwise)."""

    x_m: float = 0.0
    y_m: float = 0.0
    yaw_rad: float = field(default=0.0, metadata={"range": (-math.pi, math.pi)})


@dataclass(frozen=True)
class LidarSection:
    driver: RPLidarConfig = RPLidarConfig()
    mount: MountConfig = MountConfig()
    stale_after_s: float = field(default=0.25, metadata={"range": (0.01, 10.0)})
    min_range_m: float = field(default=0.15, metadata={"range": (0.0, 10.0)})  # the robot's own body
    max_range_m: float = field(default=12.0, metadata={"range": (0.1, 40.0)})


@dataclass(frozen=True)
class PoseSection:
    source: str = field(default="vicon", metadata={"choices": ("vicon",)})
    vicon: ViconConfig = ViconConfig()
    stale_after_s: float = field(default=0.3, metadata={"range": (0.005, 10.0)})  # ~3 control periods
    speed_filter_tau_s: float = field(default=0.08, metadata={"range": (0.0, 10.0)})
    buffer_s: float = field(default=1.0, metadata={"range": (0.1, 60.0)})


@dataclass(frozen=True)
class CanBusConfig:
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = field(default=500_000, metadata={"range": (10_000, 8_000_000)})


@dataclass(frozen=True)
class ActuatorSection:
    bus: CanBusConfig = CanBusConfig()
    # Limits that admit the controller's vehicle (30 deg, 2.5 m/s): the drivers' own defaults are
    # more conservative and would fail validation against the MPC vehicle.
    actuator: ActuatorConfig = ActuatorConfig(max_steer_rad=math.radians(30.0), max_speed_mps=2.5)


@dataclass(frozen=True)
class ModelSection:
    path: str = ""  # "" = the shipped model's sampler_T<steps>.onnx (cfu/models/default)
    session: SessionConfig = SessionConfig()


@dataclass(frozen=True)
class ControlSection:
    rate_hz: float = field(default=10.0, metadata={"range": (1.0, 200.0)})
    controller: str = field(default="cfu-mppi", metadata={"choices": CONTROLLER_NAMES})
    goal_xy_m: tuple[float, float] | None = None  # world frame; the command line may set it
    goal_tolerance_m: float = field(default=0.3, metadata={"range": (0.01, 10.0)})
    # Near the goal the speed command is capped at sqrt(2 a d) so that the robot can stop there.
    goal_approach_decel_mps2: float = field(default=1.5, metadata={"range": (0.1, 20.0)})
    mpc: ControllerConfig = ControllerConfig()
    local_map: LocalMapSpec = LocalMapSpec()
    seed: int = 0


@dataclass(frozen=True)
class SafetySection:
    """Limits the safety layer enforces on every command, and how faults latch."""

    max_steer_rate_radps: float = field(default=4.0, metadata={"range": (0.01, 100.0)})
    max_speed_step_mps: float = field(default=0.35, metadata={"range": (0.0, 10.0)})  # per control period
    deadman_timeout_s: float = field(default=0.35, metadata={"range": (0.01, 10.0)})
    auto_rearm: bool = False  # True: fresh data alone clears a latched fault (simulation only)
    brake_on_arrival: bool = True


@dataclass(frozen=True)
class LogSection:
    run_dir: str = ""  # "" = no run log
    log_scans: bool = True
    scan_decimation: int = field(default=1, metadata={"range": (1, 100)})


@dataclass(frozen=True)
class SimSection:
    """The simulated robot (``cfu-onboard --sim``)."""

    world: str = "config/worlds/s_turn.yaml"
    start_pose: tuple[float, float, float] = (1.0, 1.0, 0.6)
    goal_xy_m: tuple[float, float] = (9.0, 1.5)
    plant_rate_hz: float = field(default=100.0, metadata={"range": (10.0, 2000.0)})
    lidar_points_per_rev: int = field(default=1600, metadata={"range": (90, 4000)})
    lidar_max_range_m: float = field(default=8.0, metadata={"range": (0.5, 40.0)})
    vicon_rate_hz: float = field(default=100.0, metadata={"range": (1.0, 1000.0)})
    vicon_noise_m: float = field(default=0.002, metadata={"range": (0.0, 1.0)})
    ecu_timeout_s: float = field(default=0.25, metadata={"range": (0.01, 10.0)})
    time_limit_s: float = field(default=60.0, metadata={"range": (1.0, 3600.0)})


@dataclass(frozen=True)
class RobotConfig:
    lidar: LidarSection = LidarSection()
    pose: PoseSection = PoseSection()
    actuator: ActuatorSection = ActuatorSection()
    model: ModelSection = ModelSection()
    control: ControlSection = ControlSection()
    safety: SafetySection = SafetySection()
    log: LogSection = LogSection()
    sim: SimSection = SimSection()

    @property
    def period_s(self) -> float:
        return 1.0 / self.control.rate_hz

    def __post_init__(self) -> None:
        mpc = self.control.mpc
        if abs(mpc.dt_s - self.period_s) > 1e-9:
            raise ConfigError("control.mpc.dt_s", f"must equal the control period 1/rate_hz = {self.period_s:g} s, got {mpc.dt_s}")
        act = self.actuator.actuator
        if mpc.vehicle.max_steer_rad > act.max_steer_rad + 1e-9:
            raise ConfigError(
                "control.mpc.vehicle.max_steer_rad",
                f"{mpc.vehicle.max_steer_rad} exceeds actuator.actuator.max_steer_rad {act.max_steer_rad}",
            )
        if mpc.vehicle.max_speed_mps > act.max_speed_mps + 1e-9:
            raise ConfigError(
                "control.mpc.vehicle.max_speed_mps",
                f"{mpc.vehicle.max_speed_mps} exceeds actuator.actuator.max_speed_mps {act.max_speed_mps}",
            )


def load_config(path: str | Path | None) -> RobotConfig:
    """Load and validate ``path`` (``None``: all defaults)."""
    if path is None:
        return RobotConfig()
    return load_yaml(path, RobotConfig)


def config_from_dict(data: dict) -> RobotConfig:
    return from_mapping(RobotConfig, data)
