"""The simulated robot: the real runtime against the in-package fakes, closing the loop here.

Real time (:func:`run_sim`, the README's main job):

* LiDAR: :class:`drivers.rplidar.FakeS2` on a pseudo-terminal, fed by ray casting in the world
  map from the plant's current pose (through the mounting transform), read by the real driver.
* Pose: :class:`drivers.vicon.FakeViconSender` over loopback UDP into the real receiver.
* Actuation: the real actuator on python-can's virtual bus into :class:`drivers.can.FakeEcu`,
  whose decoded commands drive the plant (:class:`cfu.plant.Plant`) stepped by a thread at
  ``sim.plant_rate_hz`` on the wall clock.
* People (``sim.crowd``: a track file replayed, or the social force generator): stepped in the
  plant thread at the plant rate (reactive people see the plant's pose and speed), ray-cast into
  the fake S2's ranges (:func:`cfu.crowd.cast_discs`) and checked against the footprint after every
  plant step (:class:`cfu.crowd.ContactMonitor`). Their clock starts with the first control cycle
  (after the warm-up, lockstep's t = 0), so a track file meets the robot as it does in lockstep. A
  contact with the robot moving (> 0.1 m/s) ends the run like a collision (``outcome`` "contact"),
  one with the robot at rest is counted and the run goes on.

Nothing in the runtime knows it is simulated: only the configuration's port, address and
channel differ. Simulated time (:func:`run_lockstep`, ``cfu-onboard --sim --lockstep``) drives the
same plant, codecs and control core without a clock (``onboard.lockstep``). Either serves the live
view (``live:``, ``--live``: :mod:`onboard.live`) from its run log's records. Both write
``run.mcap`` (the run log: scans, poses, commands, rollouts; :mod:`onboard.runlog`),
``summary.json`` and the report (``onboard.report``: ``report.png``, ``report.csv``,
``report.json``) into the run folder.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import json
import logging
import math
import shutil
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cfu.costs import FootprintSpec
from cfu.crowd import Contact, ContactMonitor, Crowd, RobotState, cast_discs, make_crowd
from cfu.maps import OccupancyGrid, load_map
from cfu.mission import Mission
from cfu.perception import LidarSpec, compose_pose, simulate_scan
from cfu.plant import ActuatorInput, Plant
from drivers._util import name_os_thread

from .config import RobotConfig
from .core import ControlCore
from .planner import build_controller
from .planproc import start_planner
from .runtime import RunLog, RunResult, RunSummary, Runtime
from .sdnotify import Notifier

__all__ = ["SimResult", "SimWorld", "load_world", "run_sim", "run_lockstep", "sim_config"]

log = logging.getLogger(__name__)
REPO = Path(__file__).resolve().parents[1]


@dataclass
class SimWorld:
    grid: OccupancyGrid
    path: Path
    mission: Mission
    planner: object | None = None  # the global planner on control.map, when one is configured

    def replanner(self):
        """``(pose, obstacle points, goal) -> route`` on the configured map, or None."""
        if self.planner is None:
            return None
        from .commands import replan_route

        planner, mission = self.planner, self.mission

        def replan(pose, obstacles, goal):
            target = tuple(goal) if mission.goal_yaw is None else (*goal, mission.goal_yaw)
            return replan_route(planner, pose, target, obstacles)

        return replan


def sim_config(config: RobotConfig) -> RobotConfig:
    """The configuration the simulator runs: automatic arming (a simulated robot has no operator)."""
    return replace(config, safety=replace(config.safety, auto_rearm=True, arm_on_start=True))


def load_world(config: RobotConfig, goal_xy: tuple[float, float] | None = None, route_xy=None) -> SimWorld:
    """The world map, and the mission: the goal (argument, ``control.goal_xy_m`` or ``sim.goal_xy_m``)
    and the route (argument, ``control.route_xy_m``, or the global planner on the world when
    ``control.map`` names it). A start or goal inside an obstacle is refused (ValueError)."""
    from cfu.planning import GlobalPlanner
    from cfu.plant import footprint_collides

    sim = config.sim
    path = _resolve(sim.world, "sim.world")
    grid, _ = load_map(path, sim.world_cell_size_m or None)
    ctl = config.control
    goal = tuple(goal_xy or ctl.goal_xy_m or sim.goal_xy_m)
    if footprint_collides(grid, sim.start_pose, ctl.mpc.cost.footprint.points()):
        raise ValueError(f"sim.start_pose {tuple(sim.start_pose)}: the robot's footprint is in an obstacle of {path.name}")
    GlobalPlanner(grid, replace(ctl.planner, inflation_m=0.0)).check_free(goal, "goal")
    planner = None
    if ctl.map:  # the robot's map (may differ from the world: obstacles it does not know)
        map_path = _resolve(ctl.map, "control.map")
        planner = GlobalPlanner(grid if map_path == path else load_map(map_path, ctl.map_cell_size_m or None)[0], ctl.planner)
    route = route_xy if route_xy is not None else ctl.route_xy_m
    if route is None and planner is not None:
        try:  # from the start pose, heading included
            route = planner.plan(tuple(sim.start_pose), goal).waypoints
        except ValueError as exc:  # e.g. facing a wall too close to turn: the navigator backs up, then re-plans
            log.warning("no route from the start pose (%s): starting towards the goal", exc)
    return SimWorld(grid, path, Mission(goal, route, ctl.mission), planner)


def _resolve(name: str, key: str) -> Path:
    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = REPO / path
    if not path.exists():
        raise FileNotFoundError(f"{key}: {name} not found")
    return path


#: A real-time run's result (the one result type of both simulators).
SimResult = RunResult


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


def _free_can_channel() -> str:
    return f"cfu-sim-{uuid.uuid4().hex[:8]}"


def _run_log(config: RobotConfig, run_dir: Path) -> RunLog:
    lg = config.log
    return RunLog.for_config(run_dir, lg)


def _start_live(config: RobotConfig, run_log: RunLog):
    """The live view (``live:``, ``--live``) on the run log's records, or None."""
    from .live import start_live

    return start_live(config.live, run_log)


