"""The real-time simulator's world, in its own process: plant, people, fake LiDAR, Vicon and ECU.

:func:`onboard.sim.run_sim` starts it (:class:`WorldProcess`: ``python -m onboard.sim_world``, a
fresh interpreter, so the world's threads never hold the robot's GIL and the runtime's cycle in the
simulator costs what the benchmark measures). The robot sees the world only through the interfaces
it has on the robot: the fake RPLIDAR S2 on a pseudo-terminal (the driver opens its link), the fake
Vicon's UDP datagrams on loopback, and the fake VESC on a CAN cable between the two processes
(:class:`onboard.sim_can.SimCanBus`: python-can's bus API, SocketCAN's frame bytes). Both processes
read the same clock (``time.monotonic``, CLOCK_MONOTONIC is system-wide).

A connection (a socket pair, fd passed to the child) carries only the simulator's own business, none
of it seen by the runtime: the world's description, start, the people's clock (started with the first
control cycle), snapshots for tests, events that end the run (a collision, a contact with the robot
moving), stop, and at the end what only the world knows (the true path, contacts, people's frames,
the ECU's and LiDAR's last state), for ``summary.json`` and the report. The world stops when told,
or when the robot's process is gone (end of file on the connection); it runs in its own session, so
a terminal's Ctrl-C reaches only the robot, which brakes with the world still running and then
stops it. A world that dies is a sensor loss to the robot: the LiDAR's link and the poses go quiet
and the VESC stops answering, and the runtime's fault handling brakes.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import os
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from cfu import jit
from cfu.costs import FootprintSpec
from cfu.crowd import Contact, ContactMonitor, Crowd, RobotState, cast_discs, make_crowd
from cfu.maps import OccupancyGrid, load_map
from cfu.perception import LidarSpec, compose_pose, simulate_scan
from cfu.plant import ActuatorInput, Plant
from drivers._util import name_os_thread

from .config import RobotConfig

__all__ = ["LocalWorld", "WorldError", "WorldProcess", "WorldSpec", "WorldTruth", "actuator_config"]

log = logging.getLogger(__name__)


class _People:
    """The real-time sim's people: stepped and checked in the plant thread, seen by the LiDAR's.

    The crowd's own arrays must not be read while it steps (a replay swaps its ids, positions and
    radii one after the other; the generator re-enters people in place), so only the plant thread
    touches the crowd, and after each step it publishes copies of the positions and radii as one
    tuple, swapped in whole: :meth:`seen` is what the fake LiDAR's thread reads.

    Args:
        crowd: the people, in the map frame.
        footprint: the robot's rectangle (contacts, and what reactive people avoid).
        frame_every_s: how often [s] the positions are kept for the plot.
    """

    def __init__(self, crowd: Crowd, footprint: FootprintSpec, frame_every_s: float = 0.1):
        self.crowd, self.footprint, self.frame_every_s = crowd, footprint, frame_every_s
        self.contacts = ContactMonitor(footprint)
        self.started = threading.Event()  # the people's clock runs from the first control cycle
        self.t_s = 0.0  # the people's time [s] (a track file's world time; contacts are stamped with it)
        self._steps = 0  # plant steps since started: t_s = steps * dt, no float drift over a long run
        self.stopped_s = 0.0  # plant time at |v| <= 0.1 m/s
        self.ended: Contact | None = None  # the contact with the robot moving that ended the run
        self.frames: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []  # (t, ids, positions, radii)
        self._next_frame_s = 0.0
        self._seen = (np.array(crowd.positions), np.array(crowd.radii))

    def seen(self) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (P, 2) [m], radii (P,) [m])`` after the last step; never changed after."""
        return self._seen

    def step(self, dt_s: float, plant: Plant) -> None:
        """Before the plant's step: the people move ``dt_s`` (once started), seeing the plant as it is."""
        if not self.started.is_set():
            return
        x, y, th, v = plant.state()
        self.crowd.step(self.t_s, dt_s, RobotState((x, y, th), v, self.footprint))
        self._steps += 1
        self.t_s = self._steps * dt_s
        c = self.crowd
        self._seen = (np.array(c.positions), np.array(c.radii))
        if self.t_s + 1e-9 >= self._next_frame_s:
            self._next_frame_s += self.frame_every_s
            self.frames.append((self.t_s, np.array(c.ids), self._seen[0], self._seen[1]))

    def check(self, dt_s: float, plant: Plant) -> bool:
        """After the plant's step: contacts with it; True when one happened with the robot moving."""
        x, y, th, v = plant.state()
        if abs(v) <= self.contacts.moving_speed_mps:
            self.stopped_s += dt_s
        onsets = self.contacts.update(self.t_s, (x, y, th), (v * math.cos(th), v * math.sin(th)), self.crowd)
        for contact in onsets:
            log.info("contact at %.2f s with person %d: robot %.2f m/s (%s closed the gap)", contact.t_s, contact.person_id,
                     contact.robot_speed_mps, contact.closer)
            if contact.robot_moving and self.ended is None:
                self.ended = contact
        return self.ended is not None

    def to_dict(self) -> dict:
        return {**self.contacts.to_dict(), "stopped_s": round(self.stopped_s, 3)}


