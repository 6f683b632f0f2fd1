"""The simulated robot in simulated time: plant, sensor fakes and the control core in lockstep.

Nothing here reads a clock. One loop advances simulated time in plant steps (``sim.plant_rate_hz``)
and, at each step, does what the real-time simulator's threads and sockets do, through the same
code below the transports:

* LiDAR: every revolution, the ranges ray-cast from the plant's pose become RPLIDAR S2 dense
  capsules (:func:`drivers.rplidar.protocol.encode_dense_capsules`), streamed capsule by capsule
  at the sample rate into the driver's decoder and revolution assembler; complete scans go to the
  core. Faults act on the bytes or on the ranges (:class:`Faults`).
* Pose: Vicon Object Stream packets (:func:`drivers.vicon.encode_object_stream`) at
  ``sim.vicon_rate_hz`` into the receiver's packet logic (:meth:`drivers.vicon.ViconReceiver.handle_datagram`).
* Actuation: the real actuator on python-can's virtual bus into :class:`drivers.can.FakeEcu`,
  polled with the simulated time, driving the plant (:class:`cfu.plant.Plant`).
* People (``sim.crowd``, or a :class:`cfu.crowd.Crowd` given): stepped at the plant rate, seen by
  the fake S2 (:func:`cfu.crowd.cast_discs` on the ray-cast ranges), avoiding the robot if they are
  reactive; every plant step checks them against the footprint (:class:`cfu.crowd.ContactMonitor`):
  a contact while the robot moves (> 0.1 m/s) ends the run (``outcome`` "contact"), one with the
  robot at rest is counted and the run goes on.
* Control: :class:`onboard.core.ControlCore` every period through :class:`onboard.runtime.CycleIO`,
  the wiring the real-time runtime uses. A plan's compute time is *modelled*
  (``compute_time_s``: a constant or a function of the budget K), so a run is deterministic for a
  seed and the overload policy can be tested at any CPU speed; its command reaches the actuator
  that much later. The deadman is polled in simulated time.

The result has the same fields as the real-time simulator's.
"""

from __future__ import annotations

import logging
import math
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from cfu.crowd import ContactMonitor, Crowd, RobotState, cast_discs, make_crowd
from cfu.maps import OccupancyGrid
from cfu.mission import Mission
from cfu.perception import LidarSpec, compose_pose, simulate_scan
from cfu.plant import ActuatorInput, Plant

from .config import RobotConfig
from .core import ControlCore, CycleInputs, CycleOutput
from .planner import PlanResult
from .runtime import CycleIO, LatencyStats, RunLog, RunResult, RunSummary
from .safety import Deadman

__all__ = ["Faults", "LockstepSim", "LockstepResult", "TRACKER"]

TRACKER = ("127.0.0.1", 51001)  # the simulated Vicon Tracker's address

log = logging.getLogger(__name__)