def _wait_for_viewer(config: RobotConfig, live) -> None:
    """``live.wait_for_viewer_s``: the simulated run starts once a viewer looks (or the time is up)."""
    wait = config.live.wait_for_viewer_s
    if live is None or wait <= 0:
        return
    log.info("live view %s: waiting up to %.0f s for a viewer (live.wait_for_viewer_s)", live.url, wait)
    if not live.wait_for_viewer(wait):
        log.warning("live view: no viewer within %.0f s; the run starts", wait)


async def run_sim(config: RobotConfig, run_dir: str | Path, goal_xy: tuple[float, float] | None = None, time_limit_s: float | None = None,
                  hooks=None, route_xy=None) -> RunResult:
    """Run the simulated robot in real time to the goal (or the time limit); ``hooks(runtime, world)``
    lets tests inject faults."""
    import can

    from drivers.can import FakeEcu, make_actuator
    from drivers.rplidar import FakeS2, RPLidarS2
    from drivers.vicon import FakeViconSender, ViconReceiver

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = sim_config(config)
    sim = config.sim
    world = load_world(config, goal_xy, route_xy)
    grid = world.grid
    mount = np.array([config.lidar.mount.x_m, config.lidar.mount.y_m, config.lidar.mount.yaw_rad])

    tmp = Path(tempfile.mkdtemp(prefix="cfu-sim-"))
    link = str(tmp / "rplidar")
    cfg = replace(config, lidar=replace(config.lidar, driver=replace(config.lidar.driver, port=link)))
    planner, provider = start_planner(cfg)  # refuses a mismatched model before anything starts

    mpc = config.control.mpc
    channel = _free_can_channel()
    ecu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    act_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    act_cfg = config.actuator.actuator
    act_cfg = replace(act_cfg, vesc=replace(act_cfg.vesc, timeout_s=sim.ecu_timeout_s))
    ecu = FakeEcu(ecu_bus, act_cfg, timeout_s=sim.ecu_timeout_s)
    plant = Plant(grid, sim.start_pose, config.plant_vehicle, mpc.cost.footprint.points(), sim.plant)
    people = _people(config, grid)
    plant_thread = _PlantThread(plant, ecu, sim.plant_rate_hz, people)
    lidar_spec = LidarSpec(n_beams=sim.lidar_points_per_rev, max_range_m=sim.lidar_max_range_m, range_noise_std_m=sim.lidar_noise_m)
    rng = np.random.default_rng(config.control.seed)

    def ranges() -> np.ndarray:
        t = fake_lidar.revolution_t_s  # the revolution's own time (the device may run late)
        sensor = compose_pose(np.array(plant_thread.pose_at(time.monotonic() if t is None else t)), mount)
        r = simulate_scan(grid, sensor, lidar_spec, rng).ranges_m
        if people is not None:
            centres, radii = people.seen()
            if len(radii):
                r = cast_discs(sensor[:2], sensor[2] + lidar_spec.angles_rad, centres, radii, r, lidar_spec.max_range_m)
        return r

    fake_lidar = FakeS2(ranges, points_per_rev=sim.lidar_points_per_rev, rate_hz=10.0, link_path=link, max_distance_m=sim.lidar_max_range_m)
    receiver = ViconReceiver(replace(config.pose.vicon, host="127.0.0.1", port=0))

    def vicon_pose():
        x, y, th = plant_thread.pose_at(time.monotonic())
        n = sim.vicon_noise_m
        return (x + rng.normal(0, n), y + rng.normal(0, n), th + rng.normal(0, n))

    actuator = make_actuator(act_cfg, act_bus)
    run_log = _run_log(cfg, run_dir)
    run_log.clock_s = time.monotonic  # the runtime's clock (Runtime sets it too)
    run_log.write("sim", provider=provider, plan_process=cfg.control.plan_process, start_pose=list(sim.start_pose), world=str(world.path))
    core = ControlCore(cfg, None, world.mission, planner=planner)
    runtime = Runtime(cfg, RPLidarS2(cfg.lidar.driver), receiver, actuator, core, Notifier(), run_log)
    runtime.replanner = world.replanner()
    sender = None
    summary = None
    t0 = time.monotonic()
    live = None
    try:
        live = _start_live(cfg, run_log)
        await asyncio.to_thread(_wait_for_viewer, cfg, live)
        fake_lidar.start()
        await receiver.start()
        address = receiver.local_address
        assert address is not None  # started
        host, port = address[:2]
        sender = FakeViconSender("127.0.0.1", port, vicon_pose, rate_hz=sim.vicon_rate_hz, object_name=cfg.pose.vicon.object_name)
        sender.start()
        plant_thread.start()

        def watch(rt, record):
            if people is not None:
                people.started.set()
                if people.ended is not None:
                    rt.summary.outcome = "contact"
                    rt.request_stop()
            if plant.collided:
                rt.request_stop()

        runtime.on_cycle = watch
        if hooks is not None:
            hooks(runtime, {"plant": plant, "ecu": ecu, "lidar": fake_lidar, "vicon": sender, "people": people, "live": live})
            hooked: Callable[[Runtime, dict], object] | None = runtime.on_cycle
            if hooked is not watch:  # a test's own hook: the world's watch still runs first
                runtime.on_cycle = lambda rt, record: (watch(rt, record), hooked and hooked(rt, record))
        summary = await runtime.run(time_limit_s=time_limit_s or sim.time_limit_s, install_signals=threading.current_thread() is threading.main_thread())
    finally:
        elapsed = time.monotonic() - t0
        if summary is None:  # failed before the runtime ran: it did not close these
            await receiver.stop()
            run_log.close()
        if sender is not None:
            sender.close()
        if live is not None:
            live.close()
        # Let the plant coast to a stop under the brake before stopping it.
        await asyncio.sleep(0.2)
        plant_thread.stop()
        fake_lidar.close()
        planner.close()
        actuator.close()
        for bus in (ecu_bus, act_bus):
            bus.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    if people is not None and people.ended is not None:
        summary.outcome = "contact"  # also when the run ended otherwise in the same cycle
    return _finish(cfg, world, plant, summary, elapsed, run_dir,
                   None if people is None else people.to_dict(), [] if people is None else people.frames)


