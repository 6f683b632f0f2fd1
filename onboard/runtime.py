"""The robot runtime: asyncio tasks for the LiDAR, the pose source and the 10 Hz control loop.

The per-cycle logic is :class:`onboard.core.ControlCore` (steppable, clock-free); this module is
the real-time shell around it, and :class:`CycleIO` is the wiring both the shell and the lockstep
simulation (``onboard.lockstep``) use between the core and the actuator.

Each control tick (monotonic clock; a late tick is skipped, never queued, and counted):

1. actuator telemetry and health go to the core; the core checks the latest scan and pose (age
   and content) and returns a brake or the inputs of a plan;
2. the plan (perception + CFU-MPPI through onnxruntime) runs in a worker thread so the event loop
   keeps serving the sensors; with ``control.plan_process`` that thread hands it to a planner
   process of its own (:mod:`onboard.planproc`). Each tick that passes while it still computes
   sends a held command (:meth:`ControlCore.hold`), so the actuator hears from the loop every period;
3. the core judges the plan (its compute time feeds the overload policy) and guards the command,
   which goes out over CAN; a healthy tick pings the systemd watchdog.

The control loop starts first and brakes until a plan is possible, so the actuator hears a
brake from the first moment (the motor controller never sees CAN silence during start-up). A
thread-based deadman brakes if ticks stop (even if the event loop hangs); while the loop lives it
re-sends the loop's last frames every ``safety.deadman_refresh_s``, so the actuator's own timeout
can be short and brakes soon after the whole process dies, freezes or loses the bus (the margins
are checked in the configuration); the systemd watchdog is the layer below. Every exit path -
SIGINT, SIGTERM, an exception - brakes, stops the LiDAR and tells systemd within 2 s, also when the
compute thread or a route plan hangs (daemon threads, :class:`_DaemonExecutor`: nobody waits for them).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import gc
import logging
import math
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivers._util import name_os_thread, settle_future

from .channels import VIEW_KEY, cycle_view
from .config import RobotConfig
from .core import ControlCore, CycleOutput
from .runlog import RunLog, scan_arrays  # re-exported: the run log lived here
from .safety import Deadman
from .sdnotify import Notifier

if TYPE_CHECKING:
    from .commands import CommandServer
    from .safety import Command

__all__ = ["Runtime", "RunSummary", "RunResult", "RunLog", "CycleIO", "LatencyStats", "Watchdog", "scan_arrays"]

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
    compute_ms_p50: float = math.nan
    compute_ms_p99: float = math.nan
    duration_s: float = 0.0
    path_length_m: float = 0.0
    brakes: int = 0
    faults: dict = field(default_factory=dict)
    deadman_trips: int = 0
    cpu_percent: float = math.nan
    budget: dict = field(default_factory=dict)
    plans: int = 0
    late_plans: int = 0
    held_ticks: int = 0
    failed_cycles: int = 0
    replans: int = 0
    drivers: dict = field(default_factory=dict)
    error: str = ""

    def to_dict(self) -> dict:
        """JSON-ready: floats rounded, and a figure that does not exist (NaN: no cycle, or the CPU
        share of a lockstep run) written as null, so strict JSON readers can parse it."""
        return {k: ((None if math.isnan(v) else round(v, 4)) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass
class RunResult:
    """One run of the robot in simulation, real time (``onboard.sim.run_sim``) or lockstep
    (``onboard.lockstep.LockstepSim``): the outcome, where it ended, and the runtime's summary.

    Attributes:
        success: arrived within the goal tolerance (+ 5 cm), no collision, no contact with a person.
        final_distance_m: from the goal at the end; time_s: simulated (lockstep) or wall time.
        path_length_m: the plant's distance driven.
        people: ContactMonitor.to_dict() and the time stopped, when there were people.
        run_dir: where the run log, summary.json and the report (report.png) went (real time; lockstep: None).
        records: every cycle's record; trajectory: the plant's ``(t, x, y, theta, v)`` rows;
        crowd_frames: ``(t, ids, positions, radii)`` every 0.1 s (lockstep, when recorded).
    """

    success: bool
    collided: bool
    final_distance_m: float
    time_s: float
    path_length_m: float
    summary: RunSummary
    people: dict | None = None
    run_dir: Path | None = None
    records: list[dict] = field(repr=False, default_factory=list)
    trajectory: np.ndarray | None = field(repr=False, default=None)
    crowd_frames: list = field(repr=False, default_factory=list)

    def to_dict(self) -> dict:
        return {"success": self.success, "collided": self.collided, "final_distance_m": round(self.final_distance_m, 3),
                "time_s": round(self.time_s, 2), "path_length_m": round(self.path_length_m, 3),
                **({"people": self.people} if self.people is not None else {}),
                **{f"runtime_{k}": v for k, v in self.summary.to_dict().items()},
                **({"run_dir": str(self.run_dir)} if self.run_dir is not None else {})}


class LatencyStats:
    """Loop latencies and compute times of the last ``window`` cycles (bounded memory), plus the
    all-time maximum and deadline misses."""

    def __init__(self, window: int = 36_000):
        self.latency_s: deque[float] = deque(maxlen=window)
        self.compute_s: deque[float] = deque(maxlen=window)
        self.max_latency_s = 0.0

    def add(self, latency_s: float, compute_s: float | None) -> None:
        self.latency_s.append(latency_s)
        self.max_latency_s = max(self.max_latency_s, latency_s)
        if compute_s is not None:
            self.compute_s.append(compute_s)

    def fill(self, summary: RunSummary) -> None:
        if self.latency_s:
            lat = np.array(self.latency_s) * 1000.0
            summary.latency_ms_p50 = float(np.percentile(lat, 50))
            summary.latency_ms_p99 = float(np.percentile(lat, 99))
            summary.latency_ms_max = 1000.0 * self.max_latency_s
        if self.compute_s:
            c = np.array(self.compute_s) * 1000.0
            summary.compute_ms_p50 = float(np.percentile(c, 50))
            summary.compute_ms_p99 = float(np.percentile(c, 99))

    def recent_p50_ms(self, n: int = 100) -> float:
        recent = list(self.latency_s)[-n:]
        return float(np.median(recent) * 1000.0) if recent else math.nan


class CycleIO:
    """The wiring between the core and the actuator, shared by real time and simulated time:
    telemetry and actuator health into the core, each cycle's command out to the actuator, the
    run log."""

    def __init__(self, config: RobotConfig, core: ControlCore, actuator, run_log: RunLog | None, pose_source=None):
        self.config = config
        self.core = core
        self.actuator = actuator
        self.run_log = run_log
        self.pose_source = pose_source  # its ``conflict`` (drivers.vicon.ViconReceiver) latches "pose conflict"
        self.brakes = 0
        self.last_command: Command | None = None

    def before(self, now_s: float) -> None:
        """Telemetry and actuator health into the core."""
        self._telemetry()
        health = getattr(self.actuator, "health", None)
        if health is not None:
            h = health(now_s)
            if not h.ok:
                self.core.on_fault(f"actuator: {h.reason}")
            # Before the core's source check (ControlCore.begin), which decides the arming: a
            # re-arm is only granted on a cycle whose health is known (SafetySupervisor.note_health).
            self.core.safety.note_health(now_s)
        if getattr(self.pose_source, "conflict", None):  # two streams for one object: no source wins silently
            self.core.on_fault("pose conflict")

    def _telemetry(self) -> None:
        telem = getattr(self.actuator, "telemetry", None)
        if telem is not None and getattr(telem, "speed_mps", None) is not None:
            self.core.on_telemetry(float(telem.speed_mps), float(telem.stamp_s))

    def held(self, now_s: float, inputs) -> CycleOutput:
        """A tick at ``now_s`` while the plan of ``inputs`` still computes: the core's held command
        (:meth:`ControlCore.hold`), sent and logged as kind "held"."""
        out = self.core.hold(now_s, inputs)
        self.apply(out, kind="held")
        return out

    def apply(self, out: CycleOutput, kind: str = "cycle") -> None:
        """Send the cycle's command and log it (``kind``: "cycle", or "held" for
        :meth:`ControlCore.hold`, which the replay skips)."""
        cmd = out.command
        floor = self.config.drive_floor_mps
        if cmd.brake or (floor is not None and abs(cmd.speed_mps) < floor):
            # Below the VESC's minimum ERPM its firmware brakes anyway: say so, not a speed.
            self.actuator.brake()
            self.brakes += 1
        else:
            speed = self.core.speed.speed_mps
            accel = (cmd.speed_mps - speed) / self.config.period_s
            self.actuator.command(cmd.steer_rad, speed_mps=cmd.speed_mps, accel_mps2=accel)
        self.last_command = cmd
        self._telemetry()  # the STATUS read with this command, at once: the wheel odometry holds its speed no longer than needed
        if self.run_log:
            if out.scan is not None and self.run_log.log_scans:
                self.run_log.scan(out.scan, force=True)  # replay needs every scan a plan used
            view = cycle_view(out.result)  # the rollouts, plan and local map for the ROS 2 channels (never in the JSON record)
            self.run_log.write(kind, **out.record, **({} if view is None else {VIEW_KEY: view}))


class Watchdog:
    """systemd watchdog pings: at half of ``$WATCHDOG_USEC``, and only from a healthy tick (on time,
    no failed cycle), so a hung or failing loop lets systemd restart the service."""

    def __init__(self, notifier: Notifier):
        self.notifier = notifier
        self.pings = 0
        self._last = -math.inf

    def tick(self, now_s: float, healthy: bool) -> bool:
        interval = self.notifier.ping_interval_s
        if not healthy or interval is None or now_s - self._last < interval:
            return False
        self._last = now_s
        if self.notifier.watchdog():
            self.pings += 1
            return True
        return False


class _Worker:
    """One daemon thread that runs the plans: an interpreter exit never waits for a hung plan."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="plan", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        name_os_thread()
        while True:
            job = self._jobs.get()
            if job is None:
                return
            loop, fut, fn, args = job
            try:
                res = fn(*args)
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting coroutine
                loop.call_soon_threadsafe(settle_future, fut, None, exc)
            else:
                loop.call_soon_threadsafe(settle_future, fut, res, None)

    def run(self, fn: Callable, *args) -> asyncio.Future:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._jobs.put((loop, fut, fn, args))
        return fut

    def close(self) -> None:
        self._jobs.put(None)


