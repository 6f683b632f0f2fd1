"""The safety layer between the controller and the actuator.

* Per-source staleness: a scan older than ``lidar.stale_after_s`` or a pose older than
  ``pose.stale_after_s`` (or none yet) latches a fault: brake, hold the steering.
* A latched fault clears only when every source is fresh again AND the robot is re-armed
  explicitly (``cfu-onboard ctl rearm``, SIGUSR1 to the service: :meth:`SafetySupervisor.request_rearm`)
  - or, in simulation, automatically (``safety.auto_rearm``). On the robot a person arms it after
  every start, too (a restart must not clear the fault that caused it); the simulator may arm
  on start (``arm_on_start``). A request is granted only once every fault's cause has been gone
  for ``safety.rearm_hold_s`` (each check re-latches its fault while the cause persists), at most
  once per hold, and never on a cycle whose actuator health is unknown: a client that floods
  ``rearm`` cannot clear a fault whose cause persists. Every grant is logged with who asked.
* Commands are guarded: NaN/inf -> fault; steering limited in range and in rate
  (``max_steer_rate_radps``); speed limited to ``[-max_reverse_speed_mps, max_speed_mps]``
  (reverse 0, the default: never backwards, a negative command is 0) and in per-period change
  (``max_speed_step_mps``).
* Reverse: a change of direction passes through zero, never in one period (a command of the other
  sign than the last is 0 for that period), and only once the robot is (nearly) stopped: while the
  measured speed still has the other sign and is faster than ``direction_change_below_mps``, the
  command stays 0. Every brake (a fault, the deadman, arrival) is a stop whatever the sign.

The deadman (:class:`Deadman`) runs in its own thread so that it still brakes when the event
loop itself is stuck, and (``safety.deadman_refresh_s``) re-sends the loop's frames while the loop
lives; the actuator's own timeout (which brakes with the VESC's timeout brake current) and the
systemd watchdog are the layers below.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers._util import name_os_thread

__all__ = ["Command", "SafetySupervisor", "Deadman"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Command:
    steer_rad: float
    speed_mps: float
    brake: bool = False
    reason: str = ""


@dataclass
class SafetySupervisor:
    """The limits and fault latch (see the module docstring).

    Args:
        max_steer_rad: |steering| limit (rad).
        max_speed_mps: forward speed limit (m/s).
        max_steer_rate_radps: steering change limit (rad/s): ``max_steer_rate_radps * period_s`` a command.
        max_speed_step_mps: speed change limit per command (m/s).
        period_s: control period (s).
        stale_after_s: ``{source: max age (s)}``.
        auto_rearm / arm_on_start: see the module docstring.
        max_reverse_speed_mps: backward speed limit (m/s, >= 0; 0 = no reverse: today's behaviour).
        direction_change_below_mps: the measured |speed| (m/s) below which a command may be of the
            other sign than the motion (only checked when :meth:`guard` gets a measured speed and
            reverse is allowed).
    """

    max_steer_rad: float
    max_speed_mps: float
    max_steer_rate_radps: float
    max_speed_step_mps: float
    period_s: float
    stale_after_s: dict[str, float]
    auto_rearm: bool = False
    arm_on_start: bool = False
    max_reverse_speed_mps: float = 0.0
    direction_change_below_mps: float = 0.1
    faults: set[str] = field(default_factory=set)
    armed: bool = False
    counters: dict[str, int] = field(default_factory=dict)
    rearm_window_s: float = 1.0
    rearm_hold_s: float = 1.0
    _rearm_requested_at: float | None = None
    _rearm_by: str = ""
    _ever_armed: bool = False
    _last_steer: float = 0.0
    _last_speed: float = 0.0
    # Re-arm policy (see :meth:`request_rearm`): per latched fault, when its cause was first and
    # last seen (on the check's clock); faults latched since the last check are stamped by it.
    _cause_first_s: dict[str, float] = field(default_factory=dict)
    _cause_last_s: dict[str, float] = field(default_factory=dict)
    _seen_since_check: set[str] = field(default_factory=set)
    _last_grant_s: float = -math.inf
    _health_at_s: float | None = None
    requires_health: bool = False

    def count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    def latch(self, reason: str, now_s: float | None = None) -> None:
        """Latch a named fault: brake until the sources are fresh and someone re-arms.

        Every check calls this again for as long as its cause persists (each stale cycle, each
        implausible scan or pose, each unhealthy actuator cycle): the last call is when the cause
        was last seen, and a re-arm waits ``rearm_hold_s`` after it. Without ``now_s`` the next
        :meth:`update_sources` stamps it with its own time (the latest the cause can have been)."""
        if reason not in self.faults:
            log.warning("safety fault latched: %s", reason)
            self.count(f"fault:{reason.split(':')[0]}")
        self.faults.add(reason)
        self.armed = False
        if now_s is None:
            self._seen_since_check.add(reason)
        else:
            self._cause_first_s.setdefault(reason, now_s)
            self._cause_last_s[reason] = max(now_s, self._cause_last_s.get(reason, -math.inf))

    def note_health(self, now_s: float) -> None:
        """The actuator's health was checked at ``now_s`` (an unhealthy one has latched a fault by
        then): from the first call on, no arming happens on a cycle whose health is unknown."""
        self.requires_health = True
        self._health_at_s = now_s

    def request_rearm(self, now_s: float, who: str = "") -> str:
        """Ask to clear latched faults; returns what happens (``who``: the requester, logged).

        The next check (:meth:`update_sources`) grants it only if every source is fresh, every
        latched fault's cause has been gone for more than ``rearm_hold_s`` (a check that still
        sees it calls :meth:`latch` again), the last grant is ``rearm_hold_s`` ago or more, the
        actuator's health was checked at or after the request, and no fault latched after the
        request (a request never clears a later fault by itself). It waits at most
        ``rearm_hold_s + rearm_window_s`` for that; a flood of requests changes none of it."""
        if self.armed:
            log.info("re-arm request ignored: already armed%s", f" ({who})" if who else "")
            return "already armed"
        self._rearm_requested_at = now_s
        self._rearm_by = who
        blockers = self.rearm_blockers(now_s, self.rearm_hold_s, health=False)
        log.info("re-arm requested%s (faults: %s)%s", f" by {who}" if who else "", ", ".join(sorted(self.faults)) or "none",
                 f"; not yet: {'; '.join(blockers)}" if blockers else "")
        wait = self.rearm_hold_s + self.rearm_window_s
        text = f"re-arm requested; arms at the next check once every source is fresh and every fault's cause has been gone {self.rearm_hold_s:g} s (waits up to {wait:g} s)"
        return text + (f"; not yet: {'; '.join(blockers)}" if blockers else "")

    def rearm_blockers(self, now_s: float, hold_s: float, health: bool = True) -> list[str]:
        """Why an arming at ``now_s`` would be refused (empty: it would not)."""
        out = []
        for reason in sorted(self.faults):
            seen = now_s if reason in self._seen_since_check else self._cause_last_s.get(reason, -math.inf)
            if not now_s - seen > hold_s:
                out.append(f"{reason}: cause seen {max(now_s - seen, 0.0):.2f} s ago (hold {hold_s:g} s)")
        if hold_s > 0 and now_s - self._last_grant_s < hold_s:
            out.append(f"last re-arm {now_s - self._last_grant_s:.2f} s ago (at most one per {hold_s:g} s)")
        if health and self.requires_health and (self._health_at_s is None or self._health_at_s < now_s - 1e-9):
            out.append("actuator health not checked on this cycle")  # e.g. a held tick: never armed blind
        return out

    def update_sources(self, now_s: float, stamps: dict[str, float | None]) -> list[str]:
        """Check each source's age; latch the stale ones; arm when allowed. Returns the stale ones.

        Call it after the cycle's actuator health check (:meth:`note_health`): the arming
        decision then knows this cycle's health."""
        stale = [src for src, limit in self.stale_after_s.items() if (stamp := stamps.get(src)) is None or now_s - stamp > limit]
        for src in stale:
            self.latch(f"stale:{src}")
        for reason in self._seen_since_check:
            self._cause_first_s.setdefault(reason, now_s)
            self._cause_last_s[reason] = now_s
        self._seen_since_check.clear()
        req = self._rearm_requested_at
        if req is not None and now_s - req > self.rearm_hold_s + self.rearm_window_s:
            log.warning("re-arm request expired: not granted within %.1f s (%s)", self.rearm_hold_s + self.rearm_window_s,
                        "; ".join(self.rearm_blockers(now_s, self.rearm_hold_s)) or "sources not fresh")
            self._rearm_requested_at = req = None
        if req is not None:
            later = [r for r in self.faults if self._cause_first_s.get(r, -math.inf) > req]
            if later:
                log.warning("re-arm request dropped: %s latched after it", ", ".join(sorted(later)))
                self._rearm_requested_at = req = None
        if not stale and not self.armed:
            first = self.arm_on_start and not self._ever_armed
            # A person's request waits for the hold; the simulator's automatic arming (and the
            # first one there) only for a cycle on which no cause is seen.
            hold = self.rearm_hold_s if req is not None and not (self.auto_rearm or first) else 0.0
            if (self.auto_rearm or req is not None or first) and not self.rearm_blockers(now_s, hold):
                cleared = sorted(self.faults)
                self.faults.clear()
                self._cause_first_s.clear()
                self._cause_last_s.clear()
                self.armed = self._ever_armed = True
                self._last_grant_s = now_s
                by = self._rearm_by if req is not None else ("auto" if self.auto_rearm else "start")
                self._rearm_requested_at, self._rearm_by = None, ""
                log.info("safety armed at %.3f s (%s%s)", now_s, by or "re-arm", f"; cleared: {', '.join(cleared)}" if cleared else "")
        return stale

    def guard(self, steer_rad: float, speed_mps: float, measured_speed_mps: float | None = None) -> Command:
        """The command to send for the controller's ``(steer, speed)``: limited, or a brake.

        ``speed_mps`` is signed (negative = backwards). ``measured_speed_mps`` (signed, m/s; None:
        unknown) is the robot's speed now: with reverse allowed, a command against a motion faster
        than ``direction_change_below_mps`` is held at 0 until the robot has (nearly) stopped."""
        if not (math.isfinite(steer_rad) and math.isfinite(speed_mps)):
            self.latch("non-finite command")
        if not self.armed:
            return self.brake_command(self.not_armed_reason())
        max_ds = self.max_steer_rate_radps * self.period_s
        steer = min(max(steer_rad, -self.max_steer_rad), self.max_steer_rad)
        steer = min(max(steer, self._last_steer - max_ds), self._last_steer + max_ds)
        speed = min(max(speed_mps, -self.max_reverse_speed_mps), self.max_speed_mps)
        speed = min(max(speed, self._last_speed - self.max_speed_step_mps), self._last_speed + self.max_speed_step_mps)
        if speed * self._last_speed < 0 or self._against_motion(speed, measured_speed_mps):
            speed = 0.0  # a direction change: through zero, and from (nearly) standing
            self.count("direction change")
        if steer != steer_rad or speed != speed_mps:
            self.count("limited")
        self._last_steer, self._last_speed = steer, speed
        return Command(steer, speed)

    def _against_motion(self, speed_mps: float, measured_speed_mps: float | None) -> bool:
        """Whether ``speed_mps`` reverses a motion still faster than ``direction_change_below_mps``."""
        if measured_speed_mps is None or self.max_reverse_speed_mps <= 0 or not math.isfinite(measured_speed_mps):
            return False
        return speed_mps * measured_speed_mps < 0 and abs(measured_speed_mps) > self.direction_change_below_mps

    @property
    def last_steer_rad(self) -> float:
        """The steering last sent (held through a brake): where the next command's rate limit starts."""
        return self._last_steer

    def not_armed_reason(self) -> str:
        """Why a command is a brake while the layer is not armed: the latched faults, if any."""
        return "not armed: " + ", ".join(sorted(self.faults)) if self.faults else "not armed"

    def brake_command(self, reason: str) -> Command:
        """Brake with the steering held where it is: a stop, forwards or backwards (the next
        command starts from 0, either way)."""
        self._last_speed = 0.0
        self.count("brake")
        return Command(self._last_steer, 0.0, brake=True, reason=reason)