@dataclass
class Faults:
    """Faults a test can switch on at any simulated time (each a plain attribute).

    Attributes:
        lidar_blind: every beam reads "no return".
        lidar_frozen: the last revolution's ranges are sent again and again (with fresh stamps).
        lidar_stalled: no bytes at all (``sim.lidar.device`` has more: freeze_motor, set_byte_error_rate, ...).
        lidar_bytes: ``f(bytes) -> bytes`` applied to each chunk of the LiDAR stream (corruption).
        lidar_stuck_jitter_m: > 0: the revolution before the fault again and again, each time with
            Gaussian jitter of this standard deviation on every return (a stuck buffer that a
            repeated-ranges test does not see; a real S2 resolves 0.25 mm).
        lidar_constant_m: every beam reads this range (e.g. 7.9 m: plausible open space, no walls).
        lidar_dark_sector_deg: the beams within this sector centred straight ahead (sensor frame)
            read no return (180: the front half of the window).
        lidar_rotate_deg, lidar_shift_m: each revolution is cast from a sensor pose turned (CCW) /
            moved (forward) this much further than the last: the scene moves while the robot does
            not (the offset is dropped when both are 0 again).
        vicon_paused: no packets.
        vicon_offset_m: added to every position sent (a jump that stays).
        vicon_packet: ``f(frame, packet) -> list of (packet, source address)`` (extra or replaced
            packets, from the Tracker's address or another: spoofing).
        vicon_drift_mps: ``(vx, vy)`` m/s: the positions sent drift away at this velocity (the
            offset stays where it got to when it is set back to zero).
        vicon_walk_step_m: ``(dx, dy)`` m: each packet's position is this much farther than the
            last one's (a walk in steps under the per-frame jump limit; the offset stays).
        vicon_frozen: the position of the moment it was set is sent again and again (fresh frame
            numbers and stamps, fresh noise) while the robot moves.
        telemetry_paused: the fake VESC sends no STATUS frames.
        can_send_error: the actuator's bus refuses every frame.
        compute_time_s: overrides the modelled compute time of the next plans.
        hang_s: the loop hangs this long in the next plan (it does not tick meanwhile, and sends no
            held command either: the deadman's and the ECU timeout's case). A plan that is only
            slow, with the loop alive, is ``compute_time_s``.
        process_frozen_s: from now the whole process stops this long (the loop, the plan, the
            deadman thread: no frame at all; SIGSTOP, swapping, a frozen VM), then goes on where it
            was; ``math.inf``: killed for good (SIGKILL, a crash). The sensors, the ECU and the plant
            go on meanwhile (what the sensors sent is lost). Read once (set back to 0 when taken).
    """

    lidar_blind: bool = False
    lidar_frozen: bool = False
    lidar_stalled: bool = False
    lidar_bytes: Callable[[bytes], bytes] | None = None
    lidar_stuck_jitter_m: float = 0.0
    lidar_constant_m: float | None = None
    lidar_dark_sector_deg: float = 0.0
    lidar_rotate_deg: float = 0.0
    lidar_shift_m: float = 0.0
    vicon_paused: bool = False
    vicon_offset_m: tuple[float, float] = (0.0, 0.0)
    vicon_packet: Callable[[int, bytes], list[tuple[bytes, tuple]]] | None = None
    vicon_drift_mps: tuple[float, float] = (0.0, 0.0)
    vicon_walk_step_m: tuple[float, float] = (0.0, 0.0)
    vicon_frozen: bool = False
    telemetry_paused: bool = False
    can_send_error: bool = False
    compute_time_s: float | None = None
    hang_s: float = 0.0
    process_frozen_s: float = 0.0


#: A lockstep run's result (the one result type of both simulators).
LockstepResult = RunResult


class _ErrorBus:
    """A python-can bus wrapper whose ``send`` fails while ``faults.can_send_error`` is set."""

    def __init__(self, bus, faults: Faults):
        self._bus, self._faults = bus, faults

    def send(self, msg, timeout=None):
        import can

        if self._faults.can_send_error:
            raise can.CanOperationError("simulated send failure (bus-off)")
        return self._bus.send(msg, timeout=timeout)

    def __getattr__(self, name):
        return getattr(self._bus, name)


