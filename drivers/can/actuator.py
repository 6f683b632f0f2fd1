"""Actuators over python-can: (steering angle, speed or acceleration) -> CAN frames, with limits.

:class:`Actuator` is the one interface the runtime uses; :func:`make_actuator` picks the protocol from
``ActuatorConfig.protocol``: ``"vesc"`` (:class:`VescActuator`) or ``"generic"``
(:class:`GenericFrameActuator`). The runtime calls :meth:`Actuator.command` every control period and
each call sends one frame set *now*; nothing is sent periodically behind its back (``send_periodic``
on socketcan lives in the kernel and keeps sending the last command if the program hangs, which
defeats the actuator's own timeout).

Steering: ``steer_rad`` (REP-103: positive = left) is clipped to ``max_steer_rad``, mirrored if
``invert_steering`` and offset by ``steer_trim_rad``, then converted to actuator units. Speed is
clipped to ``[-max_reverse_speed_mps, max_speed_mps]``, acceleration to
``[-max_decel_mps2, max_accel_mps2]``. A non-finite command is refused with a brake (and counted).

Faults: sending never raises into the caller (the safety path brakes from several threads). A failed
send (python-can raises ``can.CanError``, the OS ``OSError``; a bus in bus-off keeps failing) is
counted in :class:`ActuatorStats` with the consecutive-failure count and the times of the last success
and failure, and :meth:`Actuator.health` turns that into an :class:`ActuatorHealth`: "send errors",
"bus-off" (``bus_off_after_failures`` consecutive failures, or failing for ``bus_off_after_s``), or for
a VESC "stale STATUS" (telemetry expected, older than ``vesc.status_max_age_s``). Building and sending
a frame set happens under one lock, so the alive counter of the generic frame advances by exactly one
per frame on the bus, whichever thread sends. Times come from the injectable ``clock`` (seconds).
"""

from __future__ import annotations

import abc
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Optional

import can

from .._util import RateLimitedLogger
from .generic import GenericFrameCodec, GenericFrameConfig, make_generic_codec
from .vesc import (
    VescCommand,
    VescFrameError,
    decode_status,
    encode_servo_pos,
    encode_set_current,
    encode_set_current_brake,
    encode_set_rpm,
    split_arbitration_id,
)