def _survive(fn: Callable[[], object], what: str) -> None:
    """Call ``fn``, logging instead of raising: the deadman must survive a failing actuator."""
    try:
        fn()
    except Exception:  # noqa: BLE001 - logged, never raised
        log.exception(what)


class Deadman:
    """Calls ``on_trip`` when :meth:`feed` has not been called for ``timeout_s``, and again every
    ``repeat_s`` while the stall lasts (a motor controller releases a brake it is not told again
    within its own timeout). :attr:`trips` counts stalls.

    With ``on_refresh`` (and ``refresh_s`` > 0) it also calls ``on_refresh`` every ``refresh_s``
    while the loop is alive (fed within ``timeout_s``): the runtime re-sends the loop's last frame
    set, so that the motor controller hears a frame every ``refresh_s`` and its own timeout can be
    short (the car stops soon after the whole process dies, the bus fails or everything freezes).
    The refresh stops with the trip: a silent loop's last command lives ``timeout_s`` at most, then
    ``on_trip`` brakes. :attr:`refreshes` counts them.

    On the robot :meth:`start` runs it in its own thread, independent of the asyncio loop, on the
    ``clock``: the thread sleeps until the next deadline (the trip, a refresh or a repeat), not a
    fixed poll, so it fires on time (the scheduler's wake-up latency is all it adds). In simulated
    time the driver calls :meth:`poll` with its own times instead.
    """

    #: the thread wakes this much after a deadline: the check is strict (silence > timeout_s)
    WAKE_AFTER_S = 1e-4
    #: the thread asks for this SCHED_FIFO priority (Linux; 0 = never): at load a normal thread woke
    #: up to 30 ms late and left 96 ms between frames (benchmarks/bench_deadman.py). Needs
    #: RLIMIT_RTPRIO (the unit's LimitRTPRIO) or CAP_SYS_NICE; without, it runs as before and says so.
    RT_PRIORITY = 10

    def __init__(self, timeout_s: float, on_trip: Callable[[], None], clock: Callable[[], float] = time.monotonic, repeat_s: float = 0.05,
                 on_refresh: Callable[[], None] | None = None, refresh_s: float = 0.0):
        self.timeout_s = timeout_s
        self.on_trip = on_trip
        self.clock = clock
        self.repeat_s = repeat_s
        self.on_refresh = on_refresh if refresh_s > 0 else None
        self.refresh_s = refresh_s
        self._last = clock()
        self._tripped = False
        self._last_call = -float("inf")
        self._last_refresh = -float("inf")
        self.trips = 0
        self.calls = 0
        self.refreshes = 0
        self.trip_silence_s: list[float] = []  # the loop's silence at each trip (real time: the firing time)
        self.realtime = False  # the thread runs with SCHED_FIFO (RT_PRIORITY)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="deadman", daemon=True)

    @classmethod
    def for_config(cls, safety, on_trip: Callable[[], None], on_refresh: Callable[[], None] | None,
                   clock: Callable[[], float] = time.monotonic) -> Deadman:
        """The deadman of a ``SafetySection``: ``deadman_timeout_s``; with ``deadman_refresh_s`` > 0 it
        refreshes (``on_refresh``, e.g. ``actuator.resend``) and repeats its brake that often."""
        refresh = safety.deadman_refresh_s
        return cls(safety.deadman_timeout_s, on_trip, clock=clock, repeat_s=refresh if refresh > 0 else 0.05,
                   on_refresh=on_refresh, refresh_s=refresh)

    def start(self) -> Deadman:
        self._last = self.clock()
        self._thread.start()
        return self

    def feed(self) -> None:
        self._last = self.clock()
        self._tripped = False

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)

    def feed_at(self, now_s: float) -> None:
        """:meth:`feed` at a given time (simulated time)."""
        self._last = now_s
        self._tripped = False

    def poll(self, now_s: float) -> bool:
        """Check at ``now_s``; brake (``on_trip``) if the loop is silent; returns whether it did.
        While the loop is alive, refresh (``on_refresh``) when one is due."""
        if now_s - self._last <= self.timeout_s:
            if self.on_refresh is not None and now_s - self._last_refresh >= self.refresh_s - 1e-9:
                self._last_refresh = now_s
                self.refreshes += 1
                _survive(self.on_refresh, "deadman refresh failed")
            return False
        if not self._tripped:
            self._tripped = True
            self.trips += 1
            self.trip_silence_s.append(now_s - self._last)
            log.error("deadman: control loop silent for %.0f ms, braking", (now_s - self._last) * 1000)
        elif now_s - self._last_call < self.repeat_s:
            return False
        self._last_call = now_s
        self.calls += 1
        _survive(self.on_trip, "deadman brake failed")
        return True

    def next_due(self, now_s: float) -> float:
        """When :meth:`poll` has something to do next (the trip, a refresh or a brake repeat)."""
        last = self._last
        if self._tripped and now_s - last > self.timeout_s:
            return self._last_call + self.repeat_s
        due = last + self.timeout_s + self.WAKE_AFTER_S
        if self.on_refresh is not None:
            due = min(due, self._last_refresh + self.refresh_s)
        return due

    def _raise_priority(self) -> None:
        """Best effort: SCHED_FIFO for this thread (it sleeps almost always; it only sends frames)."""
        self.realtime = False
        if self.RT_PRIORITY <= 0 or not hasattr(os, "sched_setscheduler"):
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.RT_PRIORITY))  # 0: this thread (Linux)
            self.realtime = True
        except OSError as exc:
            log.info("deadman thread: no SCHED_FIFO priority %d (%s): it wakes as late as the scheduler lets it",
                     self.RT_PRIORITY, exc.strerror or exc)

    def _run(self) -> None:
        name_os_thread()
        self._raise_priority()
        while True:
            wait = self.next_due(self.clock()) - self.clock()
            if self._stop.wait(min(max(wait, 0.0), 1.0)):  # a feed moves the deadline: woken early, it looks again
                return
            self.poll(self.clock())