class _LidarStream:
    """The fake S2 (:class:`drivers.rplidar.FakeS2Device`, the device behind the pty fake) on the
    simulated clock, streaming DenseBoost capsules of ranges ray-cast from the plant, into the
    driver's own decoder and revolution checks (:func:`drivers.rplidar.driver.make_decoder`,
    ``RPLidarConfig.revolution_limits``)."""

    def __init__(self, config: RobotConfig, grid: OccupancyGrid, plant: Plant, faults: Faults, rng: np.random.Generator, clock,
                 crowd: Crowd | None = None):
        from drivers.rplidar.driver import make_decoder
        from drivers.rplidar.fake import FakeS2Device
        from drivers.rplidar.protocol import AnswerType, encode_express_scan_request
        from drivers.rplidar.scan import RevolutionAssembler

        sim = config.sim
        self.config, self.grid, self.plant, self.faults, self.rng = config, grid, plant, faults, rng
        self.crowd = crowd
        self.spec = LidarSpec(n_beams=sim.lidar_points_per_rev, max_range_m=sim.lidar_max_range_m, range_noise_std_m=sim.lidar_noise_m)
        self.mount = np.array([config.lidar.mount.x_m, config.lidar.mount.y_m, config.lidar.mount.yaw_rad])
        self._last: np.ndarray | None = None
        self._stuck: np.ndarray | None = None  # lidar_stuck_jitter_m's buffer
        self._phantom = np.zeros(3)  # lidar_rotate_deg / lidar_shift_m: the offset cast from (sensor frame)
        self.device = FakeS2Device(self._ranges, sim.lidar_points_per_rev, config.lidar.driver.motor_rpm / 60.0,
                                   max_distance_m=sim.lidar_max_range_m, clock=clock)
        mode = next(m for m in self.device.modes if m.answer_type == AnswerType.MEASUREMENT_DENSE_CAPSULED)
        self.device.receive(encode_express_scan_request(mode.mode_id))
        self.device.transmit()  # the response descriptor
        drv = config.lidar.driver
        self.decoder = make_decoder(drv, mode)
        self.assembler = RevolutionAssembler(drv.max_gap_s, limits=drv.revolution_limits(mode))
        self.sequence = 0

    def _ranges(self) -> np.ndarray:
        """One revolution's ranges (CCW angles 2 pi i / N) from the plant's pose, called by the device."""
        if self.faults.lidar_frozen and self._last is not None:
            return self._last
        f = self.faults
        if f.lidar_stuck_jitter_m > 0.0 and self._last is not None:
            if self._stuck is None:
                self._stuck = self._last
            jitter = self.rng.normal(0.0, f.lidar_stuck_jitter_m, self._stuck.shape)
            return np.where(np.isfinite(self._stuck), self._stuck + jitter, self._stuck).astype(self._stuck.dtype)
        self._stuck = None
        sensor = compose_pose(np.array(self.plant.pose()), self.mount)
        if f.lidar_rotate_deg or f.lidar_shift_m:
            self._phantom = compose_pose(self._phantom, np.array([f.lidar_shift_m, 0.0, math.radians(f.lidar_rotate_deg)]))
            sensor = compose_pose(sensor, self._phantom)
        else:
            self._phantom = np.zeros(3)
        ranges = simulate_scan(self.grid, sensor, self.spec, self.rng).ranges_m
        if self.crowd is not None and len(self.crowd.ids):
            angles = sensor[2] + self.spec.angles_rad
            ranges = cast_discs(sensor[:2], angles, self.crowd.positions, self.crowd.radii, ranges, self.spec.max_range_m)
        if self.faults.lidar_blind:
            ranges = np.full_like(ranges, np.inf)
        if f.lidar_constant_m is not None:
            ranges = np.full_like(ranges, f.lidar_constant_m)
        if f.lidar_dark_sector_deg > 0.0:  # beam i at CCW 2 pi i / N, 0 straight ahead
            off = np.abs((self.spec.angles_rad + np.pi) % (2 * np.pi) - np.pi)
            ranges = np.where(off <= 0.5 * math.radians(f.lidar_dark_sector_deg), np.inf, ranges).astype(ranges.dtype)
        self._last = ranges
        return ranges

    def advance(self, t_s: float) -> list:
        """What the sensor sent up to ``t_s``, decoded; returns the complete, plausible scans."""
        from drivers.rplidar.scan import scan_from_revolution

        data = self.device.transmit()
        if self.faults.lidar_stalled or not data:
            return []
        if self.faults.lidar_bytes is not None:
            data = self.faults.lidar_bytes(data)
        drv = self.config.lidar.driver
        scans = []
        for rev in self.assembler.push(self.decoder.feed(data, t_s)):
            scans.append(scan_from_revolution(rev, self.sequence, drv.max_range_m, drv.min_range_m))
            self.sequence += 1
        return scans


