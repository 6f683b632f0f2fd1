"""The planner in a process of its own (``control.plan_process``, off by default).

In one Python process the plan shares the interpreter lock with everything else the runtime
does: the LiDAR driver parsing capsules, the Vicon receiver, the run log, and in the simulated
robot the fakes and the plant. On 2 free cores that made a plan at K 2048 take 38-50 ms against
27 ms in lockstep; in a child process with its own interpreter it took 29-32 ms. On a saturated
core it is the other way round: the lock had kept the other threads off the CPU while the plan
ran, and beside two busy loops on one core the child's plans took 67-75 ms (p50) against 61 ms
in-process (``docs/design.md`` has the measurements). The event loop's worker thread hands the
child each cycle's snapshot (:class:`onboard.core.CycleInputs`: a scan, three poses, the goal and
the route: ~15 kB) and gets the :class:`onboard.planner.PlanResult` back, without the rollouts
(the 64 thinned ones the run log and the live view draw come back: ~11 kB at a 2 s horizon).

:class:`PlanProcess` has the in-process :class:`onboard.planner.Planner`'s interface
(``compute``, ``reset``, ``close``), so :class:`onboard.core.ControlCore` does not know which it
has. The child builds the controller itself (``build_controller``: a mismatched model is refused
before the robot starts, as in-process). If the child dies, each plan fails at once with
:class:`PlanProcessError` (the core brakes and, after ``safety.max_failed_cycles``, latches a
fault) while a new child starts in the background. The lockstep simulation never uses this: it
runs the plan in its own thread of simulated time.

With ``control.plan_busy_wait`` the child polls its pipe between plans instead of sleeping in
the kernel: a core that halted for the 90 ms between two plans wakes cold (on the 2-core VM the
same plans took 10.9 ms p50 after a sleep, 6.8 ms back to back and 7.9 ms after polling), and the
poll keeps it warm for the price of that core. ``cfu-onboard --sim`` runs so (``config/sim.yaml``),
which is what lets its compute match the benchmark of its own plans (``cfu-onboard replay``'s
``timing``).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import signal
import threading
import time
from dataclasses import replace
from typing import TYPE_CHECKING

from .config import RobotConfig

if TYPE_CHECKING:
    from multiprocessing.connection import Connection
    from multiprocessing.process import BaseProcess

__all__ = ["PlanProcess", "PlanProcessError", "start_planner"]

log = logging.getLogger(__name__)


class PlanProcessError(RuntimeError):
    """The planner process is gone or not (yet) running."""


def _picklable(exc: BaseException) -> BaseException:
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - an exception type that does not pickle: keep its text
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _serve(conn, config: RobotConfig, log_level: int) -> None:
    """The child: build the planner, then answer ``("plan", inputs)`` and ``("reset",)`` until
    ``None`` or the parent's end closes."""
    # Ctrl-C, systemd's stop (KillSignal=SIGINT) and the re-arm signal (SIGUSR1) reach every
    # process of the unit: they are the parent's to handle (it brakes first, then closes this).
    for sig in (signal.SIGINT, signal.SIGUSR1):
        signal.signal(sig, signal.SIG_IGN)
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(name)s [plan process]: %(message)s")
    from .planner import Planner, build_controller

    try:
        controller, session = build_controller(config)
        planner = Planner(config, controller)
    except BaseException as exc:  # noqa: BLE001 - handed to the parent, which raises it
        conn.send(("error", _picklable(exc), time.process_time()))
        return
    conn.send(("ready", session.provider if session is not None else None, time.process_time()))
    busy_wait = config.control.plan_busy_wait
    while True:
        try:
            # control.plan_busy_wait: poll without sleeping (even a zero sleep halts the core for the
            # timer slack); each poll is a select() that drops the interpreter lock, so the
            # prefetch threads still get it.
            while busy_wait and not conn.poll():
                pass
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        if msg[0] == "reset":
            planner.reset()
            continue
        try:
            res = planner.compute(msg[1])
        except Exception as exc:  # noqa: BLE001 - a failing plan is the parent's cycle error
            conn.send(("error", _picklable(exc), time.process_time()))
        else:
            conn.send(("ok", replace(res, control=None), time.process_time()))  # the rollouts stay here


def start_planner(config: RobotConfig):
    """The configured planner and the sampler's execution provider (None: no model): an
    :class:`onboard.planner.Planner` in this process, or with ``control.plan_process`` a
    :class:`PlanProcess` (same interface; close it when done). Raises what
    :func:`onboard.planner.build_controller` raises, also from the child. It lives here, not in
    :mod:`onboard.planner`, so that the planner never imports the process that runs it."""
    if config.control.plan_process:
        proc = PlanProcess(config)
        return proc, proc.provider
    from .planner import Planner, build_controller

    controller, session = build_controller(config)
    return Planner(config, controller), (session.provider if session else None)