def _people(config: RobotConfig, grid: OccupancyGrid) -> _People | None:
    """``sim.crowd``'s people, or None when it names nobody (no track file, density 0)."""
    crowd = config.sim.crowd
    if not crowd.active:
        return None
    return _People(make_crowd(crowd, grid), config.control.mpc.cost.footprint)


class _PlantThread:
    """Steps the plant on the wall clock with what the fake ECU decoded (the VESC's STATUS at 50 Hz),
    and the people with it; after a contact with the robot moving, the world stands still (the run
    ends there, as lockstep's does).

    The world follows the clock, not this thread's schedule: :meth:`advance_to` steps the plant up
    to a time in ``dt`` steps, from this thread every ``dt`` and from the fake sensors before they
    read the world (:meth:`pose_at`), so a stall of any thread (two busy loops beside the robot
    starve them for 0.1-0.3 s) neither freezes the car in the world while the clock goes on (which
    the cross-checks rightly read as a pose that stands while the wheels turn) nor lets a late
    sensor see the world of a later time: a revolution is cast from the pose of its own time
    (:attr:`drivers.rplidar.fake.FakeS2Device.revolution_t_s`), as a real sensor measures in real
    time whatever its host does."""

    HISTORY_S = 2.0  # the poses kept for the sensors that read the world late
    MAX_CATCH_UP_S = 0.5  # the longest stall made up for at once (the steps of one call are bounded)

    def __init__(self, plant: Plant, ecu, rate_hz: float, people: _People | None = None, clock: Callable[[], float] = time.monotonic):
        self.plant, self.ecu, self.dt, self.people, self.clock = plant, ecu, 1.0 / rate_hz, people, clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-plant", daemon=True)
        self._lock = threading.RLock()
        self._t: float | None = None  # the clock's time the plant is at (None: not started)
        self._steps = 0
        self._status_every = max(1, int(round(0.02 / self.dt)))
        self._history: collections.deque[tuple[float, float, float, float]] = collections.deque()
        self.catch_up_steps = 0  # steps taken after a stall, beyond one per wake-up (diagnostics)
        self.lost_s = 0.0  # world time dropped after stalls longer than MAX_CATCH_UP_S

    def start(self) -> _PlantThread:
        with self._lock:
            self._t = self.clock()
            self._history.append((self._t, *self.plant.pose()))
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def advance_to(self, t_s: float) -> None:
        """Step the world (ECU, people, plant, STATUS every 20 ms) up to ``t_s`` on the clock."""
        with self._lock:
            if self._t is None:
                return
            taken = 0
            if t_s - self._t > self.MAX_CATCH_UP_S:  # longer stalls: that time is lost (a bounded burst of steps)
                self.lost_s += t_s - self._t - self.MAX_CATCH_UP_S
                self._t = t_s - self.MAX_CATCH_UP_S
            while self._t + self.dt <= t_s:
                self._t += self.dt
                e = self.ecu.poll(self._t)
                people = self.people
                if people is None or people.ended is None:
                    if people is not None:
                        people.step(self.dt, self.plant)
                    self.plant.step(self.dt, ActuatorInput(e.steer_rad, e.speed_mps, e.accel_mps2, e.braking, e.throttle_released))
                    if people is not None:
                        people.check(self.dt, self.plant)
                self._steps += 1
                taken += 1
                if self._steps % self._status_every == 0:
                    try:
                        self.ecu.send_status(self.plant.v)
                    except Exception:  # noqa: BLE001 - a protocol without STATUS frames
                        pass
                self._history.append((self._t, *self.plant.pose()))
            while len(self._history) > 2 and self._history[1][0] < self._t - self.HISTORY_S:
                self._history.popleft()
            self.catch_up_steps += max(0, taken - 1)

    def pose_at(self, t_s: float) -> tuple[float, float, float]:
        """The plant's pose at ``t_s`` on the clock (stepped there first when it lies ahead;
        interpolated between steps; the oldest kept pose before the history)."""
        with self._lock:
            if self._t is None:
                return self.plant.pose()
            self.advance_to(t_s)
            h = self._history
            if t_s >= h[-1][0]:
                return h[-1][1:]
            i = bisect.bisect_right(h, t_s, key=lambda r: r[0])
            if i == 0:
                return h[0][1:]
            a, b = h[i - 1], h[i]
            f = (t_s - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 1.0
            dth = (b[3] - a[3] + math.pi) % (2.0 * math.pi) - math.pi
            return a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2]), a[3] + f * dth

    def _run(self) -> None:
        name_os_thread()
        while not self._stop.is_set():
            self.advance_to(self.clock())
            self._stop.wait(self.dt)