class _ViconStream:
    """Object Stream packets from the plant's pose into the receiver's packet logic."""

    def __init__(self, config: RobotConfig, plant: Plant, faults: Faults, rng: np.random.Generator, clock):
        from drivers.vicon import ViconReceiver

        self.config, self.plant, self.faults, self.rng = config, plant, faults, rng
        self.receiver = ViconReceiver(replace(config.pose.vicon, host="127.0.0.1", port=0), clock=clock)
        self.source = TRACKER  # where the simulated Tracker sends from
        self.period_s = 1.0 / config.sim.vicon_rate_hz
        self.next_s = 0.0
        self.frame = 0
        self.moved_m = [0.0, 0.0]  # the drift's and the walk's offset so far (Faults.vicon_drift_mps, vicon_walk_step_m)
        self.frozen_at: tuple[float, float, float] | None = None  # Faults.vicon_frozen

    def advance(self, t_s: float) -> list:
        from drivers.vicon import ViconObject, encode_object_stream

        poses = []
        while self.next_s <= t_s:
            stamp = self.next_s
            self.next_s += self.period_s
            if self.faults.vicon_paused:
                continue
            self.frame += 1
            x, y, th = self.plant.pose()
            f = self.faults
            if f.vicon_frozen:
                self.frozen_at = self.frozen_at or (x, y, th)
                x, y, th = self.frozen_at
            else:
                self.frozen_at = None
            self.moved_m[0] += f.vicon_drift_mps[0] * self.period_s + f.vicon_walk_step_m[0]
            self.moved_m[1] += f.vicon_drift_mps[1] * self.period_s + f.vicon_walk_step_m[1]
            n = self.config.sim.vicon_noise_m
            ox, oy = f.vicon_offset_m[0] + self.moved_m[0], f.vicon_offset_m[1] + self.moved_m[1]
            obj = ViconObject(self.config.pose.vicon.object_name, (1000.0 * (x + ox + self.rng.normal(0, n)), 1000.0 * (y + oy + self.rng.normal(0, n)), 0.0),
                              (0.0, 0.0, th + self.rng.normal(0, n)))
            packet = encode_object_stream(self.frame, [obj])
            packets = self.faults.vicon_packet(self.frame, packet) if self.faults.vicon_packet else [(packet, self.source)]
            for p, source in packets:
                pose = self.receiver.handle_datagram(p, stamp, source)
                if pose is not None:
                    poses.append(pose)
        return poses


class _InFlight(NamedTuple):
    """The cycle in flight: its command goes out at ``done_s``. Either its output is known (a
    brake from :meth:`ControlCore.begin`), or a plan is computing and is judged by
    :meth:`ControlCore.finish` at ``done_s``, as the runtime does."""

    done_s: float
    out: CycleOutput | None = None
    inputs: CycleInputs | None = None
    result: PlanResult | BaseException | None = None

    @property
    def planning(self) -> bool:
        return self.out is None