__all__ = [
    "VescConfig",
    "ActuatorConfig",
    "Actuator",
    "ActuatorStats",
    "ActuatorHealth",
    "VescTelemetry",
    "VescActuator",
    "GenericFrameActuator",
    "make_actuator",
    "steer_to_servo",
    "servo_to_steer",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VescConfig:
    """VESC motor controller + servo output.

    Attributes:
        controller_id: the VESC's CAN id (255 = broadcast).
        sender_id: our id, sent in PROCESS_SHORT_BUFFER.
        throttle_mode: "rpm" (SET_RPM from ``speed_mps``; a negative speed is a negative ERPM,
            reverse) or "current" (SET_CURRENT from ``accel_mps2``, along the direction of
            ``speed_mps`` when given: negative current drives backwards, see
            :class:`VescActuator`).
        erpm_per_mps: electrical rpm per m/s (pole pairs x gear ratio x 60 / wheel circumference).
        max_erpm: absolute ERPM cap (both directions).
        stop_below_mps: |speed| below this (either sign) sends SET_CURRENT_BRAKE instead of SET_RPM
            (in current mode: a target speed this slow is a stop, braked).
        current_per_mps2: motor current per m/s^2 (current mode; also the fake ECU's inverse).
        max_current_a: SET_CURRENT cap.
        brake_current_a: SET_CURRENT_BRAKE used by ``brake()`` and the cap of deceleration braking.
        servo_center / servo_gain_per_rad / servo_min / servo_max: servo position (0..1) =
            center + gain * steer_rad, clipped.
        timeout_s: the VESC's own command timeout (firmware default 1.0 s; set 0.2-0.3 s in the VESC
            configuration). The fake ECU emulates it.
        timeout_brake_current_a: the VESC's "timeout brake current", applied when ``timeout_s`` passes
            without a command (firmware default 0 A: the motor is released and the robot coasts). Mirror
            the VESC setting here; the fake ECU emulates it.
        min_erpm: the VESC's speed-controller "minimum ERPM" (``s_pid_min_erpm``, firmware default 900):
            a SET_RPM with |ERPM| below it (either direction) is not driven but braked. Mirror the
            VESC setting here; see
            :attr:`min_speed_mps`. The fake ECU emulates it.
        status_max_age_s: STATUS frames are expected (the VESC's CAN status rate is set) and older than
            this make :meth:`Actuator.health` report "stale STATUS"; 0 = not expected.
    """

    controller_id: int = field(default=1, metadata={"range": (0, 255)})
    sender_id: int = field(default=0x42, metadata={"range": (0, 255)})
    throttle_mode: Literal["rpm", "current"] = "rpm"
    erpm_per_mps: float = field(default=4000.0, metadata={"range": (1e-3, None)})
    max_erpm: float = field(default=40000.0, metadata={"range": (0.0, None)})
    stop_below_mps: float = field(default=0.02, metadata={"range": (0.0, None)})
    current_per_mps2: float = field(default=5.0, metadata={"range": (1e-3, None)})
    max_current_a: float = field(default=20.0, metadata={"range": (0.0, 500.0)})
    brake_current_a: float = field(default=10.0, metadata={"range": (0.0, 500.0)})
    servo_center: float = field(default=0.5, metadata={"range": (0.0, 1.0)})
    servo_gain_per_rad: float = field(default=1.0, metadata={"range": (None, None)})  # sign = linkage
    servo_min: float = field(default=0.0, metadata={"range": (0.0, 1.0)})
    servo_max: float = field(default=1.0, metadata={"range": (0.0, 1.0)})
    timeout_s: float = field(default=1.0, metadata={"range": (0.001, 60.0)})
    timeout_brake_current_a: float = field(default=0.0, metadata={"range": (0.0, 500.0)})
    min_erpm: float = field(default=900.0, metadata={"range": (0.0, None)})
    status_max_age_s: float = field(default=0.0, metadata={"range": (0.0, 60.0)})

    def __post_init__(self) -> None:
        if self.servo_min > self.servo_max:
            raise ValueError("vesc.servo_min must be <= vesc.servo_max")
        if self.servo_gain_per_rad == 0:
            raise ValueError("vesc.servo_gain_per_rad must not be 0")

    @property
    def min_speed_mps(self) -> float:
        """Slowest speed the VESC drives in rpm mode, ``min_erpm / erpm_per_mps`` (0.225 m/s with the
        defaults), in either direction: a commanded |speed| in ``(0, min_speed_mps)`` brakes on the
        VESC. A speed floor below this should command a brake or zero instead."""
        return self.min_erpm / self.erpm_per_mps


@dataclass(frozen=True)
class ActuatorConfig:
    """Actuator limits and protocol.

    Attributes:
        protocol: "vesc" or "generic".
        max_steer_rad: |steering| limit (rad, at the wheels).
        steer_trim_rad: added after the limit (mechanical centre offset).
        invert_steering: mirror the steering sign (linkage).
        max_speed_mps / max_reverse_speed_mps: speed limits, forward and backward (both >= 0; a
            command is clipped to ``[-max_reverse_speed_mps, max_speed_mps]``; reverse 0 = never
            reverse: a negative speed becomes 0, a brake).
        max_accel_mps2 / max_decel_mps2: acceleration limits.
        read_telemetry: ``command()`` drains the bus for status frames; set False when another reader
            (a ``can.Notifier``) owns the bus and register ``actuator.handle_message`` with it.
        send_timeout_s: ``bus.send`` timeout.
        bus_off_after_failures / bus_off_after_s: :meth:`Actuator.health` reports "bus-off" after this
            many consecutive failed frames, or when sends have failed for this long without a success.
    """

    protocol: Literal["vesc", "generic"] = "vesc"
    max_steer_rad: float = field(default=0.4, metadata={"range": (0.0, 1.6)})
    steer_trim_rad: float = field(default=0.0, metadata={"range": (-0.5, 0.5)})
    invert_steering: bool = False
    max_speed_mps: float = field(default=2.0, metadata={"range": (0.0, 50.0)})
    max_reverse_speed_mps: float = field(default=0.0, metadata={"range": (0.0, 50.0)})
    max_accel_mps2: float = field(default=3.0, metadata={"range": (0.0, 50.0)})
    max_decel_mps2: float = field(default=5.0, metadata={"range": (0.0, 50.0)})
    read_telemetry: bool = True
    send_timeout_s: float = field(default=0.01, metadata={"range": (0.0, 1.0)})
    bus_off_after_failures: int = field(default=10, metadata={"range": (1, 1_000_000)})
    bus_off_after_s: float = field(default=0.5, metadata={"range": (0.0, 60.0)})
    vesc: VescConfig = field(default_factory=VescConfig)
    generic: GenericFrameConfig = field(default_factory=GenericFrameConfig)


@dataclass
class ActuatorStats:
    """Counters since the actuator was created; times are the actuator's clock (s)."""

    commands: int = 0
    brakes: int = 0
    frames_sent: int = 0
    send_errors: int = 0  # frames that failed to send, in total
    consecutive_send_failures: int = 0  # failed frames since the last frame set that went out whole
    last_send_ok_s: Optional[float] = None
    last_send_error_s: Optional[float] = None
    last_send_error: str = ""
    failing_since_s: Optional[float] = None  # first failure after the last success
    bus_off_events: int = 0  # times the failures reached the bus-off threshold
    rejected_commands: int = 0  # non-finite input, answered with a brake
    resends: int = 0  # frame sets sent again by :meth:`Actuator.resend` (the deadman thread's refresh)
    low_erpm_commands: int = 0  # VESC SET_RPM below vesc.min_erpm: the VESC brakes instead
    telemetry_frames: int = 0
    bad_telemetry_frames: int = 0


@dataclass(frozen=True)
class ActuatorHealth:
    """What :meth:`Actuator.health` says at ``now_s``.

    Attributes:
        ok: frames go out (and, when expected, STATUS is fresh).
        reason: "ok", "bus-off", "send errors" or "stale STATUS" (the first that applies, in that order).
        consecutive_send_failures, last_send_ok_s, last_send_error_s, last_error: from the stats.
        telemetry_age_s: age of the last STATUS (None: none yet, or the protocol has none).
    """

    ok: bool
    reason: str
    consecutive_send_failures: int = 0
    last_send_ok_s: Optional[float] = None
    last_send_error_s: Optional[float] = None
    last_error: str = ""
    telemetry_age_s: Optional[float] = None


@dataclass(frozen=True)
class VescTelemetry:
    """Decoded VESC STATUS. ``speed_mps = erpm / erpm_per_mps``; ``stamp_s`` = monotonic arrival."""

    controller_id: int
    erpm: int
    current_a: float
    duty: float
    speed_mps: float
    stamp_s: float


def steer_to_servo(steer_rad: float, cfg: ActuatorConfig) -> float:
    """Steering angle -> VESC servo position 0..1 (limits, inversion, trim, servo clip)."""
    s = _effective_steer(steer_rad, cfg)
    v = cfg.vesc
    return min(max(v.servo_center + v.servo_gain_per_rad * s, v.servo_min), v.servo_max)


def servo_to_steer(pos: float, cfg: ActuatorConfig) -> float:
    """Inverse of :func:`steer_to_servo` (within the limits)."""
    v = cfg.vesc
    s = (pos - v.servo_center) / v.servo_gain_per_rad - cfg.steer_trim_rad
    return -s if cfg.invert_steering else s


def _effective_steer(steer_rad: float, cfg: ActuatorConfig) -> float:
    s = min(max(steer_rad, -cfg.max_steer_rad), cfg.max_steer_rad)
    if cfg.invert_steering:
        s = -s
    return s + cfg.steer_trim_rad


class Actuator(abc.ABC):
    """Steering + throttle over a python-can bus (the bus is owned by the caller).

    ``command``, ``brake`` and ``close`` may be called from several threads; ``clock`` (seconds,
    default ``time.monotonic``) stamps sends and telemetry.
    """

    def __init__(self, config: ActuatorConfig, bus: can.BusABC, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.bus = bus
        self.clock = clock
        self.stats = ActuatorStats()
        self.last_frames: tuple[can.Message, ...] = ()
        self._last_steer_rad = 0.0
        self._last_set: Optional[list[can.Message]] = None  # what resend() sends again (None: nothing sent yet)
        self._closed = False
        self._created_s = clock()
        self._lock = threading.Lock()  # frame building (alive counter) + sending + stats
        self._rlog = RateLimitedLogger(log)

    @property
    def telemetry(self) -> Optional[VescTelemetry]:
        """Latest decoded status from the actuator (None if it sends none or nothing arrived)."""
        return None

    def command(self, steer_rad: float, speed_mps: Optional[float] = None,
                accel_mps2: Optional[float] = None) -> None:
        """Convert with limits and send one frame set now.

        ``speed_mps`` is required by speed-controlled protocols (VESC "rpm", generic "speed"),
        ``accel_mps2`` by acceleration-controlled ones (VESC "current", generic "accel"); the other
        argument is ignored. Raises ValueError if the needed one is missing, RuntimeError after close().
        """
        if self._closed:
            raise RuntimeError("actuator is closed")
        if self.config.read_telemetry:
            self.poll()
        try:
            steer = float(steer_rad)
            speed = None if speed_mps is None else float(speed_mps)
            accel = None if accel_mps2 is None else float(accel_mps2)
            finite = all(math.isfinite(v) for v in (steer, speed, accel) if v is not None)
        except (TypeError, ValueError):
            finite = False
        if not finite:
            self._rlog.log(logging.ERROR, "nonfinite", "non-finite actuator command %r: braking",
                           (steer_rad, speed_mps, accel_mps2))
            with self._lock:
                self.stats.rejected_commands += 1
                self._brake_locked()
            return
        steer = min(max(steer, -self.config.max_steer_rad), self.config.max_steer_rad)
        with self._lock:
            frames = self._command_frames(steer, speed, accel)
            self._last_steer_rad = steer
            self.stats.commands += 1
            self._last_set = frames
            self._send(frames)

    def brake(self) -> None:
        """Zero throttle / brake, steering held at the last commanded value. Never raises."""
        if self._closed:
            return
        if self.config.read_telemetry:
            self.poll()
        with self._lock:
            self._brake_locked()

    def resend(self) -> None:
        """Send the last frame set (a command or a brake) again, now; nothing before the first and
        after :meth:`close`. Never raises.

        The deadman thread calls this every ``safety.deadman_refresh_s`` while the control loop is
        alive, so the motor controller hears a frame that often and its own timeout can be short;
        it stops when the loop falls silent (the deadman brakes instead). A generic frame is built
        again, so its alive counter advances by one, as for every frame on the bus."""
        if self._closed:
            return
        with self._lock:
            if self._closed or self._last_set is None:
                return
            frames = self._repeat_frames(self._last_set)
            self._last_set = frames
            self.stats.resends += 1
            self._send(frames)

    def close(self) -> None:
        """Brake once and stop using the bus (the bus itself is not shut down). Idempotent."""
        with self._lock:
            if self._closed:
                return
            try:
                self._brake_locked()
            finally:
                self._closed = True

    def health(self, now_s: Optional[float] = None) -> ActuatorHealth:
        """Whether commands reach the bus (and telemetry is fresh) at ``now_s`` (default: the clock)."""
        now = self.clock() if now_s is None else float(now_s)
        st = self.stats
        age = self._telemetry_age_s(now)
        reason = "ok"
        if st.consecutive_send_failures:
            reason = "bus-off" if self._bus_off(now) else "send errors"
        elif self._telemetry_stale(now, age):
            reason = "stale STATUS"
        return ActuatorHealth(reason == "ok", reason, st.consecutive_send_failures, st.last_send_ok_s,
                              st.last_send_error_s, st.last_send_error, age)

    def _telemetry_age_s(self, now_s: float) -> Optional[float]:
        t = self.telemetry
        return None if t is None else now_s - t.stamp_s

    def _telemetry_stale(self, now_s: float, age_s: Optional[float]) -> bool:
        """Whether expected telemetry is too old (none expected by default)."""
        return False

    def poll(self) -> None:
        """Drain pending received frames into :attr:`telemetry` (non-blocking, bounded)."""
        for _ in range(256):
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as exc:
                self._rlog.log(logging.WARNING, "recv", "CAN receive failed: %s", exc)
                return
            if msg is None:
                return
            self.handle_message(msg)

    def handle_message(self, msg: can.Message) -> None:  # noqa: B027 (a no-op default: optional, not abstract)
        """Process one received frame (usable as a ``can.Notifier`` listener callable)."""

    def __call__(self, msg: can.Message) -> None:
        self.handle_message(msg)

    # helpers (called with self._lock held)

    def _brake_locked(self) -> None:
        self.stats.brakes += 1
        frames = self._brake_frame_set(self._last_steer_rad)
        self._last_set = frames
        self._send(frames)

    def _repeat_frames(self, frames: list[can.Message]) -> list[can.Message]:
        """The frame set to send again for ``frames`` (the same frames: a VESC command is a state)."""
        return frames

    def _send(self, frames: list[can.Message]) -> None:
        """Send a frame set; it counts as sent only if every frame went out."""
        sent = []
        errors: list[Exception] = []
        for msg in frames:
            try:
                self.bus.send(msg, timeout=self.config.send_timeout_s)
            except Exception as exc:  # CanError, OSError, or a broken bus: never into the safety path
                errors.append(exc)
            else:
                sent.append(msg)
        self.stats.frames_sent += len(sent)
        self.last_frames = tuple(sent)
        if errors:
            self._send_failed(len(errors), errors[-1])
        else:
            self._send_ok()

    def _send_ok(self) -> None:
        st = self.stats
        now = self.clock()
        if st.consecutive_send_failures:
            log.warning("CAN sends work again after %d failed frames in %.3f s", st.consecutive_send_failures,
                        now - (st.failing_since_s if st.failing_since_s is not None else now))
        st.consecutive_send_failures = 0
        st.failing_since_s = None
        st.last_send_ok_s = now

    def _send_failed(self, frames: int, exc: Exception) -> None:
        st = self.stats
        now = self.clock()
        was_bus_off = self._bus_off(now)
        st.send_errors += frames
        st.consecutive_send_failures += frames
        if st.failing_since_s is None:
            st.failing_since_s = now
        st.last_send_error_s = now
        st.last_send_error = f"{type(exc).__name__}: {exc}"
        if self._bus_off(now) and not was_bus_off:
            st.bus_off_events += 1
            log.error("CAN bus-off: %d consecutive frames failed (last: %s)", st.consecutive_send_failures,
                      st.last_send_error)
        else:
            self._rlog.log(logging.ERROR, "send", "CAN send failed: %s", st.last_send_error)

    def _bus_off(self, now_s: float) -> bool:
        st = self.stats
        if not st.consecutive_send_failures or st.failing_since_s is None:
            return False
        return (st.consecutive_send_failures >= self.config.bus_off_after_failures
                or now_s - st.failing_since_s >= self.config.bus_off_after_s)

    def _speed(self, speed_mps: float) -> float:
        return min(max(speed_mps, -self.config.max_reverse_speed_mps), self.config.max_speed_mps)

    def _accel(self, accel_mps2: float) -> float:
        return min(max(accel_mps2, -self.config.max_decel_mps2), self.config.max_accel_mps2)

    @abc.abstractmethod
    def _command_frames(self, steer_rad: float, speed_mps: Optional[float],
                        accel_mps2: Optional[float]) -> list[can.Message]: ...

    @abc.abstractmethod
    def _brake_frame_set(self, steer_rad: float) -> list[can.Message]: ...


class VescActuator(Actuator):
    """VESC: SET_RPM (rpm mode) or SET_CURRENT / SET_CURRENT_BRAKE (current mode) + servo frame.

    Each command sends two frames: throttle, then PROCESS_SHORT_BUFFER + COMM_SET_SERVO_POS.
    STATUS frames from ``controller_id`` update :attr:`telemetry` (ERPM is signed: the speed is
    negative when the motor turns backwards).

    Reverse. rpm mode: the clipped speed becomes a signed ERPM (``-0.5 m/s`` -> ``-2000`` ERPM at
    4000 ERPM per m/s); |speed| below ``stop_below_mps`` is a brake and |ERPM| below ``min_erpm``
    is braked by the firmware, whichever the sign. current mode: the acceleration acts along the
    direction of travel that the target ``speed_mps`` gives (forward when it is None or positive):
    an acceleration along it (at most ``max_accel_mps2``) is a drive current in that direction
    (SET_CURRENT, negative when backwards), one against it (at most ``max_decel_mps2``) a brake
    current (SET_CURRENT_BRAKE, which the VESC applies against the rotation, whichever its sign),
    and a target slower than ``stop_below_mps`` a brake. With
    ``max_reverse_speed_mps`` 0 a negative target is clipped to 0 first: no reverse current ever.
    """

    def __init__(self, config: ActuatorConfig, bus: can.BusABC, clock: Callable[[], float] = time.monotonic):
        super().__init__(config, bus, clock)
        self._telemetry: Optional[VescTelemetry] = None

    @property
    def telemetry(self) -> Optional[VescTelemetry]:
        return self._telemetry

    def _telemetry_stale(self, now_s: float, age_s: Optional[float]) -> bool:
        max_age = self.config.vesc.status_max_age_s
        if max_age <= 0:
            return False
        return (now_s - self._created_s if age_s is None else age_s) > max_age

    def _servo(self, steer_rad: float) -> can.Message:
        v = self.config.vesc
        return encode_servo_pos(v.controller_id, v.sender_id, steer_to_servo(steer_rad, self.config))

    def _command_frames(self, steer_rad: float, speed_mps: Optional[float],
                        accel_mps2: Optional[float]) -> list[can.Message]:
        v = self.config.vesc
        if v.throttle_mode == "rpm":
            if speed_mps is None:
                raise ValueError("VESC throttle_mode 'rpm' needs speed_mps")
            speed = self._speed(speed_mps)
            if abs(speed) < v.stop_below_mps:
                throttle = encode_set_current_brake(v.controller_id, v.brake_current_a)
            else:
                erpm = min(max(speed * v.erpm_per_mps, -v.max_erpm), v.max_erpm)
                if abs(erpm) < v.min_erpm:
                    self.stats.low_erpm_commands += 1
                    self._rlog.log(logging.WARNING, "min_erpm", "speed %.3f m/s is %.0f ERPM, below the VESC's "
                                   "min_erpm %.0f: the VESC brakes (speeds below %.3f m/s should be a brake)",
                                   speed, erpm, v.min_erpm, v.min_speed_mps)
                throttle = encode_set_rpm(v.controller_id, erpm)
        else:
            if accel_mps2 is None:
                raise ValueError("VESC throttle_mode 'current' needs accel_mps2")
            target = None if speed_mps is None else self._speed(speed_mps)
            direction = -1.0 if target is not None and target < 0 else 1.0
            # along the direction of travel: > 0 speeds up (max_accel), < 0 slows down (max_decel)
            along = self._accel(accel_mps2 * direction)
            if target is not None and abs(target) < v.stop_below_mps:
                # a stop: brake whatever the direction (a drive current could push through zero)
                throttle = encode_set_current_brake(v.controller_id, min(abs(along) * v.current_per_mps2,
                                                                         v.brake_current_a))
            elif along >= 0:
                throttle = encode_set_current(v.controller_id, direction * min(along * v.current_per_mps2, v.max_current_a))
            else:
                throttle = encode_set_current_brake(v.controller_id, min(-along * v.current_per_mps2, v.brake_current_a))
        return [throttle, self._servo(steer_rad)]

    def _brake_frame_set(self, steer_rad: float) -> list[can.Message]:
        v = self.config.vesc
        return [encode_set_current_brake(v.controller_id, v.brake_current_a), self._servo(steer_rad)]

    def handle_message(self, msg: can.Message) -> None:
        if not msg.is_extended_id:
            return
        cid, cmd = split_arbitration_id(msg.arbitration_id)
        if cmd != VescCommand.STATUS or cid != self.config.vesc.controller_id:
            return
        try:
            st = decode_status(msg)
        except VescFrameError as exc:
            self.stats.bad_telemetry_frames += 1
            self._rlog.log(logging.WARNING, "status", "bad VESC STATUS dropped: %s", exc)
            return
        self.stats.telemetry_frames += 1
        self._telemetry = VescTelemetry(st.controller_id, st.erpm, st.current_a, st.duty,
                                        st.erpm / self.config.vesc.erpm_per_mps, self.clock())


class GenericFrameActuator(Actuator):
    """One generic frame per command (see :mod:`drivers.can.generic`), alive counter +1 each frame
    (built and sent under the actuator's lock: no repeat, no reordering across threads)."""

    def __init__(self, config: ActuatorConfig, bus: can.BusABC, clock: Callable[[], float] = time.monotonic):
        super().__init__(config, bus, clock)
        self.codec: GenericFrameCodec = make_generic_codec(config.generic)
        self._counter = 0
        self._last_values = (0.0, 0.0)  # (steering as sent, throttle) of the last frame: resend()

    def _frame(self, steer_rad: float, throttle: float) -> can.Message:
        return self._encode(_effective_steer(steer_rad, self.config), throttle)

    def _encode(self, steer_sent_rad: float, throttle: float) -> can.Message:
        """One frame of the steering as sent (mirrored, trimmed), with the next alive counter."""
        self._last_values = (steer_sent_rad, throttle)
        msg = self.codec.encode(steer_sent_rad, throttle, self._counter)
        self._counter = (self._counter + 1) % self.codec.counter_modulo
        return msg

    def _command_frames(self, steer_rad: float, speed_mps: Optional[float],
                        accel_mps2: Optional[float]) -> list[can.Message]:
        g = self.config.generic
        if g.throttle_quantity == "speed":
            if speed_mps is None:
                raise ValueError("generic throttle_quantity 'speed' needs speed_mps")
            throttle = self._speed(speed_mps)
        else:
            if accel_mps2 is None:
                raise ValueError("generic throttle_quantity 'accel' needs accel_mps2")
            throttle = self._accel(accel_mps2)
        return [self._frame(steer_rad, throttle)]

    def _brake_frame_set(self, steer_rad: float) -> list[can.Message]:
        return [self._frame(steer_rad, self.config.generic.brake_throttle)]

    def _repeat_frames(self, frames: list[can.Message]) -> list[can.Message]:
        # the same values with the next alive counter: a repeated counter is a stale frame to the MCU
        return [self._encode(*self._last_values)]


def make_actuator(config: ActuatorConfig, bus: can.BusABC, clock: Callable[[], float] = time.monotonic) -> Actuator:
    """The actuator for ``config.protocol`` on ``bus`` (``can.Bus(interface="socketcan", channel="can0")``
    on the robot, ``interface="virtual"`` in tests and simulation); ``clock`` in seconds."""
    if config.protocol == "vesc":
        return VescActuator(config, bus, clock)
    if config.protocol == "generic":
        return GenericFrameActuator(config, bus, clock)
    raise ValueError(f"unknown actuator protocol {config.protocol!r} (expected 'vesc' or 'generic')")