def actuator_config(config: RobotConfig):
    """The actuator's configuration in the simulator (the robot's and the fake ECU's): the VESC's
    timeout is ``sim.ecu_timeout_s``."""
    act = config.actuator.actuator
    return replace(act, vesc=replace(act.vesc, timeout_s=config.sim.ecu_timeout_s))


class WorldError(RuntimeError):
    """The world's process did not start, or did not answer."""


@dataclass(frozen=True)
class WorldSpec:
    """What the world's process builds (pickled to it).

    Args:
        config: the simulator's configuration (``sim``, the LiDAR's mount, the vehicle, the footprint).
        world_path: the world map.
        lidar_link: where the fake S2 links its pseudo-terminal (the robot's ``lidar.driver.port``).
        vicon_port: the robot's Vicon receiver's UDP port on 127.0.0.1.
        can_path / can_peer: the world's end of the CAN cable, and the robot's.
        log_level: the robot's logging level.
    """

    config: RobotConfig
    world_path: str
    lidar_link: str
    vicon_port: int
    can_path: str
    can_peer: str
    log_level: int = logging.INFO


@dataclass
class WorldTruth:
    """What only the world knows, sent back at its end: the plant's attributes the report reads
    (:meth:`pose`, ``trajectory``, ``collided``, ``distance_m``), the people's record, and the fakes'
    last state (what the tests check: the ECU braked, the LiDAR was told to stop)."""

    final_pose: tuple[float, float, float]
    trajectory: list = field(default_factory=list)  # (t, x, y, theta, v) per plant step
    collided: bool = False
    distance_m: float = 0.0
    people: dict | None = None
    crowd_frames: list = field(default_factory=list)  # (t, ids, positions, radii) every 0.1 s
    ecu: object = None  # drivers.can.EcuState
    lidar_commands: list[int] = field(default_factory=list)
    motor_rpm: int | None = None
    pid: int = 0
    lost_s: float = 0.0  # world time dropped after stalls of the plant thread (_PlantThread.lost_s)

    def pose(self) -> tuple[float, float, float]:
        return self.final_pose


