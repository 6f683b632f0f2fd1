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
from cfu.controllers import ControllerConfig, controller_spec
from cfu.crowd import CrowdConfig
from cfu.inference import SessionConfig
from cfu.mission import MissionConfig
from cfu.navigator import NavigatorConfig
from cfu.perception import LocalMapSpec
from cfu.planning import PlannerConfig
from cfu.plant import PlantConfig, drivable_vehicle
from cfu.tracking import TrackerConfig
from drivers.can import ActuatorConfig, VescConfig
from drivers.rplidar import RPLidarConfig
from drivers.vicon import ViconConfig

from .separation import SeparationConfig

__all__ = [
    "MountConfig",
    "LidarSection",
    "PoseSection",
    "CanBusConfig",
    "ActuatorSection",
    "ModelSection",
    "ControlSection",
    "SafetySection",
    "OperatorSection",
    "LogSection",
    "LiveSection",
    "SimSection",
    "OverloadConfig",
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
    """The LiDAR and the checks of what it sends (docs/safety.md)."""

    driver: RPLidarConfig = RPLidarConfig()
    mount: MountConfig = MountConfig()
    # A scan is stamped at its last point; at 10 Hz the next arrives 0.1 s later.
    stale_after_s: float = field(default=0.25, metadata={"range": (0.12, 0.5)})
    # Nearer returns are the robot's own body, the window or a cover over it (an S2 measures from
    # 0.05 m): they are neither mapped nor count as seen.
    min_range_m: float = field(default=0.15, metadata={"range": (0.05, 10.0)})
    max_range_m: float = field(default=12.0, metadata={"range": (0.1, 40.0)})  # the local map's range
    # Content: fewer beams than this share returning from min_range_m or farther (up to the driver's
    # max_range_m, the S2's 30 m: walls beyond max_range_m count) is a blind or covered LiDAR
    # ("lidar blind"). An open hall within the S2's reach is not.
    min_valid_fraction: float = field(default=0.05, metadata={"range": (0.0, 1.0)})
    # The same ranges this many scans in a row while the robot moved frozen_motion_m: "lidar frozen".
    frozen_after_scans: int = field(default=3, metadata={"range": (1, 100)})
    frozen_motion_m: float = field(default=0.05, metadata={"range": (0.0, 10.0)})
    #: Each scan against its predecessor moved by the pose change (onboard/scancheck.py): "lidar frozen"
    #: (stays while the pose moves), "lidar motion mismatch" (moves otherwise than the pose),
    #: "lidar walls lost" / "lidar dark sector" (predicted walls seen through / without a return).
    motion_check: bool = True
    motion_tol_m: float = field(default=0.03, metadata={"range": (0.005, 0.5)})  # a bin matches within it (+0.5 % of the range)
    motion_gain_fraction: float = field(default=0.2, metadata={"range": (0.05, 1.0)})  # of the paired bins, for a verdict
    motion_alt_shift_m: float = field(default=0.1, metadata={"range": (0.02, 1.0)})  # the alternative hypotheses' steps
    motion_alt_yaw_rad: float = field(default=0.1, metadata={"range": (0.05, 0.5)})  # and their turns
    #: A scan's stamp may be off its sensing time by this much (a loaded CPU reads the serial late):
    #: while turning, the heading error it makes is no mismatch (onboard/scancheck.py).
    motion_time_tol_s: float = field(default=0.1, metadata={"range": (0.0, 0.3)})
    lost_fraction: float = field(default=0.25, metadata={"range": (0.05, 1.0)})  # of the bins with a predicted wall
    lost_min_deg: float = field(default=45.0, metadata={"range": (5.0, 360.0)})  # and at least this many degrees of bins
    wall_lost_margin_m: float = field(default=0.5, metadata={"range": (0.05, 10.0)})  # a return this far beyond the wall


@dataclass(frozen=True)
class PoseSection:
    """The pose source and the checks of what it sends (docs/safety.md)."""

    source: str = field(default="vicon", metadata={"choices": ("vicon",)})
    vicon: ViconConfig = ViconConfig()
    stale_after_s: float = field(default=0.3, metadata={"range": (0.02, 0.5)})  # ~3 control periods
    speed_filter_tau_s: float = field(default=0.08, metadata={"range": (0.0, 10.0)})
    buffer_s: float = field(default=1.0, metadata={"range": (0.1, 60.0)})
    # A pose farther than max_speed * dt * (1 + margin) + jump_margin_m from the last one: "pose jump".
    jump_speed_margin: float = field(default=0.5, metadata={"range": (0.0, 10.0)})
    jump_margin_m: float = field(default=0.15, metadata={"range": (0.0, 10.0)})
    relock_after_poses: int = field(default=10, metadata={"range": (1, 10000)})
    # ... or farther than that from the last accepted pose >= jump_window_s old (steps under the
    # per-frame limit do not add up); 0 = per frame only.
    jump_window_s: float = field(default=0.2, metadata={"range": (0.0, 1.0)})
    # The pose's displacement over wheels_window_s against the wheels' (onboard.odometry): more
    # than wheels_abs_m + wheels_fraction x the wheels' path apart is "pose vs wheels" (docs/safety.md).
    wheels_check: bool = True
    wheels_window_s: float = field(default=0.5, metadata={"range": (0.1, 2.0)})
    wheels_abs_m: float = field(default=0.05, metadata={"range": (0.01, 0.5)})
    wheels_fraction: float = field(default=0.1, metadata={"range": (0.0, 0.5)})
    # ... + wheels_accel_mps2 x h^2 / 2 for a pose h seconds after the last STATUS (its speed is held):
    # the car's largest |acceleration| (the plant's brake_decel_mps2).
    wheels_accel_mps2: float = field(default=4.0, metadata={"range": (0.0, 20.0)})
    # Odometry integrates across gaps between STATUS samples up to this long (longer: it starts again).
    wheels_max_gap_s: float = field(default=0.25, metadata={"range": (0.02, 1.0)})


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
    # The servo must reach the steering limit (gain 0.9 / rad: 0.5 + 0.9 * 0.524 = 0.97 of its
    # travel; calibrate on the car) and the VESC's timeout is lowered from its firmware default
    # of 1 s (set the same in the VESC configuration, docs/drivers.md).
    actuator: ActuatorConfig = ActuatorConfig(max_steer_rad=math.radians(30.0), max_speed_mps=2.5,
                                              vesc=VescConfig(servo_gain_per_rad=0.9, timeout_s=0.25))


@dataclass(frozen=True)
class ModelSection:
    path: str = ""  # "" = the shipped model's sampler_T<steps>.onnx (cfu/models/default)
    session: SessionConfig = SessionConfig()


@dataclass(frozen=True)
class OverloadConfig:
    """The overload policy (onboard/core.py): the budget K follows the compute time."""

    min_budget: int = field(default=256, metadata={"range": (2, 10**6)})
    target_utilisation: float = field(default=0.6, metadata={"range": (0.05, 1.0)})  # of the period, after a shrink
    shrink_above: float = field(default=0.8, metadata={"range": (0.05, 10.0)})
    grow_below: float = field(default=0.45, metadata={"range": (0.0, 10.0)})
    grow_after_cycles: int = field(default=5, metadata={"range": (1, 10000)})
    grow_factor: float = field(default=1.5, metadata={"range": (1.0, 4.0)})
    max_latency_periods: float = field(default=2.0, metadata={"range": (1.0, 10.0)})  # later plans brake
    #: A tick that comes while the plan still computes sends a held command (ControlCore.hold)
    #: instead of nothing: the actuator's timeout and the deadman hear from the loop every period.
    hold_late_plans: bool = True
    overload_after_cycles: int = field(default=5, metadata={"range": (1, 1000)})  # plans over the period at the smallest budget, of the last twice as many: an overload
    # An overload (the line above) brakes while it lasts: it is over after recover_after_cycles plans
    # in a row that fit the period, and the robot drives on by itself. It latches the fault for a
    # person when one episode lasts latch_after_s, or when latch_after_episodes begin within
    # episode_window_s (a computer that cannot keep up, not a burst of another process).
    recover_after_cycles: int = field(default=10, metadata={"range": (1, 10000)})
    latch_after_s: float = field(default=5.0, metadata={"range": (0.0, 3600.0)})
    latch_after_episodes: int = field(default=3, metadata={"range": (1, 1000)})
    episode_window_s: float = field(default=60.0, metadata={"range": (1.0, 86400.0)})

    def __post_init__(self) -> None:
        if self.grow_below >= self.shrink_above:
            raise ValueError(f"grow_below ({self.grow_below}) must be below shrink_above ({self.shrink_above})")


@dataclass(frozen=True)
class ControlSection:
    rate_hz: float = field(default=10.0, metadata={"range": (1.0, 200.0)})
    controller: str = "cfu-mppi"  # a built-in (cfu.controllers.CONTROLLER_NAMES) or a cfu.controllers plugin
    goal_xy_m: tuple[float, float] | None = None  # pose frame; the command line or `cfu-onboard ctl goal` may set it
    # A route to the goal: waypoints in the pose frame (the goal is its last point unless goal_xy_m is set).
    route_xy_m: tuple[tuple[float, float], ...] | None = None
    # A static map (ROS map_server yaml, MovingAI with map_cell_size_m) in the pose frame: goals
    # then get a route from the global planner.
    map: str = ""
    map_cell_size_m: float = field(default=0.0, metadata={"range": (0.0, 10.0)})

    planner: PlannerConfig = PlannerConfig()
    mission: MissionConfig = MissionConfig()
    # Goal checking (yaw, stopped), progress checks and recoveries (cfu.navigator); its xy
    # tolerance is goal_tolerance_m.
    navigator: NavigatorConfig = NavigatorConfig()
    goal_tolerance_m: float = field(default=0.3, metadata={"range": (0.01, 10.0)})
    # Near the goal the speed command is capped at sqrt(2 a d) so that the robot can stop there.
    goal_approach_decel_mps2: float = field(default=1.5, metadata={"range": (0.1, 20.0)})
    # When even the executed plan's rollout collides, the speed command is capped so that the
    # robot can stop short of that collision: a reaction time (a period, the actuator's lag) at
    # the speed, then this deceleration, within the distance less a margin (0 = off). MPPI alone
    # drives the best of its colliding plans at full speed.
    collision_approach_decel_mps2: float = field(default=2.0, metadata={"range": (0.0, 20.0)})
    collision_reaction_s: float = field(default=0.25, metadata={"range": (0.0, 2.0)})
    collision_margin_m: float = field(default=0.05, metadata={"range": (0.0, 2.0)})

    mpc: ControllerConfig = ControllerConfig()
    # The controller plans within the safety layer's steering rate (safety.max_steer_rate_radps,
    # or mpc.max_steer_rate_radps where lower), from the steering last sent: what it rolls out is
    # what the rate-limited actuator drives. False: plans jump, and the safety layer cuts them.
    plan_steer_rate: bool = True

    local_map: LocalMapSpec = LocalMapSpec()
    #: What moves in the scans (people): cfu.tracking; its moving tracks go to the dynamic_obstacle
    #: critic (mpc.prediction) and the safety layer's speed and separation monitor.
    tracker: TrackerConfig = TrackerConfig()
    overload: OverloadConfig = OverloadConfig()
    # The plan in a process of its own (onboard.planproc), so it never waits for the interpreter
    # lock that the drivers and the run log hold; real time only. Faster with spare cores, slower
    # on a saturated CPU (docs/design.md).
    plan_process: bool = False
    # With plan_process: the planner process polls for its next plan instead of sleeping in the
    # kernel, so its core never idles between plans. On the 2-core VM a plan that followed 90 ms of
    # sleep took 1.6x the same plan run back to back (10.9 against 6.8 ms), 7.9 ms when the 90 ms
    # were spent polling: a halted core wakes cold. Costs one core at 100 % (docs/design.md).
    plan_busy_wait: bool = False
    # The controllers' random stream (sampler uniforms, perturbations): a run is reproducible for it.
    seed: int = 0

    def __post_init__(self) -> None:
        try:
            controller_spec(self.controller)
        except ValueError as exc:
            raise ConfigError("control.controller", str(exc)) from None
        if self.plan_busy_wait and not self.plan_process:
            raise ConfigError("control.plan_busy_wait", "needs control.plan_process: true (the planner's own process polls; "
                              "the robot's process must never spin on the interpreter lock)")


@dataclass(frozen=True)
class SafetySection:
    """Limits the safety layer enforces on every command, and how faults latch."""

    max_steer_rate_radps: float = field(default=4.0, metadata={"range": (0.01, 100.0)})
    max_speed_step_mps: float = field(default=0.35, metadata={"range": (0.0, 10.0)})  # per control period
    # Backwards at most this fast (0 = never: a negative speed command is 0, a brake). Must not exceed
    # actuator.actuator.max_reverse_speed_mps, and must reach the VESC's slowest speed (checked at load).
    max_reverse_speed_mps: float = field(default=0.0, metadata={"range": (0.0, 5.0)})
    # A command against the motion waits at 0 until the measured |speed| is below this (reverse only).
    direction_change_below_mps: float = field(default=0.1, metadata={"range": (0.0, 1.0)})
    # Fires before the actuator's own timeout and after the longest gap between two commands of a
    # healthy loop (a period plus a plan that the overload policy still accepts): checked at load.
    deadman_timeout_s: float = field(default=0.2, metadata={"range": (0.05, 1.0)})
    # > 0: the deadman thread re-sends the loop's last frame set this often while the loop is alive
    # (fed within deadman_timeout_s), and repeats its brake as often, so the actuator's own timeout
    # may be shorter than the deadman's: the car brakes soon after the process dies or the bus fails.
    # 0: only the loop's commands; then the deadman fires DEADMAN_MARGIN_S before that timeout.
    deadman_refresh_s: float = field(default=0.0, metadata={"range": (0.0, 0.5)})
    auto_rearm: bool = False  # True: fresh data alone clears a latched fault (refused outside --sim)
    arm_on_start: bool = False  # True: the first arming after start is automatic (refused outside --sim)
    max_failed_cycles: int = field(default=5, metadata={"range": (1, 1000)})  # in a row: "cycle errors"
    #: A re-arm request clears the latched faults only once each one's cause has been gone this long,
    #: and at most once per this time (SafetySupervisor.request_rearm).
    rearm_hold_s: float = field(default=1.0, metadata={"range": (0.2, 60.0)})
    brake_on_arrival: bool = True  # at the goal (the navigator's arrived) the command is a brake, whatever the plan
    # Speed and separation near people (onboard.separation): needs control.tracker.
    separation: SeparationConfig = SeparationConfig()


@dataclass(frozen=True)
class OperatorSection:
    """The command socket (``onboard.commands``): what one client may ask, how often, and how far.

    A request line is at most ``max_request_bytes`` and ``max_json_depth`` deep (the event loop
    parses it: json.loads holds the interpreter for the whole line, in any thread, so the line
    limit is what bounds the loop's pause; a 256 KiB line parses in 20-50 ms on a loaded core,
    well inside the deadman); a route has at most ``max_route_points`` (10,000: ~200 KiB). Goals and routes are checked and planned off the event loop, one
    at a time, within ``plan_timeout_s`` (a second one meanwhile gets "busy"). Without a map a goal
    or waypoint farther than ``max_goal_distance_m`` from the robot's pose is refused."""

    max_request_bytes: int = field(default=256 * 1024, metadata={"range": (1024, 4 << 20)})
    max_json_depth: int = field(default=6, metadata={"range": (3, 64)})
    max_route_points: int = field(default=10_000, metadata={"range": (2, 100_000)})
    max_connections: int = field(default=8, metadata={"range": (1, 256)})
    idle_timeout_s: float = field(default=30.0, metadata={"range": (0.1, 3600.0)})
    # A token bucket per connection: this many requests a second, bursts of request_burst.
    requests_per_s: float = field(default=4.0, metadata={"range": (0.1, 1000.0)})
    request_burst: int = field(default=8, metadata={"range": (1, 1000)})
    plan_timeout_s: float = field(default=5.0, metadata={"range": (0.1, 600.0)})
    max_goal_distance_m: float = field(default=15.0, metadata={"range": (0.1, 10_000.0)})


@dataclass(frozen=True)
class LogSection:
    run_dir: str = ""  # "" = no run log
    log_scans: bool = True
    scan_decimation: int = field(default=1, metadata={"range": (1, 100)})
    # Each run writes run-<start>-<stamp>-<part>.mcap (run.mcap links to the current one), a new
    # part at max_bytes, each beginning with the config record. The folder keeps max_total_bytes:
    # the oldest ordinary runs go first; a crash loop's first run and runs that latched a fault
    # stay longest (onboard.runlog).
    max_bytes: int = field(default=64 * 1024 * 1024, metadata={"range": (1 << 16, 1 << 40)})  # the config record alone is ~8 KB
    max_total_bytes: int = field(default=384 * 1024 * 1024, metadata={"range": (3 << 16, 1 << 42)})
    rollouts: bool = True  # each cycle's 64 sampled rollouts in the log (/cfu/rollouts: its largest channel); a live view gets them either way

    def __post_init__(self) -> None:
        if self.max_total_bytes < 3 * self.max_bytes:
            raise ValueError(f"max_total_bytes ({self.max_total_bytes}) must hold at least 3 parts of max_bytes ({self.max_bytes}): "
                             "the current one, a crash loop's first run and one more")


@dataclass(frozen=True)
class LiveSection:
    """The live view (onboard.live, --live [PORT]): the run log's channels on a Foxglove WebSocket server.

    Published off the control loop's thread: a slow viewer loses messages, never the loop's time.
    """

    enabled: bool = False  # or --live [PORT] on the command line
    host: str = "127.0.0.1"  # the address served: a loopback one unless allow_remote
    port: int = field(default=8765, metadata={"range": (0, 65535)})  # 0 = any free port (logged)
    # Serve a host that is not a loopback address: the protocol has no authentication (the server is read-only).
    allow_remote: bool = False
    # The publisher takes the newest record of each kind at most this often (a 100 Hz pose is thinned).
    max_rate_hz: float = field(default=20.0, metadata={"range": (1.0, 200.0)})
    # The server's queue per viewer [messages]; a slow viewer loses its oldest messages.
    backlog_messages: int = field(default=256, metadata={"range": (16, 65536)})
    # The simulators (--sim, --sim --lockstep) wait this long for a viewer before the run starts (0 = no
    # wait); the robot never waits.
    wait_for_viewer_s: float = field(default=0.0, metadata={"range": (0.0, 3600.0)})

    def __post_init__(self) -> None:
        from .live import is_loopback

        if not self.allow_remote and not is_loopback(self.host):
            raise ConfigError("live.host", f"{self.host!r} is not a loopback address: the live view has no authentication; "
                              "set live.allow_remote: true to serve it on the network")


@dataclass(frozen=True)
class SimSection:
    """The simulated robot (``cfu-onboard --sim``)."""

    world: str = "config/worlds/s_turn.yaml"
    world_cell_size_m: float = field(default=0.0, metadata={"range": (0.0, 10.0)})  # MovingAI maps
    start_pose: tuple[float, float, float] = (1.0, 1.0, 0.6)
    goal_xy_m: tuple[float, float] = (9.0, 1.5)
    plant_rate_hz: float = field(default=100.0, metadata={"range": (10.0, 2000.0)})
    plant: PlantConfig = PlantConfig()
    lidar_points_per_rev: int = field(default=1600, metadata={"range": (80, 4000)})
    #: The fake S2's reach: ray-cast this far, farther is sent as no return (distance 0), as the S2
    #: does in DenseBoost beyond its 30 m. Shorter ranges make an open hall look blind.
    lidar_max_range_m: float = field(default=30.0, metadata={"range": (0.5, 40.0)})
    lidar_noise_m: float = field(default=0.0, metadata={"range": (0.0, 1.0)})  # Gaussian range noise of the fake S2 (std)
    vicon_rate_hz: float = field(default=100.0, metadata={"range": (1.0, 1000.0)})  # the fake Vicon's frame rate
    vicon_noise_m: float = field(default=0.002, metadata={"range": (0.0, 1.0)})  # its position noise (std)
    ecu_timeout_s: float = field(default=0.25, metadata={"range": (0.01, 10.0)})  # the fake VESC brakes after this without a command
    time_limit_s: float = field(default=60.0, metadata={"range": (1.0, 3600.0)})  # a run that has not arrived by then ends ("time limit")
    # People (cfu.crowd, docs/crowds.md): a track file to replay, or a social force crowd
    # (density_per_m2 > 0); seen by the fake S2, checked against the footprint at the plant rate.
    crowd: CrowdConfig = CrowdConfig()

    def __post_init__(self) -> None:
        if self.lidar_points_per_rev % 40:
            raise ValueError(f"lidar_points_per_rev must be a multiple of 40 (dense capsules), got {self.lidar_points_per_rev}")


@dataclass(frozen=True)
class RobotConfig:
    lidar: LidarSection = LidarSection()
    pose: PoseSection = PoseSection()
    actuator: ActuatorSection = ActuatorSection()
    model: ModelSection = ModelSection()
    control: ControlSection = ControlSection()
    safety: SafetySection = SafetySection()
    operator: OperatorSection = OperatorSection()
    log: LogSection = LogSection()
    live: LiveSection = LiveSection()
    sim: SimSection = SimSection()
    # Keys allowed to break their safety limit (onboard.limits), each with a reason: refused
    # outside this list on the robot, printed at every start and by check-config.
    unsafe_overrides: dict[str, str] = field(default_factory=dict)

    @property
    def period_s(self) -> float:
        return 1.0 / self.control.rate_hz

    @property
    def drive_floor_mps(self) -> float | None:
        """The slowest speed command the actuator drives rather than brakes (None: any): the VESC's
        minimum ERPM in rpm mode (``vesc.min_speed_mps``)."""
        act = self.actuator.actuator
        if act.protocol != "vesc" or act.vesc.throttle_mode != "rpm":
            return None
        return act.vesc.min_speed_mps

    def __post_init__(self) -> None:
        mpc = self.control.mpc
        if abs(mpc.dt_s - self.period_s) > 1e-9:
            raise ConfigError("control.mpc.dt_s", f"must equal the control period 1/rate_hz = {self.period_s:g} s, got {mpc.dt_s}")
        act = self.actuator.actuator
        ov = self.control.overload
        if ov.min_budget > mpc.budget:
            raise ConfigError("control.overload.min_budget", f"{ov.min_budget} exceeds control.mpc.budget {mpc.budget}")
        sess = self.model.session
        # The TensorRT engine is built for a range of K: the budget the controller may use, from
        # the overload floor to the full budget, must lie inside it (the CFU half of the split).
        if self.control.controller.startswith("cfu-"):
            lo = max(1, int(round(mpc.split * ov.min_budget)))
            hi = int(round(mpc.split * mpc.budget))
            if lo < sess.min_k or hi > sess.max_k:
                raise ConfigError("model.session", f"the CFU sampler runs K in [{lo}, {hi}] (split x [overload.min_budget, mpc.budget]) "
                                  f"but the TensorRT profile is [{sess.min_k}, {sess.max_k}]")
        self._check_deadman()
        dm = self.safety.deadman_timeout_s
        gap = self.period_s * (1.0 + ov.shrink_above)
        if dm < gap - 1e-9:
            raise ConfigError("safety.deadman_timeout_s", f"{dm} s is shorter than a healthy loop's longest gap between commands "
                              f"({gap:.3f} s: a period plus a plan of control.overload.shrink_above periods)")
        floor = self.drive_floor_mps
        self._check_reverse(floor)
        # A positive controller speed floor is a crawl the VESC must drive; 0 or below, the controller
        # plans stops (and reverse), and |speed| below the VESC's floor is a brake (CycleIO.apply).
        if floor is not None and 0.0 < mpc.vehicle.min_speed_mps < floor - 1e-9:
            raise ConfigError("control.mpc.vehicle.min_speed_mps", f"{mpc.vehicle.min_speed_mps} m/s is below the VESC's minimum speed "
                              f"{floor:.3f} m/s (vesc.min_erpm / erpm_per_mps): its firmware brakes slower speed commands")
        if floor is not None and self.safety.max_speed_step_mps < floor:
            raise ConfigError("safety.max_speed_step_mps", f"{self.safety.max_speed_step_mps} m/s a period cannot reach the VESC's slowest "
                              f"speed {floor:.3f} m/s from a stop (vesc.min_erpm / erpm_per_mps): the robot could never start")
        travel = _servo_travel_rad(act)
        if travel is not None and act.max_steer_rad > travel + 1e-6:
            raise ConfigError("actuator.actuator.max_steer_rad", f"{act.max_steer_rad} rad exceeds the servo's travel {travel:.4f} rad "
                              "(vesc.servo_center/servo_gain_per_rad/servo_min/servo_max): commands would be clipped silently")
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

    @property
    def plant_vehicle(self):
        """The simulated car's speed range: what the actuator can drive, reverse included (the
        controller's ``mpc.vehicle.min_speed_mps`` is a planning floor, not the car's)."""
        return drivable_vehicle(self.control.mpc.vehicle, self.actuator.actuator.max_reverse_speed_mps)

    def _check_deadman(self) -> None:
        """The deadman's frames reach the actuator DEADMAN_MARGIN_S before its own timeout: the
        deadman itself (no refresh), or its longest gap between frames (refresh and brake repeats)."""
        act = self.actuator.actuator
        timeout = act.vesc.timeout_s if act.protocol == "vesc" else act.generic.timeout_s
        dm, refresh = self.safety.deadman_timeout_s, self.safety.deadman_refresh_s
        key_t = "actuator.actuator.vesc.timeout_s" if act.protocol == "vesc" else "actuator.actuator.generic.timeout_s"
        for key, t in ((key_t, timeout), ("sim.ecu_timeout_s", self.sim.ecu_timeout_s)):
            if refresh > 0:
                if refresh > t - DEADMAN_MARGIN_S + 1e-9:
                    raise ConfigError("safety.deadman_refresh_s", f"{refresh} s between the deadman's frames must leave {DEADMAN_MARGIN_S} s "
                                      f"before the actuator's own timeout ({key}: {t} s): at most {t - DEADMAN_MARGIN_S:.3f} s")
            elif dm > t - DEADMAN_MARGIN_S + 1e-9:
                raise ConfigError("safety.deadman_timeout_s", f"{dm} s must fire {DEADMAN_MARGIN_S} s before the actuator's own timeout "
                                  f"({key}: {t} s): the deadman brakes before the motor controller coasts (or set safety.deadman_refresh_s)")

    def _check_reverse(self, floor: float | None) -> None:
        """The safety layer's reverse limit against the actuator's and the controller's."""
        rev = self.safety.max_reverse_speed_mps
        act = self.actuator.actuator
        if rev > act.max_reverse_speed_mps + 1e-9:
            raise ConfigError("safety.max_reverse_speed_mps", f"{rev} m/s exceeds actuator.actuator.max_reverse_speed_mps "
                              f"{act.max_reverse_speed_mps} m/s: the actuator would clip reverse silently (set both)")
        if rev > 0.0 and floor is not None and rev < floor - 1e-9:
            raise ConfigError("safety.max_reverse_speed_mps", f"{rev} m/s is below the VESC's minimum speed {floor:.3f} m/s "
                              "(vesc.min_erpm / erpm_per_mps): its firmware brakes every reverse command that slow")
        v_min = self.control.mpc.vehicle.min_speed_mps
        if v_min < 0.0 and -v_min > rev + 1e-9:
            raise ConfigError("control.mpc.vehicle.min_speed_mps", f"{v_min} m/s plans reverse faster than safety.max_reverse_speed_mps "
                              f"{rev} m/s (0 = no reverse): the safety layer would cut the plans (set safety.max_reverse_speed_mps "
                              "and actuator.actuator.max_reverse_speed_mps to at least its magnitude)")


# The deadman's brake (or, with safety.deadman_refresh_s, its next frame) reaches the motor controller
# at least this long before the controller's own timeout: the thread's wake-up latency at load (a
# few ms on 2 busy cores, benchmarks/bench_deadman.py) and a lost frame fit in it.
DEADMAN_MARGIN_S = 0.05


def _servo_travel_rad(act) -> float | None:
    """The steering angle the VESC servo can reach on both sides (after the trim), or None."""
    if act.protocol != "vesc":
        return None
    v = act.vesc
    ends = sorted(((v.servo_min - v.servo_center) / v.servo_gain_per_rad, (v.servo_max - v.servo_center) / v.servo_gain_per_rad))
    # The servo sees +-max_steer (mirrored or not) plus the trim.
    return min(act.steer_trim_rad - ends[0], ends[1] - act.steer_trim_rad)


def load_config(path: str | Path | None) -> RobotConfig:
    """Load and validate ``path`` (``None``: all defaults)."""
    if path is None:
        return RobotConfig()
    return load_yaml(path, RobotConfig)


def config_from_dict(data: dict) -> RobotConfig:
    return from_mapping(RobotConfig, data)