class LockstepSim:
    """The runtime in simulated time (see the module docstring).

    Args:
        config: the robot configuration (``sim`` section: world, start, plant, sensors).
        controller: from :func:`onboard.planner.build_controller`.
        mission: where to go (default: ``sim.goal_xy_m`` / ``sim.route_xy_m``).
        compute_time_s: modelled compute time of a plan: seconds, or ``f(budget) -> seconds``.
        run_log: optional run log (replayable like a real run's).
        hooks: ``f(sim, t_s)`` called every plant step (fault injection at given times).
    """

    def __init__(self, config: RobotConfig, controller, grid: OccupancyGrid, mission: Mission | None, compute_time_s: float | Callable[[int], float] = 0.02,
                 run_log: RunLog | None = None, hooks: Callable[[LockstepSim, float], None] | None = None, record: bool = True,
                 replanner: Callable | None = None, crowd: Crowd | None = None):
        import can

        from drivers.can import FakeEcu, make_actuator

        sim = config.sim
        self.config = config
        self.grid = grid
        self.faults = Faults()
        self.t = 0.0
        self.rng = np.random.default_rng(config.control.seed)
        mpc = config.control.mpc
        self.plant = Plant(grid, sim.start_pose, config.plant_vehicle, mpc.cost.footprint.points(), sim.plant)
        channel = f"cfu-lockstep-{uuid.uuid4().hex[:8]}"
        self._ecu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._act_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        act_cfg = config.actuator.actuator
        act_cfg = replace(act_cfg, vesc=replace(act_cfg.vesc, timeout_s=sim.ecu_timeout_s))
        self.ecu = FakeEcu(self._ecu_bus, act_cfg, timeout_s=sim.ecu_timeout_s, clock=lambda: self.t)
        # _ErrorBus is duck-typed: the bus's send(), failing on demand (python-can's own fakes do the same).
        self.actuator = make_actuator(act_cfg, _ErrorBus(self._act_bus, self.faults), clock=lambda: self.t)  # type: ignore[arg-type]
        self.core = ControlCore(config, controller, mission)
        self.run_log = run_log
        if run_log is not None:
            run_log.clock_s = lambda: self.t  # the log time of its records without one (config, summary, ...)
        self.crowd = crowd if crowd is not None else (make_crowd(sim.crowd, grid) if sim.crowd.active else None)
        self.contacts = ContactMonitor(mpc.cost.footprint) if self.crowd is not None else None
        self.stopped_s = 0.0  # simulated time at |v| <= 0.1 m/s
        self.crowd_frames: list = []
        self.lidar = _LidarStream(config, grid, self.plant, self.faults, self.rng, lambda: self.t, self.crowd)
        self.vicon = _ViconStream(config, self.plant, self.faults, self.rng, lambda: self.t)
        self.io = CycleIO(config, self.core, self.actuator, run_log, pose_source=self.vicon.receiver)
        self.deadman = Deadman.for_config(config.safety, self._deadman_brake, self.actuator.resend, clock=lambda: self.t)
        self._deadman_tripped = False
        self._loop_hung = False  # the plan in flight hangs the whole loop (Faults.hang_s)
        self._frozen_until = -math.inf  # the whole process is frozen (or killed) until then (Faults.process_frozen_s)
        self.compute_time_s = compute_time_s
        self.hooks = hooks
        self.records: list[dict] | None = [] if record else None
        self.stats = LatencyStats()
        self.summary = RunSummary("time limit")
        self._pending: _InFlight | None = None
        self.replanner = replanner  # (pose, obstacle points, goal) -> route; re-plans take no simulated time

    def _deadman_brake(self) -> None:
        self._deadman_tripped = True
        self.actuator.brake()

    def _compute_time(self, inputs: CycleInputs) -> float:
        if self.faults.hang_s:
            hang, self.faults.hang_s = self.faults.hang_s, 0.0
            self._loop_hung = True
            return hang
        if self.faults.compute_time_s is not None:
            return self.faults.compute_time_s
        c = self.compute_time_s
        return float(c(inputs.budget) if callable(c) else c)

    def _tick(self, now: float) -> float:
        """One control cycle at ``now``; returns when its command reaches the actuator."""
        if self._deadman_tripped:
            self._deadman_tripped = False
            self.core.on_fault("deadman")
        self.io.before(now)
        inputs = self.core.begin(now)
        if isinstance(inputs, CycleOutput):
            self._pending = _InFlight(now, out=inputs)
            return now
        result: PlanResult | Exception
        try:
            result = self.core.compute(inputs)
        except Exception as exc:  # noqa: BLE001 - as the real runtime: a failing cycle brakes
            result = exc
        done = now + self._compute_time(inputs)
        self._pending = _InFlight(done, inputs=inputs, result=result)
        return done

    def _hold(self, now: float) -> None:
        """A tick while the plan in flight still computes (``control.overload.hold_late_plans``)."""
        assert self._pending is not None  # a plan in flight
        out = self.io.held(now, self._pending.inputs)
        self.deadman.feed_at(now)
        if self.records is not None:
            self.records.append(out.record)

    def _deliver(self) -> None:
        assert self._pending is not None  # a cycle in flight
        done, out, inputs, result = self._pending
        self._pending = None
        self._loop_hung = False
        if out is None:
            assert inputs is not None and result is not None  # a plan's
            out = self.core.finish(inputs, result, done)
        self.io.apply(out)
        self.deadman.feed_at(done)
        self.stats.add(done - out.record["t"], out.record.get("compute_ms", 0.0) / 1000.0 if "compute_ms" in out.record else None)
        self.summary.cycles += 1
        if done - out.record["t"] > self.config.period_s:
            self.summary.deadline_misses += 1
        if self.records is not None:
            self.records.append(out.record)
        req = self.core.take_replan()
        if req is not None and self.replanner is not None and self.core.mission is not None:
            try:
                self.core.replace_route(self.replanner(req[0], req[1], self.core.mission.goal))
            except ValueError as exc:
                self.core.replan_failed(str(exc))
        if out.arrived and self.config.safety.brake_on_arrival:
            self.summary.outcome = "arrived"

    def run(self, time_limit_s: float | None = None, stop_on_arrival: bool = True) -> RunResult:
        sim = self.config.sim
        period = self.config.period_s
        dt = 1.0 / sim.plant_rate_hz
        limit = time_limit_s or sim.time_limit_s
        status_every = max(1, int(round(0.02 / dt)))  # the VESC's STATUS at 50 Hz
        next_tick = 0.0
        busy_until = 0.0
        hold = self.config.control.overload.hold_late_plans
        hold_due = math.inf
        step = 0
        if self.run_log:
            self.run_log.header(self.config, self.core.mission)
        self.actuator.brake()
        self.deadman.feed_at(0.0)
        warm = self.core.warm_up_inputs(0.0)
        self.core.compute(warm)
        self.core.calibrate(self._compute_time(warm))
        if self.run_log:
            self.run_log.write("warmup", plans=1, budget=self.core.governor.budget)
        while self.t < limit:
            step += 1
            self.t = step * dt
            if self.hooks is not None:
                self.hooks(self, self.t)
            if self.faults.process_frozen_s:
                self._frozen_until, self.faults.process_frozen_s = self.t + self.faults.process_frozen_s, 0.0
            if self.t < self._frozen_until:
                self._world_step(step, dt, status_every, frozen=True)
                if self.plant.collided:
                    self.summary.outcome = "collision"
                    break
                continue
            if self._pending is not None and self._pending.done_s < self._frozen_until:
                self._pending = self._pending._replace(done_s=self.t)  # the plan's thread resumes with the process
            if self.crowd is not None:
                self.crowd.step(self.t, dt, RobotState(self.plant.pose(), self.plant.v, self.config.control.mpc.cost.footprint))
            for scan in self.lidar.advance(self.t):
                self.core.on_scan(scan)
                if self.run_log:
                    self.run_log.scan(scan)
            for p in self.vicon.advance(self.t):
                if self.core.on_pose(p.stamp_s, p.x_m, p.y_m, p.yaw_rad) and self.run_log:
                    self.run_log.write("pose", stamp_s=p.stamp_s, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, frame=p.frame_number)
            if self._pending is not None and self._pending.done_s <= self.t:
                self._deliver()
                if self.summary.outcome == "arrived" and stop_on_arrival:
                    break
            if self._pending is not None and self._pending.planning and hold and not self._loop_hung and self.t + 1e-9 >= hold_due:
                # As the runtime: a held command each period after the plan's tick; the ticks'
                # own schedule does not move (the next plan starts when this one is done).
                self._hold(self.t)
                hold_due += period
            if self._pending is None and self.t + 1e-9 >= next_tick and self.t >= busy_until:
                if self.t - next_tick >= period:  # late ticks are skipped, never queued
                    skipped = int((self.t - next_tick) // period)
                    self.summary.skipped_ticks += skipped
                    next_tick += skipped * period
                busy_until = self._tick(self.t)
                hold_due = self.t + period
                next_tick += period
                if self._pending is not None and self._pending.done_s <= self.t:
                    self._deliver()
                    if self.summary.outcome == "arrived" and stop_on_arrival:
                        break
            self.deadman.poll(self.t)
            self._world_step(step, dt, status_every)
            if self.plant.collided:
                self.summary.outcome = "collision"
                break
            if abs(self.plant.v) <= 0.1:
                self.stopped_s += dt
            if self.contacts is not None and self._people(step):
                self.summary.outcome = "contact"
                break
        return self._result()

    def _world_step(self, step: int, dt: float, status_every: int, frozen: bool = False) -> None:
        """The ECU and the plant for one step (and, while the process is frozen, the sensors, whose
        output nobody reads)."""
        if frozen:
            if self.crowd is not None:
                self.crowd.step(self.t, dt, RobotState(self.plant.pose(), self.plant.v, self.config.control.mpc.cost.footprint))
            self.lidar.advance(self.t)
            self.vicon.advance(self.t)
        ecu = self.ecu.poll(self.t)
        self.plant.step(dt, ActuatorInput(ecu.steer_rad, ecu.speed_mps, ecu.accel_mps2, ecu.braking, ecu.throttle_released))
        if step % status_every == 0 and not self.faults.telemetry_paused:
            self.ecu.send_status(self.plant.v)

    def _people(self, step: int) -> bool:
        """Contacts at this plant step; True when one happened with the robot moving (the run ends)."""
        pose = self.plant.pose()
        v = self.plant.v
        assert self.contacts is not None and self.crowd is not None  # called with a crowd only
        onsets = self.contacts.update(self.t, pose, (v * math.cos(pose[2]), v * math.sin(pose[2])), self.crowd)
        if self.records is not None and step % max(1, int(round(0.1 * self.config.sim.plant_rate_hz))) == 0:
            c = self.crowd
            self.crowd_frames.append((self.t, c.ids.copy(), c.positions.copy(), c.radii.copy()))
        for contact in onsets:
            log.info("contact at %.2f s with person %d: robot %.2f m/s (%s closed the gap)", contact.t_s, contact.person_id,
                     contact.robot_speed_mps, contact.closer)
        return any(c.robot_moving for c in onsets)

    def _result(self) -> LockstepResult:
        s = self.summary
        self.stats.fill(s)
        core = self.core.summary()
        s.duration_s = self.t
        s.path_length_m = self.core.path_length_m
        s.faults, s.budget = core["faults"], core["governor"]
        s.plans, s.late_plans, s.failed_cycles, s.held_ticks = core["plans"], core["late_plans"], core["failed_cycles"], core["held_ticks"]
        s.replans = core["replans"]
        s.deadman_trips = self.deadman.trips
        s.brakes = self.io.brakes
        s.drivers = {"lidar": {"revolutions": self.lidar.assembler.revolutions, "rejected": dict(self.lidar.assembler.rejected),
                               "checksum_errors": getattr(self.lidar.decoder, "checksum_errors", 0)},
                     "vicon": {k: v for k, v in vars(self.vicon.receiver.stats).items() if isinstance(v, (int, float))}}
        if self.run_log:
            self.run_log.write("summary", **s.to_dict())
            self.run_log.close()
        x, y, _ = self.plant.pose()
        m = self.core.mission
        dist = math.hypot(m.goal[0] - x, m.goal[1] - y) if m is not None else math.nan
        success = not self.plant.collided and s.outcome == "arrived" and dist <= self.config.control.goal_tolerance_m + 0.05
        traj = np.array(self.plant.trajectory) if self.plant.trajectory else None
        people = None
        if self.contacts is not None:
            people = {**self.contacts.to_dict(), "stopped_s": round(self.stopped_s, 3)}
            success = success and s.outcome != "contact"
        return RunResult(success, self.plant.collided, dist, self.t, self.plant.distance_m, s, people=people, records=self.records or [],
                         trajectory=traj, crowd_frames=self.crowd_frames)

    def close(self) -> None:
        self.actuator.close()
        for bus in (self._ecu_bus, self._act_bus):
            bus.shutdown()
