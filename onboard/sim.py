"""The simulated robot: the real runtime against the in-package fakes, closing the loop here.

Real time (:func:`run_sim`, the README's main job): the fake world runs in a process of its own
(:mod:`onboard.sim_world`, started and stopped here), so its threads never hold the robot's
interpreter lock and the runtime's cycle costs what it costs on the robot. The robot's process
reaches it only through the robot's interfaces:

* LiDAR: :class:`drivers.rplidar.FakeS2` on a pseudo-terminal, fed by ray casting in the world
  map from the plant's current pose (through the mounting transform), read by the real driver.
* Pose: :class:`drivers.vicon.FakeViconSender` over loopback UDP into the real receiver.
* Actuation: the real actuator on a CAN cable between the two processes
  (:class:`onboard.sim_can.SimCanBus`: python-can's bus, SocketCAN's frame bytes) into
  :class:`drivers.can.FakeEcu`, whose decoded commands drive the plant (:class:`cfu.plant.Plant`)
  stepped by a thread at ``sim.plant_rate_hz`` on the wall clock (both processes read the same
  monotonic clock).
* People (``sim.crowd``: a track file replayed, or the social force generator): stepped in the
  plant thread at the plant rate (reactive people see the plant's pose and speed), ray-cast into
  the fake S2's ranges (:func:`cfu.crowd.cast_discs`) and checked against the footprint after every
  plant step (:class:`cfu.crowd.ContactMonitor`). Their clock starts with the first control cycle
  (after the warm-up, lockstep's t = 0), so a track file meets the robot as it does in lockstep. A
  contact with the robot moving (> 0.1 m/s) ends the run like a collision (``outcome`` "contact"),
  one with the robot at rest is counted and the run goes on.

At the end the world sends back what only it knows (the true path, contacts, people, the fakes'
last state: :class:`onboard.sim_world.WorldTruth`) for ``summary.json`` and the report. A stop
signal reaches the robot, which brakes with the world still running and then stops it; a world
that dies is a sensor loss (the runtime brakes on its own) and ends the run a second later with
outcome "error".

Nothing in the runtime knows it is simulated: only the configuration's port, address and
channel differ. Simulated time (:func:`run_lockstep`, ``cfu-onboard --sim --lockstep``) drives the
same plant, codecs and control core without a clock, in one process (``onboard.lockstep``). Either
serves the live view (``live:``, ``--live``: :mod:`onboard.live`) from its run log's records. Both
write ``run.mcap`` (the run log: scans, poses, commands, rollouts; :mod:`onboard.runlog`),
``summary.json`` and the report (``onboard.report``: ``report.png``, ``report.csv``,
``report.json``) into the run folder.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cfu.maps import OccupancyGrid, load_map
from cfu.mission import Mission
from cfu.plant import Plant

from .config import RobotConfig
from .core import ControlCore
from .planner import build_controller
from .planproc import start_planner
from .runtime import RunLog, RunResult, RunSummary, Runtime
from .sdnotify import Notifier
from .sim_world import (
    LocalWorld,
    WorldProcess,
    WorldSpec,
    WorldTruth,
    _PlantThread,  # noqa: F401 - re-exported: where tests/test_thread_names.py looks for it
    actuator_config,
)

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
                  hooks=None, route_xy=None, world_process: bool = True) -> RunResult:
    """Run the simulated robot in real time to the goal (or the time limit), the world in its own
    process (:mod:`onboard.sim_world`), or in this one with ``world_process=False`` (for benchmarks
    that inject faults into the fakes: the robot's timings then include the world's);
    ``hooks(runtime, world)`` lets tests inject faults (``world``: ``{"process": the world's handle,
    "live": the live view or None}``, and in this process the fakes too: ``plant``, ``ecu``,
    ``lidar``, ``vicon``, ``people``)."""
    from drivers.can import make_actuator
    from drivers.rplidar import RPLidarS2
    from drivers.vicon import ViconReceiver

    from .sim_can import SimCanBus

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config = sim_config(config)
    sim = config.sim
    world = load_world(config, goal_xy, route_xy)

    tmp = Path(tempfile.mkdtemp(prefix="cfu-sim-"))
    link = str(tmp / "rplidar")
    cfg = replace(config, lidar=replace(config.lidar, driver=replace(config.lidar.driver, port=link)))
    act_bus = SimCanBus(str(tmp / "can-robot"), str(tmp / "can-world"))
    receiver = ViconReceiver(replace(config.pose.vicon, host="127.0.0.1", port=0))
    planner = run_log = live = summary = None
    process: WorldProcess | LocalWorld | None = None
    t0 = time.monotonic()
    try:
        planner, provider = start_planner(cfg)  # refuses a mismatched model before anything starts
        await receiver.start()
        address = receiver.local_address
        assert address is not None  # started
        spec = WorldSpec(config, str(world.path), link, int(address[1]), str(tmp / "can-world"), str(tmp / "can-robot"),
                         logging.getLogger().getEffectiveLevel())
        world_handle: WorldProcess | LocalWorld = await (asyncio.to_thread(WorldProcess, spec) if world_process else asyncio.to_thread(LocalWorld, spec))
        process = world_handle
        actuator = make_actuator(actuator_config(config), act_bus)
        run_log = _run_log(cfg, run_dir)
        run_log.clock_s = time.monotonic  # the runtime's clock (Runtime sets it too)
        run_log.write("sim", provider=provider, plan_process=cfg.control.plan_process, start_pose=list(sim.start_pose), world=str(world.path),
                      world_pid=world_handle.pid)
        core = ControlCore(cfg, None, world.mission, planner=planner)
        runtime = Runtime(cfg, RPLidarS2(cfg.lidar.driver), receiver, actuator, core, Notifier(), run_log)
        runtime.replanner = world.replanner()
        live = _start_live(cfg, run_log)
        await asyncio.to_thread(_wait_for_viewer, cfg, live)
        await asyncio.to_thread(world_handle.start)
        watch = _Watch(world_handle)
        runtime.on_cycle = watch
        if hooks is not None:
            hooks(runtime, {"process": world_handle, "live": live, **(world_handle.objects if isinstance(world_handle, LocalWorld) else {})})
            hooked: Callable[[Runtime, dict], object] | None = runtime.on_cycle
            if hooked is not None and hooked is not watch:  # a test's own hook: the world's watch still runs first

                def both(rt: Runtime, record: dict, hooked: Callable[[Runtime, dict], object] = hooked) -> None:
                    watch(rt, record)
                    hooked(rt, record)

                runtime.on_cycle = both
        summary = await runtime.run(time_limit_s=time_limit_s or sim.time_limit_s, install_signals=threading.current_thread() is threading.main_thread())
    finally:
        elapsed = time.monotonic() - t0
        if summary is None:  # failed before the runtime ran: it did not close these
            await receiver.stop()
            if run_log is not None:
                run_log.close()
        if live is not None:
            live.close()
        truth = None if process is None else await asyncio.to_thread(process.stop, 0.2)  # coasts under the brake first
        if planner is not None:
            planner.close()
        act_bus.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)
    if truth is None:  # the world died: what it knew is lost; the run's own record still tells what the robot did
        x0, y0, th0 = sim.start_pose
        truth = WorldTruth((x0, y0, th0))
        summary.outcome = "error"
        summary.error = summary.error or "the simulated world's process exited during the run"
    elif truth.people is not None and truth.people.get("contacts_robot_moving"):
        summary.outcome = "contact"  # also when the run ended otherwise in the same cycle
    return _finish(cfg, world, truth, summary, elapsed, run_dir, truth.people, truth.crowd_frames)


class _Watch:
    """The runtime's per-cycle hook: the people's clock starts with the first cycle; a collision or a
    contact with the robot moving ends the run; so does a world that has died, a second after (time
    for the robot's own fault handling, which sees a sensor loss, to brake first: the run log shows it)."""

    def __init__(self, process: WorldProcess | LocalWorld):
        self.process = process
        self._started = False
        self._lost_at: float | None = None

    def __call__(self, rt: Runtime, record: dict) -> None:
        process = self.process
        if not self._started:
            self._started = True
            process.start_people()
        process.poll_events()
        if process.contact:
            rt.summary.outcome = "contact"
            rt.request_stop()
        if process.collided:
            rt.request_stop()
        if not process.alive:
            now = time.monotonic()
            code = process.proc.returncode if isinstance(process, WorldProcess) else None
            if self._lost_at is None:
                self._lost_at = now
                log.error("the simulated world's process exited (code %s): the robot has lost its sensors", code)
            elif now - self._lost_at >= 1.0:
                rt.summary.outcome = "error"
                rt.summary.error = f"the simulated world's process exited (code {code})"
                rt.request_stop()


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


def _finish(config: RobotConfig, world: SimWorld, plant: Plant | WorldTruth, summary: RunSummary, elapsed: float, run_dir: Path,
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