class _World:
    """The world's objects in its process (built from a :class:`WorldSpec`)."""

    def __init__(self, spec: WorldSpec):
        from drivers.can import FakeEcu
        from drivers.rplidar import FakeS2
        from drivers.vicon import FakeViconSender

        from .sim_can import SimCanBus

        config = spec.config
        sim = config.sim
        if jit.enabled():  # the fake S2's ray march, compiled before the first revolution is due
            from cfu.kernels.raycast import warm_up

            warm_up()
        grid, _ = load_map(Path(spec.world_path), sim.world_cell_size_m or None)
        mount = np.array([config.lidar.mount.x_m, config.lidar.mount.y_m, config.lidar.mount.yaw_rad])
        self.bus = SimCanBus(spec.can_path, spec.can_peer)
        self.ecu = FakeEcu(self.bus, actuator_config(config), timeout_s=sim.ecu_timeout_s)
        self.plant = Plant(grid, sim.start_pose, config.plant_vehicle, config.control.mpc.cost.footprint.points(), sim.plant)
        self.people = _people(config, grid)
        self.plant_thread = _PlantThread(self.plant, self.ecu, sim.plant_rate_hz, self.people)
        spec_lidar = LidarSpec(n_beams=sim.lidar_points_per_rev, max_range_m=sim.lidar_max_range_m, range_noise_std_m=sim.lidar_noise_m)
        rng = np.random.default_rng(config.control.seed)
        people, plant_thread = self.people, self.plant_thread

        def ranges() -> np.ndarray:
            t = self.lidar.revolution_t_s  # the revolution's own time (the device may run late)
            sensor = compose_pose(np.array(plant_thread.pose_at(time.monotonic() if t is None else t)), mount)
            r = simulate_scan(grid, sensor, spec_lidar, rng).ranges_m
            if people is not None:
                centres, radii = people.seen()
                if len(radii):
                    r = cast_discs(sensor[:2], sensor[2] + spec_lidar.angles_rad, centres, radii, r, spec_lidar.max_range_m)
            return r

        def vicon_pose():
            x, y, th = plant_thread.pose_at(time.monotonic())
            n = sim.vicon_noise_m
            return (x + rng.normal(0, n), y + rng.normal(0, n), th + rng.normal(0, n))

        self.lidar = FakeS2(ranges, points_per_rev=sim.lidar_points_per_rev, rate_hz=10.0, link_path=spec.lidar_link,
                            max_distance_m=sim.lidar_max_range_m)
        self.sender = FakeViconSender("127.0.0.1", spec.vicon_port, vicon_pose, rate_hz=sim.vicon_rate_hz, object_name=config.pose.vicon.object_name)
        self._started = self._closed = False

    def start(self) -> None:
        self.lidar.start()
        self.sender.start()
        self.plant_thread.start()
        self._started = True

    def snapshot(self) -> dict:
        """The world now (for tests, while the robot runs)."""
        return {"pose": self.plant_thread.pose_at(time.monotonic()), "collided": self.plant.collided, "ecu": self.ecu.state,
                "lidar_commands": self.lidar.commands(), "motor_rpm": self.lidar.motor_rpm, "pid": os.getpid()}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.sender.close()
        if self._started:
            self.plant_thread.stop()
        self.lidar.close()
        self.bus.shutdown()

    def truth(self) -> WorldTruth:
        p, people = self.plant, self.people
        return WorldTruth(p.pose(), list(p.trajectory), p.collided, p.distance_m, None if people is None else people.to_dict(),
                          [] if people is None else people.frames, self.ecu.state, self.lidar.commands(), self.lidar.motor_rpm,
                          os.getpid(), self.plant_thread.lost_s)

    def serve(self, conn: Connection) -> None:
        """Answer the robot's process until it says stop (or is gone); tell it once what ends the run."""
        told: set[str] = set()
        while True:
            for event, now in (("collided", self.plant.collided), ("contact", self.people is not None and self.people.ended is not None)):
                if now and event not in told:
                    told.add(event)
                    conn.send(("event", event))
            if not conn.poll(0.01):
                continue
            try:
                kind, *args = conn.recv()
            except EOFError:  # the robot's process is gone
                log.info("the robot's process is gone: the world stops")
                return
            if kind == "start":
                self.start()
                conn.send(("started",))
            elif kind == "people":
                if self.people is not None:
                    self.people.started.set()
            elif kind == "snapshot":
                conn.send(("snapshot", self.snapshot()))
            elif kind == "stop":
                time.sleep(args[0])  # the plant coasts to a stop under the brake
                self.close()
                conn.send(("truth", self.truth()))
                return


def main(argv: list[str] | None = None) -> int:
    """``python -m onboard.sim_world FD``: the world on the connection at file descriptor FD."""
    argv = sys.argv[1:] if argv is None else argv
    threading.current_thread().name = "sim-world"  # every thread of the world is a fake-* or sim-* one (scripts/slowdown.sh robot-quota)
    name_os_thread()
    conn = Connection(int(argv[0]))
    _, spec = conn.recv()
    logging.basicConfig(level=spec.log_level, format="%(asctime)s %(levelname)s [sim-world] %(name)s: %(message)s")
    try:
        world = _World(spec)
    except Exception as exc:  # noqa: BLE001 - told to the robot's process, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
        return 1
    conn.send(("ready", os.getpid()))
    try:
        world.serve(conn)
    finally:
        world.close()
    return 0