class PlanProcess:
    """See the module docstring. ``start_timeout_s``: how long the child may take to import and
    build its controller (seconds on a slow machine; minutes when TensorRT builds its first engine,
    as the unit's ``TimeoutStartSec=900``); ``restart_after_s``: the least time between
    two starts of a new child after one died."""

    def __init__(self, config: RobotConfig, start_timeout_s: float = 900.0, restart_after_s: float = 2.0):
        self.config = config
        self.start_timeout_s = float(start_timeout_s)
        self.restart_after_s = float(restart_after_s)
        self.provider: str | None = None
        self.restarts = 0
        self._send_lock = threading.Lock()  # reset() (event loop) and compute() (the plan thread) both send
        self._recv_lock = threading.Lock()
        self._conn: Connection | None = None
        self._proc: BaseProcess | None = None
        self._closed = False
        self._restarting: threading.Thread | None = None
        self._last_start = -float("inf")
        self._cpu_s: dict[int, float] = {}  # per child (pid): its CPU time at its last answer
        self._start()

    # -- the child ------------------------------------------------------------------------------------

    def _start(self) -> None:
        """Start a child and wait until it has built its controller; raises what it raised."""
        self._last_start = time.monotonic()
        ctx = mp.get_context("spawn")  # never fork a process that runs threads and onnxruntime
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_serve, args=(child, self.config, logging.getLogger().getEffectiveLevel()), name="cfu-plan", daemon=True)
        proc.start()
        child.close()
        try:
            if not parent.poll(self.start_timeout_s):
                raise PlanProcessError(f"the planner process did not start within {self.start_timeout_s:g} s")
            kind, payload, *cpu_s = parent.recv()
        except (EOFError, OSError) as exc:
            proc.join(5.0)
            raise PlanProcessError(f"the planner process exited while starting (exit code {proc.exitcode})") from exc
        except BaseException:
            proc.kill()
            raise
        if kind == "error":
            proc.join(5.0)
            raise payload
        self._conn, self._proc, self.provider = parent, proc, payload
        assert proc.pid is not None  # started
        self._cpu_s[proc.pid] = cpu_s[0]
        log.info("planner process %d ready (%s)", proc.pid, payload or "no model")

    def _restart_in_background(self) -> None:
        if self._closed or (self._restarting is not None and self._restarting.is_alive()):
            return
        if time.monotonic() - self._last_start < self.restart_after_s:
            return

        def run():
            try:
                self._start()
                self.restarts += 1
            except BaseException as exc:  # noqa: BLE001 - tried again on a later plan
                log.error("planner process did not restart: %s", exc)

        self._restarting = threading.Thread(target=run, name="plan-restart", daemon=True)
        self._restarting.start()

    def _drop_child(self, conn) -> None:
        """Forget a child that is gone (closing our end of its pipe) and start a new one."""
        if conn is not None:
            conn.close()
        self._conn = self._proc = None
        self._restart_in_background()

    def cpu_time_s(self) -> float:
        """CPU seconds the planner processes have used, as of their last answers."""
        return float(sum(self._cpu_s.values()))

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    # -- the planner's interface --------------------------------------------------------------------

    def compute(self, inputs):
        """The plan for ``inputs`` (blocks until the child answers; run it off the event loop)."""
        with self._recv_lock:
            conn, proc = self._conn, self._proc
            if conn is None or proc is None or not proc.is_alive():  # (the two are set together)
                code = None if proc is None else proc.exitcode
                self._drop_child(conn)
                raise PlanProcessError(f"the planner process is not running (exit code {code}); restarting")
            assert proc.pid is not None  # alive
            try:
                with self._send_lock:
                    conn.send(("plan", replace(inputs, record={})))
                kind, payload, cpu_s = conn.recv()
                self._cpu_s[proc.pid] = cpu_s
            except (EOFError, OSError) as exc:
                proc.join(1.0)
                self._drop_child(conn)
                raise PlanProcessError(f"the planner process died during a plan (exit code {proc.exitcode}); restarting") from exc
        if kind == "error":
            raise payload
        return payload

    def reset(self) -> None:
        """Forget the previous plan (taken after the plan in flight, if any)."""
        conn = self._conn
        if conn is None:
            return
        try:
            with self._send_lock:
                conn.send(("reset",))
        except OSError:
            pass  # the next plan finds the child gone

    #: how long close() waits for the child to exit on its own before it kills it
    CLOSE_WAIT_S = 0.5

    def close(self) -> None:
        """Stop the child (it also exits on its own when this process's end of the pipe closes).
        A child in the middle of a plan is killed at once: a hung plan never answers, and the
        parent's exit after SIGINT/SIGTERM must not wait for it (the brake is already out); an idle
        one gets :attr:`CLOSE_WAIT_S` to exit, then is killed. Bounded: about 2 x CLOSE_WAIT_S."""
        self._closed = True
        conn, proc = self._conn, self._proc
        self._conn = self._proc = None
        planning = self._recv_lock.locked()  # a plan thread waits for the child's answer
        if conn is not None and not planning:
            try:
                with self._send_lock:
                    conn.send(None)
            except OSError:
                pass
        if proc is not None:
            if not planning:
                proc.join(self.CLOSE_WAIT_S)
            if proc.is_alive():
                if planning:
                    log.warning("planner process %d is in the middle of a plan: killed", proc.pid)
                proc.kill()
                proc.join(self.CLOSE_WAIT_S)
        if conn is not None:
            conn.close()