class _DaemonExecutor(concurrent.futures.ThreadPoolExecutor):
    """The event loop's default executor while the runtime runs (route plans, the operator's goals:
    ``run_in_executor(None, ...)``): up to ``max_workers`` daemon threads that nobody waits for.
    asyncio's own would be joined by ``asyncio.run`` at its end and by the interpreter at exit, so
    one hung route plan would hold the exit after SIGINT/SIGTERM for as long as it hangs (past
    systemd's stop timeout, which then kills a process that has already braked). A ThreadPoolExecutor
    only by type (``loop.set_default_executor`` wants one); none of its threads are made."""

    def __init__(self, max_workers: int = 4):
        super().__init__(max_workers=1)
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._workers: list[threading.Thread] = []
        self._idle = 0  # workers waiting for a job
        self._max = max_workers
        self._down = False

    def submit(self, fn, /, *args, **kwargs) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            if self._down:
                raise RuntimeError("cannot schedule new futures after shutdown")
            self._jobs.put((fut, fn, args, kwargs))
            if self._idle < self._jobs.qsize() and len(self._workers) < self._max:  # a hung job never holds a new one
                t = threading.Thread(target=self._run, name="executor", daemon=True)
                self._workers.append(t)
                t.start()
        return fut

    def _run(self) -> None:
        name_os_thread()
        while True:
            with self._lock:
                self._idle += 1
            job = self._jobs.get()
            with self._lock:
                self._idle -= 1
            if job is None:
                return
            fut, fn, args, kwargs = job
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as exc:  # noqa: BLE001 - handed to whoever awaits it
                fut.set_exception(exc)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Queued jobs are cancelled; running ones are left to finish (or hang) on their own."""
        with self._lock:
            self._down = True
            workers = len(self._workers)
        while True:
            try:
                job = self._jobs.get_nowait()
            except queue.Empty:
                break
            if job is not None:
                job[0].cancel()
        for _ in range(workers):
            self._jobs.put(None)



class Runtime:
    """Owns the control loop; the sensors and the actuator are given (real drivers or fakes)."""

    def __init__(self, config: RobotConfig, lidar, pose_source, actuator, core: ControlCore, notifier: Notifier | None = None,
                 run_log: RunLog | None = None, clock: Callable[[], float] = time.monotonic):
        self.config = config
        self.lidar = lidar
        self.pose_source = pose_source
        self.actuator = actuator
        self.core = core
        self.notifier = notifier or Notifier()
        self.run_log = run_log
        self.clock = clock
        if run_log is not None:
            run_log.clock_s = clock  # the log time of its records without one (config, summary, ...)
        self.io = CycleIO(config, core, actuator, run_log, pose_source)
        self.stop_event = asyncio.Event()
        self.summary = RunSummary("stopped")
        self.stats = LatencyStats()
        self.watchdog = Watchdog(self.notifier)
        self.on_cycle: Callable[[Runtime, dict], object] | None = None  # optional hook(runtime, cycle_record) for the simulator and tests
        self.command_server: CommandServer | None = None  # set by the CLI
        self.background: list = []  # coroutines run beside the loop (e.g. the first route)
        # (pose, obstacle points, goal) -> a new route or None; set when a map is configured
        self.replanner: Callable | None = None
        self._replanning: asyncio.Task | None = None
        self._worker = _Worker()
        self._deadman = Deadman.for_config(config.safety, self._deadman_brake, getattr(actuator, "resend", None), clock=clock)
        self._deadman_tripped = False
        self._last_status = -math.inf
        self._traceback_at = -math.inf
        self._ready = False

    # -- tasks -------------------------------------------------------------------------------------

    async def _lidar_task(self) -> None:
        await self.lidar.start()
        async for scan in self.lidar.scans():
            self.core.on_scan(scan)
            if self.run_log:
                self.run_log.scan(scan)

    async def _pose_task(self) -> None:
        await self.pose_source.start()
        async for p in self.pose_source.poses():
            if self.core.on_pose(p.stamp_s, p.x_m, p.y_m, p.yaw_rad) and self.run_log:
                self.run_log.write("pose", stamp_s=p.stamp_s, x_m=p.x_m, y_m=p.y_m, yaw_rad=p.yaw_rad, frame=p.frame_number)

    def _deadman_brake(self) -> None:
        # Called from the deadman thread: brake now, and leave a flag the next tick turns into a
        # latched fault (the core itself is only touched on the event-loop thread).
        self._deadman_tripped = True
        self.actuator.brake()

    async def _plan(self, inputs):
        try:
            return await self._worker.run(self.core.compute, inputs)
        except Exception as exc:  # noqa: BLE001 - a failing cycle brakes, it does not end the robot's safety
            now = self.clock()
            if now - self._traceback_at > 10.0:  # one traceback per 10 s, the rest are counted
                self._traceback_at = now
                log.exception("control cycle failed")
            return exc

    async def _await_plan(self, inputs, tick: float):
        """The plan for ``inputs``; each tick that passes meanwhile sends a held command
        (``control.overload.hold_late_plans``)."""
        if not self.config.control.overload.hold_late_plans:
            return await self._plan(inputs)
        plan = asyncio.ensure_future(self._plan(inputs))
        period = self.config.period_s
        due = tick + period
        try:
            while True:
                done, _ = await asyncio.wait((plan,), timeout=max(0.0, due - self.clock()))
                if done:
                    return plan.result()
                self.io.held(self.clock(), inputs)
                self._deadman.feed()
                due += period
        finally:
            plan.cancel()  # only if the loop itself is cancelled; the worker thread is not interrupted

    async def _control_task(self) -> None:
        period = self.config.period_s
        next_t = self.clock()
        while not self.stop_event.is_set():
            now = self.clock()
            if now - next_t > period:
                skipped = int((now - next_t) // period)
                self.summary.skipped_ticks += skipped
                next_t += skipped * period
            delay = next_t - self.clock()
            if delay > 0:
                try:
                    await asyncio.wait_for(self.stop_event.wait(), timeout=delay)
                    break
                except asyncio.TimeoutError:
                    pass
            tick = self.clock()
            next_t += period
            out = await self._cycle(tick)
            done = self.clock()
            latency = done - tick
            self.stats.add(latency, out.record.get("compute_ms", None) and out.record["compute_ms"] / 1000.0)
            if latency > period:
                self.summary.deadline_misses += 1
            self.summary.cycles += 1
            self._deadman.feed()
            self.watchdog.tick(done, latency <= 2 * period and not str(out.command.reason).startswith("cycle error"))
            if done - self._last_status >= 1.0:
                self._last_status = done
                self.notifier.status(self.status_text())
            req = self.core.take_replan()
            if req is not None and self.replanner is not None and (self._replanning is None or self._replanning.done()):
                self._replanning = asyncio.create_task(self._replan(req), name="background")
            if self.on_cycle is not None:
                self.on_cycle(self, out.record)
            if out.arrived and self.config.safety.brake_on_arrival:
                self.summary.outcome = "arrived"
                self.stop_event.set()

    async def _cycle(self, tick: float) -> CycleOutput:
        if self._deadman_tripped:
            self._deadman_tripped = False
            self.core.on_fault("deadman")
        self.io.before(tick)
        inputs = self.core.begin(tick)
        if isinstance(inputs, CycleOutput):
            out = inputs
        else:
            result = await self._await_plan(inputs, tick)
            out = self.core.finish(inputs, result, self.clock())
        self.io.apply(out)
        return out

    async def _warm_up(self, plans: int = 3) -> None:
        """Time a few plans at the full budget (the sensors start meanwhile) and start the
        overload policy's budget where a plan fits the period."""
        times = []
        for _ in range(plans):
            inputs = self.core.warm_up_inputs(self.clock())
            t0 = self.clock()
            res = await self._plan(inputs)
            if isinstance(res, BaseException):
                return
            times.append(self.clock() - t0)
            self._deadman.feed()
        self.core.calibrate(float(np.median(times)))
        if self.run_log:
            self.run_log.write("warmup", plans=plans, budget=self.core.governor.budget)

    async def _replan(self, req) -> None:
        """A new route around what the local map shows, planned off the loop's thread."""
        pose, obstacles = req
        mission = self.core.mission
        if mission is None:
            return
        assert self.replanner is not None  # a re-plan is started only with one
        try:
            route = await asyncio.get_running_loop().run_in_executor(None, self.replanner, pose, obstacles, mission.goal)
        except ValueError as exc:  # no way around: keep the old route, the local planner still tries
            if self.core.mission is mission:
                self.core.replan_failed(str(exc))
            return
        if self.core.mission is mission:
            self.core.replace_route(route)

    def status_text(self) -> str:
        return f"{self.core.status_text()}; misses {self.summary.deadline_misses}; p50 {self.stats.recent_p50_ms():.1f} ms"

    # -- lifecycle ---------------------------------------------------------------------------------

    def request_stop(self) -> None:
        self.stop_event.set()

    def request_rearm(self, who: str = "SIGUSR1") -> str:
        """A person's re-arm request (``who``: logged with the grant, e.g. the socket client's uid)."""
        return self.core.safety.request_rearm(self.clock(), who)

    async def run(self, time_limit_s: float | None = None, install_signals: bool = True) -> RunSummary:
        loop = asyncio.get_running_loop()
        loop.set_default_executor(_DaemonExecutor())  # a hung route plan never holds the exit (_DaemonExecutor)
        if install_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, self.request_stop)
            loop.add_signal_handler(signal.SIGUSR1, self.request_rearm)
        t0 = self.clock()
        cpu0 = self._cpu_time_s()
        tasks: list[asyncio.Task] = []
        if self.run_log:
            self.run_log.header(self.config, self.core.mission)
        try:
            self.actuator.brake()  # a known state before anything else
            self._deadman.start()
            control = asyncio.create_task(self._control_task(), name="control")
            tasks = [control, asyncio.create_task(self._lidar_task(), name="lidar"), asyncio.create_task(self._pose_task(), name="pose")]
            if self.command_server is not None:
                await self.command_server.start()
            tasks += [asyncio.create_task(c, name="background") for c in self.background]
            stop = asyncio.create_task(self.stop_event.wait(), name="stop")
            await self._warm_up()
            # Everything built so far (the models, the compiled kernels, numba's and onnxruntime's
            # objects: ~0.4 M) lives as long as the process: out of the collector's reach, a full
            # collection in the loop no longer walks them (0.19 s for 430k objects here, longer than
            # the deadman's 0.2 s with more; after it, ~0).
            gc.freeze()
            self.notifier.ready(self.status_text())
            timeout = None if time_limit_s is None else max(0.0, time_limit_s)
            waited = [t for t in tasks if t.get_name() != "background"] + [stop]
            done, _ = await asyncio.wait(waited, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            stop.cancel()
            if not done:
                self.summary.outcome = "time limit"
            for t in done:
                if t is not stop and not t.cancelled() and (exc := t.exception()) is not None:
                    raise exc
                if t is not stop and t.get_name() != "background":
                    if t.get_name() == "control" and self.summary.outcome == "arrived":
                        log.info("arrived: the control task stopped at the goal")
                    else:
                        log.error("task %s ended", t.get_name())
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
            self._fill_summary(self.clock() - t0, cpu0)
        return self.summary

    def _cpu_time_s(self) -> float:
        """This process's CPU time and a planner process's (``control.plan_process``)."""
        return time.process_time() + self.core.planner.cpu_time_s()

    def _fill_summary(self, wall: float, cpu0: float) -> None:
        s = self.summary
        s.duration_s = wall
        s.cpu_percent = 100.0 * (self._cpu_time_s() - cpu0) / max(wall, 1e-9)
        self.stats.fill(s)
        core = self.core.summary()
        s.path_length_m = self.core.path_length_m
        s.faults = core["faults"]
        s.budget = core["governor"]
        s.plans, s.late_plans, s.failed_cycles, s.held_ticks = core["plans"], core["late_plans"], core["failed_cycles"], core["held_ticks"]
        s.replans = core["replans"]
        s.deadman_trips = self._deadman.trips
        s.brakes = self.io.brakes
        s.drivers = _driver_stats(self.lidar, self.pose_source, self.actuator)
        if self.run_log:
            self.run_log.write("summary", **s.to_dict())
            self.run_log.close()

    #: the drivers' and the command server's stops share this bound: the exit after SIGINT/SIGTERM
    #: stays under 2 s whatever hangs (systemd kills at its stop timeout; the brake is already out)
    SHUTDOWN_STOP_S = 1.0

    async def _shutdown(self, tasks: list[asyncio.Task]) -> None:
        """Brake first, then stop everything else within :attr:`SHUTDOWN_STOP_S`: nothing waits for
        a hung plan (daemon threads) or a driver that does not stop (logged, left behind)."""
        self.notifier.stopping()
        self.notifier.close()
        try:
            for _ in range(3):  # a few frames, in case one is lost
                self.actuator.brake()
        except Exception:  # noqa: BLE001 - keep shutting down
            log.exception("brake on shutdown failed")
        for t in tasks:
            t.cancel()
        stops = [("lidar", self.lidar.stop), ("pose source", self.pose_source.stop)]
        if self.command_server is not None:
            stops.append(("command server", self.command_server.stop))
        jobs = {asyncio.ensure_future(self._stop_one(name, stop)): name for name, stop in stops}
        done, pending = await asyncio.wait([*jobs, *tasks], timeout=self.SHUTDOWN_STOP_S) if jobs or tasks else (set(), set())
        for fut in done:
            if not fut.cancelled():
                fut.exception()  # retrieved: a task's error was reported by run() already
        for fut in pending:
            log.error("shutdown: %s did not stop within %.1f s; left behind", jobs.get(fut) or fut.get_name(), self.SHUTDOWN_STOP_S)
            fut.cancel()
        self._deadman.stop()  # after the last brake: it keeps braking while the loop is gone
        self._worker.close()

    @staticmethod
    async def _stop_one(name: str, stop) -> None:
        try:
            await stop()
        except Exception:  # noqa: BLE001 - keep shutting down
            log.exception("stopping the %s failed", name)


def _driver_stats(*drivers) -> dict:
    """Each driver's counters (its ``stats`` dataclass), for the run summary."""
    out = {}
    for d in drivers:
        st = getattr(d, "stats", None)
        if st is not None:
            try:
                out[type(d).__name__] = {k: v for k, v in asdict(st).items() if isinstance(v, (int, float, str, dict))}
            except TypeError:
                continue
    return out
