"""A fake actuator ECU on a python-can bus: decodes the frames the real controller would act on.

Used on the virtual bus in tests and in simulation: ``can.Bus(interface="virtual", channel="sim")``
for the runtime's actuator and another ``can.Bus(interface="virtual", channel="sim")`` for the ECU
(buses on one channel in one process see each other's frames).

Each simulation step call :meth:`FakeEcu.poll` (optionally with the simulation time ``now_s``); it
processes pending frames and returns an :class:`EcuState`: the commanded steering and speed or
acceleration in SI units, and whether the throttle was released because no valid throttle frame came
for ``timeout_s`` (the VESC's own timeout, firmware default 1.0 s; MCUs use 0.1-0.2 s). On release
the motor is unpowered (coasting): ``speed_mps``/``accel_mps2`` become None; steering holds.

VESC: SET_RPM -> ``speed_mps = erpm / erpm_per_mps`` (signed: a negative ERPM drives backwards),
but with |ERPM| below the firmware's minimum ERPM (``vesc.min_erpm``, default 900) the VESC brakes
instead, in either direction (``braking``, ``low_erpm_brake``, ``speed_mps = 0``); SET_CURRENT ->
``current_a`` and ``accel_mps2 = current / current_per_mps2`` (negative current: torque backwards);
SET_CURRENT_BRAKE -> ``braking``, ``speed_mps = 0`` and ``accel_mps2`` = the brake deceleration
``brake_current / current_per_mps2`` against the motor's rotation (the speed last given to
:meth:`FakeEcu.send_status`; forward until then): negative when it turns forwards, positive when
backwards, so braking always decelerates toward 0; SET_DUTY -> ``duty``; servo position ->
``steer_rad`` (inverse of the actuator's mapping). On the timeout the VESC applies
``vesc.timeout_brake_current_a`` (firmware default 0 A: released, coasting, in either direction);
with a current above 0 the state is ``throttle_released`` *and* ``braking``, against the rotation too,
applied again at every check while the silence lasts (the firmware's timeout thread sets it every
10 ms) and ended by the next valid throttle frame (any of SET_RPM / SET_CURRENT /
SET_CURRENT_BRAKE / SET_DUTY: they reset the firmware's timeout; the servo frame does not).
Frames for other controller ids are ignored. :meth:`FakeEcu.send_status` sends STATUS frames from a
plant speed so the actuator sees telemetry. The VESC settings come from the ``config`` given to the
ECU, which may differ from the actuator's (to play a VESC configured differently than the robot).

:class:`FaultyBus` wraps the actuator's bus to make sends fail (send errors, bus-off).

Generic: CRC8, length and (optionally) alive-counter progress are checked; a failing frame is
counted in ``frames_bad`` (or ``frames_stale`` for a repeated counter) and does not refresh the timeout.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Optional

import can

from .actuator import ActuatorConfig, servo_to_steer
from .generic import GenericFrameError, make_generic_codec
from .vesc import BROADCAST_ID, VescCommand, VescFrameError, decode_command, encode_status

__all__ = ["EcuState", "FakeEcu", "FaultyBus"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EcuState:
    """What the fake controller is doing now (SI units).

    Attributes:
        steer_rad: steering angle (REP-103, left positive), held at the last valid value.
        speed_mps: commanded speed (VESC rpm mode / generic "speed"), signed (negative = reverse);
            0 while braking; None if released or not speed-controlled.
        accel_mps2: commanded acceleration (VESC current mode / generic "accel"); while a VESC
            brakes, the brake deceleration against the rotation (toward 0); None if released.
        current_a / erpm / duty: VESC raw commands (None when not commanded or released).
        braking: the VESC brakes: the last throttle frame was SET_CURRENT_BRAKE, or a SET_RPM below
            ``min_erpm`` (``low_erpm_brake``), or the timeout with a timeout brake current.
        brake_current_a: the SET_CURRENT_BRAKE or timeout brake current (0 for the low-ERPM brake).
        low_erpm_brake: the last SET_RPM was below the VESC's ``min_erpm``.
        throttle_released: no valid throttle frame within ``timeout_s`` (or none yet).
        last_frame_s: time of the last valid throttle frame (None before the first).
        last_steer_frame_s: time of the last valid steering frame.
        frames_ok / frames_bad / frames_ignored / frames_stale: counters; releases: timeouts so far.
    """

    steer_rad: float = 0.0
    speed_mps: Optional[float] = None
    accel_mps2: Optional[float] = None
    current_a: Optional[float] = None
    erpm: Optional[float] = None
    duty: Optional[float] = None
    braking: bool = False
    brake_current_a: float = 0.0
    low_erpm_brake: bool = False
    throttle_released: bool = True
    last_frame_s: Optional[float] = None
    last_steer_frame_s: Optional[float] = None
    frames_ok: int = 0
    frames_bad: int = 0
    frames_ignored: int = 0
    frames_stale: int = 0
    releases: int = 0


_RELEASED: dict[str, Any] = dict(speed_mps=None, accel_mps2=None, current_a=None, erpm=None, duty=None, braking=False,
                 brake_current_a=0.0, low_erpm_brake=False)


class FakeEcu:
    """Fake VESC / generic MCU (see the module docstring).

    Args:
        bus: python-can bus the ECU listens on (and sends STATUS on).
        config: the same :class:`ActuatorConfig` the actuator uses.
        timeout_s: throttle timeout; default ``config.vesc.timeout_s`` or ``config.generic.timeout_s``.
        clock: time source when :meth:`poll` gets no ``now_s`` (default ``time.monotonic``).
    """

    def __init__(self, bus: can.BusABC, config: ActuatorConfig, timeout_s: Optional[float] = None,
                 clock: Callable[[], float] = time.monotonic):
        self.bus = bus
        self.config = config
        if timeout_s is None:
            timeout_s = config.vesc.timeout_s if config.protocol == "vesc" else config.generic.timeout_s
        self.timeout_s = float(timeout_s)
        self.clock = clock
        self._state = EcuState()
        self._codec = make_generic_codec(config.generic) if config.protocol == "generic" else None
        self._last_counter: Optional[int] = None
        self._motor_speed_mps = 0.0  # the rotation the brake current acts against (send_status)

    @property
    def state(self) -> EcuState:
        return self._state

    def command(self) -> EcuState:
        """Alias of :meth:`poll` for a simulation step."""
        return self.poll()

    def poll(self, now_s: Optional[float] = None) -> EcuState:
        """Process every pending frame (stamped ``now_s``), apply the timeout, return the state."""
        now = self.clock() if now_s is None else float(now_s)
        for _ in range(10000):
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as exc:
                log.warning("FakeEcu receive failed: %s", exc)
                break
            if msg is None:
                break
            self.handle_message(msg, now)
        return self.check_timeout(now)

    def check_timeout(self, now_s: float) -> EcuState:
        """Apply the VESC's timeout at ``now_s``, as its firmware's timeout thread does
        (``timeout.c``, every 10 ms: the caller's poll rate here): once no valid throttle frame
        came for ``timeout_s``, the timeout brake current is applied again at every check while the
        silence lasts (so its deceleration follows the rotation, from the last :meth:`send_status`),
        and the next valid throttle frame takes over. A servo frame does not reset the timeout.
        Before the first throttle frame the VESC is timed out too (its firmware counts from boot)."""
        st = self._state
        if st.last_frame_s is not None and now_s - st.last_frame_s <= self.timeout_s:
            return st
        if not st.throttle_released:
            st = replace(st, throttle_released=True, releases=st.releases + 1, **_RELEASED)
        self._state = replace(st, **self._timeout_brake())
        return self._state

    def _timeout_brake(self) -> dict[str, Any]:
        """What the VESC does on its timeout: ``mc_interface_set_brake_current(timeout_brake_current)``,
        whose sign does not matter (it brakes against the rotation); at 0 A (the firmware default)
        the motor is released and the car coasts."""
        v = self.config.vesc
        if self.config.protocol != "vesc" or v.timeout_brake_current_a <= 0:
            return {}
        return dict(braking=True, brake_current_a=v.timeout_brake_current_a, speed_mps=0.0,
                    accel_mps2=self._brake_accel(v.timeout_brake_current_a))

    def _brake_accel(self, brake_current_a: float) -> float:
        """The deceleration of a brake current: against the rotation, whichever its sign."""
        decel = abs(brake_current_a) / self.config.vesc.current_per_mps2
        return decel if self._motor_speed_mps < 0 else -decel

    def handle_message(self, msg: can.Message, now_s: float) -> None:
        """Decode one frame received at ``now_s``; never raises on bad frames."""
        if self.config.protocol == "vesc":
            self._handle_vesc(msg, now_s)
        else:
            self._handle_generic(msg, now_s)

    def send_status(self, speed_mps: float, current_a: float = 0.0, duty: float = 0.0) -> None:
        """Send a VESC STATUS frame for a plant speed (ERPM = speed * erpm_per_mps, signed: negative
        when reversing). The speed is also the rotation a brake current then acts against."""
        v = self.config.vesc
        finite = math.isfinite(speed_mps)
        self._motor_speed_mps = float(speed_mps) if finite else 0.0
        erpm = speed_mps * v.erpm_per_mps if finite else 0.0
        self.bus.send(encode_status(v.controller_id, erpm, current_a, duty))

    # ------------------------------------------------------------------ protocols

    def _bad(self, why: str) -> None:
        self._state = replace(self._state, frames_bad=self._state.frames_bad + 1)
        log.debug("FakeEcu: bad frame: %s", why)

    def _ignored(self) -> None:
        self._state = replace(self._state, frames_ignored=self._state.frames_ignored + 1)

    def _handle_vesc(self, msg: can.Message, now: float) -> None:
        v = self.config.vesc
        if msg.is_extended_id and (msg.arbitration_id & 0xFF) not in (v.controller_id, BROADCAST_ID):
            self._ignored()
            return
        try:
            frame = decode_command(msg)
        except VescFrameError as exc:
            self._bad(str(exc))
            return
        if frame is None or not math.isfinite(frame.value):
            self._ignored()
            return
        st = self._state
        ok = st.frames_ok + 1
        cmd = frame.command
        throttle: dict[str, Any] = dict(throttle_released=False, last_frame_s=now, frames_ok=ok)
        if cmd == VescCommand.PROCESS_SHORT_BUFFER:
            pos = min(max(frame.value, 0.0), 1.0)
            self._state = replace(st, steer_rad=servo_to_steer(pos, self.config), last_steer_frame_s=now,
                                  frames_ok=ok)
        elif cmd == VescCommand.SET_RPM and abs(frame.value) < v.min_erpm:  # the firmware brakes, either sign
            self._state = replace(st, **{**_RELEASED, **throttle, "erpm": frame.value, "speed_mps": 0.0,
                                         "braking": True, "low_erpm_brake": True})
        elif cmd == VescCommand.SET_RPM:
            self._state = replace(st, **{**_RELEASED, **throttle, "erpm": frame.value,
                                         "speed_mps": frame.value / v.erpm_per_mps})
        elif cmd == VescCommand.SET_CURRENT:
            self._state = replace(st, **{**_RELEASED, **throttle, "current_a": frame.value,
                                         "accel_mps2": frame.value / v.current_per_mps2})
        elif cmd == VescCommand.SET_CURRENT_BRAKE:
            self._state = replace(st, **{**_RELEASED, **throttle, "braking": True, "brake_current_a": frame.value,
                                         "speed_mps": 0.0, "accel_mps2": self._brake_accel(frame.value)})
        elif cmd == VescCommand.SET_DUTY:
            self._state = replace(st, **{**_RELEASED, **throttle, "duty": frame.value})
        else:
            self._ignored()

    def _handle_generic(self, msg: can.Message, now: float) -> None:
        codec = self._codec
        assert codec is not None
        if not codec.matches(msg):
            self._ignored()
            return
        try:
            cmd = codec.decode(msg)
        except GenericFrameError as exc:
            self._bad(str(exc))
            return
        if not (math.isfinite(cmd.steer_rad) and math.isfinite(cmd.throttle)):
            self._bad("non-finite values")
            return
        g = self.config.generic
        if g.require_counter_change and self._last_counter is not None and cmd.counter == self._last_counter:
            self._state = replace(self._state, frames_stale=self._state.frames_stale + 1)
            return
        self._last_counter = cmd.counter
        steer = -(cmd.steer_rad - self.config.steer_trim_rad) if self.config.invert_steering else \
            cmd.steer_rad - self.config.steer_trim_rad
        st = self._state
        values: dict[str, Any] = dict(speed_mps=cmd.throttle) if g.throttle_quantity == "speed" else dict(accel_mps2=cmd.throttle)
        self._state = replace(st, **{**_RELEASED, **values}, steer_rad=steer, throttle_released=False,
                              last_frame_s=now, last_steer_frame_s=now, frames_ok=st.frames_ok + 1)


class FaultyBus(can.BusABC):
    """A bus that wraps another (e.g. python-can's virtual bus) and fails sends on demand.

    :meth:`fail_sends` makes every send raise ``error`` (default ``can.CanOperationError``, what
    socketcan raises on a bus-off controller or a full queue) until :meth:`heal`, or for the next
    ``count`` sends only. Receiving goes to the wrapped bus unchanged. :meth:`shutdown` does not shut the
    wrapped bus down (its owner does).
    """

    def __init__(self, inner: can.BusABC):
        super().__init__(channel=getattr(inner, "channel_info", "faulty"))
        self.inner = inner
        self._lock = threading.Lock()
        self._error: Optional[BaseException] = None
        self._left: Optional[int] = None
        self.failed_sends = 0

    def fail_sends(self, error: Optional[BaseException] = None, count: Optional[int] = None) -> None:
        with self._lock:
            self._error = error if error is not None else can.CanOperationError("Transmit failed: bus-off")
            self._left = count

    def heal(self) -> None:
        with self._lock:
            self._error = None
            self._left = None

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        with self._lock:
            error = self._error
            if error is not None:
                self.failed_sends += 1
                if self._left is not None:
                    self._left -= 1
                    if self._left <= 0:
                        self._error = None
                        self._left = None
        if error is not None:
            raise error
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: Optional[float]):
        return self.inner.recv(timeout), False