class WorldProcess:
    """The robot's handle on the world's process (:func:`main`): started with the process, ready
    when the constructor returns (the CAN cable's world end bound, the fakes built); :meth:`start`
    starts the fakes and the plant, :meth:`stop` ends it and returns its :class:`WorldTruth`.

    Args:
        spec: what the world builds.
        start_timeout_s: how long it may take to import and build.
    """

    def __init__(self, spec: WorldSpec, start_timeout_s: float = 60.0):
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # this checkout's packages, as the robot's process runs them
        env["PYTHONPATH"] = os.pathsep.join([root, *filter(None, [env.get("PYTHONPATH")])])
        self.proc = subprocess.Popen([sys.executable, "-m", "onboard.sim_world", str(theirs.fileno())], pass_fds=(theirs.fileno(),),
                                     env=env, start_new_session=True)
        theirs.close()
        self._conn = Connection(ours.detach())
        self.collided = False  # the plant hit an obstacle
        self.contact = False  # a contact with the robot moving
        self.truth: WorldTruth | None = None
        try:
            self._conn.send(("spec", spec))
            kind, payload = self._expect(("ready", "error"), start_timeout_s, "start")
        except BaseException:
            self.kill(grace_s=0.0)
            raise
        if kind == "error":
            self.kill()
            raise WorldError(f"the simulated world did not start: {payload}")
        self.pid: int = payload
        log.info("simulated world: process %d", self.pid)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def _expect(self, kinds: tuple[str, ...], timeout_s: float, what: str) -> tuple:
        """The next message of one of ``kinds`` (events on the way are noted)."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            try:
                if left <= 0 or not self._conn.poll(left):
                    raise WorldError(f"the simulated world did not answer {what} within {timeout_s:g} s")
                msg = self._conn.recv()
            except (EOFError, OSError) as exc:
                raise WorldError(f"the simulated world exited (code {self.proc.wait(5.0)}) before answering {what}") from exc
            if msg[0] in kinds:
                return tuple(msg) if len(msg) > 1 else (msg[0], None)
            self._note(msg)

    def _note(self, msg: tuple) -> None:
        if msg[0] == "event":
            setattr(self, msg[1], True)

    def poll_events(self) -> None:
        """Note the events the world sent (non-blocking; nothing when it is gone)."""
        try:
            while self._conn.poll(0):
                self._note(self._conn.recv())
        except (EOFError, OSError):
            pass

    def start(self, timeout_s: float = 10.0) -> None:
        self._conn.send(("start",))
        self._expect(("started",), timeout_s, "start")

    def start_people(self) -> None:
        """The people's clock starts (the first control cycle)."""
        try:
            self._conn.send(("people",))
        except OSError:
            pass  # a world that is gone: the robot's faults say so

    def snapshot(self, timeout_s: float = 2.0) -> dict:
        """The world now: pose, collided, the ECU's state, the LiDAR's commands, the pid (tests)."""
        self._conn.send(("snapshot",))
        return self._expect(("snapshot",), timeout_s, "a snapshot")[1]

    def stop(self, coast_s: float = 0.2, timeout_s: float = 10.0) -> WorldTruth | None:
        """Let the plant coast ``coast_s`` under the brake, end the world, and return what it knew
        (None when it had died: its truth is lost)."""
        try:
            if self.alive:
                self._conn.send(("stop", coast_s))
                self.truth = self._expect(("truth",), timeout_s, "stop")[1]
        except (WorldError, OSError) as exc:
            log.error("simulated world: %s", exc)
        finally:
            self.kill()
        return self.truth

    def kill(self, grace_s: float = 5.0) -> None:
        """End the process (waited for ``grace_s``, then killed) and close the connection."""
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._conn.close()


class LocalWorld:
    """The world in the robot's process (``run_sim(world_process=False)``), with
    :class:`WorldProcess`'s interface: for the benchmarks that inject faults into the fakes or read
    the plant as it moves (:attr:`objects`). The robot still reaches it only through its interfaces,
    but the fakes' threads share its interpreter lock, so its timings are not the robot's."""

    def __init__(self, spec: WorldSpec):
        self.world = _World(spec)
        self.pid = os.getpid()
        self.alive = True
        self.truth: WorldTruth | None = None

    @property
    def objects(self) -> dict:
        """The fakes and the plant: ``plant``, ``ecu``, ``lidar``, ``vicon``, ``people``."""
        w = self.world
        return {"plant": w.plant, "ecu": w.ecu, "lidar": w.lidar, "vicon": w.sender, "people": w.people}

    @property
    def collided(self) -> bool:
        return self.world.plant.collided

    @property
    def contact(self) -> bool:
        return self.world.people is not None and self.world.people.ended is not None

    def poll_events(self) -> None:
        """Nothing to receive: :attr:`collided` and :attr:`contact` read the world."""

    def start(self) -> None:
        self.world.start()

    def start_people(self) -> None:
        if self.world.people is not None:
            self.world.people.started.set()

    def snapshot(self) -> dict:
        return self.world.snapshot()

    def stop(self, coast_s: float = 0.2) -> WorldTruth:
        time.sleep(coast_s)  # the plant coasts to a stop under the brake
        self.world.close()
        self.truth = self.world.truth()
        return self.truth


if __name__ == "__main__":  # run as the package's module, so what it pickles is onboard.sim_world's (not __main__'s)
    from onboard import sim_world

    sys.exit(sim_world.main())