def run_lockstep(config: RobotConfig, run_dir: str | Path, goal_xy=None, time_limit_s: float | None = None, route_xy=None,
                 compute_time_s=0.02, hooks=None) -> RunResult:
    """The simulated robot in simulated time (deterministic for a seed): ``onboard.lockstep``."""
    from .lockstep import LockstepSim

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = sim_config(config)
    world = load_world(config, goal_xy, route_xy)
    controller, _ = build_controller(config)
    run_log = _run_log(config, run_dir)
    run_log.write("sim", provider="lockstep", start_pose=list(config.sim.start_pose), world=str(world.path))
    sim = LockstepSim(config, controller, world.grid, world.mission, compute_time_s, run_log, hooks, replanner=world.replanner())
    live = None
    try:
        live = _start_live(config, run_log)
        _wait_for_viewer(config, live)
        res = sim.run(time_limit_s)
    finally:
        sim.close()
        if live is not None:
            live.close()
    return _finish(config, world, sim.plant, res.summary, res.time_s, run_dir, res.people, res.crowd_frames)


def _finish(config: RobotConfig, world: SimWorld, plant: Plant, summary: RunSummary, elapsed: float, run_dir: Path,
            people: dict | None = None, crowd_frames=()) -> RunResult:
    """summary.json and the report (``onboard.report``: report.png, .csv, .json); ``people`` and
    ``crowd_frames`` ((t, ids, positions, radii) every 0.1 s) when there were people."""
    goal = world.mission.goal
    x, y, _ = plant.pose()
    dist = math.hypot(goal[0] - x, goal[1] - y)
    traj = np.array(plant.trajectory) if plant.trajectory else np.zeros((0, 5))
    success = (not plant.collided) and dist <= config.control.goal_tolerance_m + 0.05 and summary.outcome == "arrived"
    result = RunResult(success, plant.collided, dist, elapsed, plant.distance_m, summary, people=people, run_dir=run_dir)
    (run_dir / "summary.json").write_text(json.dumps(result.to_dict(), indent=1))
    _plot(run_dir, world, traj, result, crowd_frames)
    return result


def _person_paths(crowd_frames, jump_m: float = 1.0) -> list[np.ndarray]:
    """The people's paths ``(n, 2)`` [m] over the frames ``(t, ids, positions, radii)``: one per
    person, cut where it jumps more than ``jump_m`` between frames (a generated person re-entering
    at its stream's start)."""
    by_person: dict[int, list] = {}
    for _, ids, positions, _ in crowd_frames:
        for pid, xy in zip(np.asarray(ids).tolist(), np.asarray(positions)):
            by_person.setdefault(pid, []).append(xy)
    paths = []
    for xy in by_person.values():
        xy = np.array(xy)
        cuts = np.flatnonzero(np.hypot(*np.diff(xy, axis=0).T) > jump_m) + 1
        paths += [p for p in np.split(xy, cuts) if len(p)]
    return paths


def _plot(run_dir: Path, world: SimWorld, traj: np.ndarray, result: RunResult, crowd_frames=()) -> None:
    """The run's report from its log (``cfu-onboard report``'s figure), with what only the
    simulator knows drawn over it: the world, the plant's true path, the people and their contacts."""
    from .report import ReportError, SimTruth, write_report

    s = result.summary
    headline = (f"{'success' if result.success else 'failure'}: {result.time_s:.1f} s, {result.path_length_m:.1f} m, "
                f"loop p50 {s.latency_ms_p50:.1f} / p99 {s.latency_ms_p99:.1f} ms, misses {s.deadline_misses}")
    contacts = []
    if result.people:
        p = result.people
        gap = "-" if p["min_gap_m"] is None else f"{p['min_gap_m']:.2f} m"
        headline += f"; people: {p['contact_count']} contacts ({p['contacts_robot_moving']} moving), min gap {gap}, stopped {p['stopped_s']:.1f} s"
        contacts = p["contacts"]
    truth = SimTruth(world.grid, traj, _person_paths(crowd_frames), contacts, headline)
    try:
        written = write_report(run_dir, run_dir, truth)
    except ReportError as exc:  # e.g. the run log could not be written (the run went on without one)
        log.warning("no report: %s", exc)
        return
    if "figure_missing" in written:
        log.info("no report figure: %s", written["figure_missing"])
