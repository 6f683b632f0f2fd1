"""End-to-end navigation (paper Tables IV and V), paired: every controller and budget drives the
same tasks with the same seeds, so that two controllers are compared episode by episode
(:mod:`cfu.evaluation.paired`).

Tasks come from the map families or a folder of your own maps (:mod:`cfu.evaluation.tasks`);
a task that cannot be run fairly is rejected for every controller before any runs. Without a
route ("goal only", as the paper: no global path guidance) the controller gets the goal; with
``route="plan"`` it follows the route of :class:`cfu.planning.GlobalPlanner`. The time limit is
:func:`cfu.navigation.time_limit_for` (from the route's or the straight line's length) unless a
fixed one is given. Episodes are keyed by suite, route mode, perception, map, task, trial,
controller and budget; a stored row counts as done only when its seed, time limit, model and
controller settings match (:meth:`NavEvalConfig.controller_digest`; None for the defaults), so a
rerun resumes and a changed setting is redone.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from ..configuration import ConfigError, from_mapping, read_yaml, to_mapping
from ..controllers import CONTROLLER_NAMES, CONTROLLERS, ControllerConfig, make_controller
from ..dynamics import BicycleParams
from ..errors import EvaluationError
from ..navigation import EpisodeConfig, run_episode, time_limit_for
from ..navigator import NavigatorConfig
from ..parallel import Parallel
from ..planning import GlobalPlanner, PlannerConfig, PlanningError, path_length
from ..progress import progress
from ..samplers import PolicySampler, cuniform_sampler
from .common import FAMILIES, ModelInfo, ResultStore, family_label, load_cfu_sampler
from .tasks import NavTask, UserMapSettings, family_maps, load_grid, planner_grid, task_rejection, user_maps

__all__ = ["STANDARD_EPISODES", "ROUTE_MODES", "NavEvalConfig", "NavPlan", "EpisodeItem", "plan_navigation", "controller_config_from_yaml", "episode_items", "episode_controller", "run_item_episode", "run_episode_item", "run_navigation"]

#: Paired episodes per (controller, budget) cell of the standard run.
STANDARD_EPISODES = 300
ROUTE_MODES = ("none", "plan")
#: What an arrival is. ``paper``: the paper's setting (forward speeds in [0.5, 2.5] m/s, success
#: when the path passes within 0.15 m of the goal point), what the paper's tables use. ``robot``:
#: the robot's (goal pose within tolerance and stopped; stop, reverse and recovery; routes from
#: the car's own planner, re-planned as it drives; :mod:`cfu.navigator`).
ARRIVALS = ("paper", "robot")
#: The robot setting's controller: the car may stop (speeds from 0), the initialisers stay forward.
ROBOT_VEHICLE = BicycleParams(min_speed_mps=0.0, max_speed_mps=2.5)


@dataclass(frozen=True)
class NavEvalConfig:
    """What one navigation run covers (SI units).

    Tasks: ``envs`` maps of each of ``families`` (or, when ``tasks_per_family > 0``, as many maps
    as it takes to accept that many tasks), or every map under ``maps_dir`` (``map_settings``
    says how they are read). Each accepted task runs ``trials`` times with every controller,
    budget and perception.
    """

    families: tuple[str, ...] = ("polygon",)
    barn_dir: str | None = None  # real BARN grids for the barn family
    maps_dir: str | None = None  # your own maps instead of the families
    map_settings: UserMapSettings = UserMapSettings()
    envs: int = field(default=8, metadata={"range": (1, 100_000)})
    tasks_per_family: int = field(default=0, metadata={"range": (0, 1_000_000)})
    trials: int = field(default=1, metadata={"range": (1, 1000)})
    controllers: tuple[str, ...] = CONTROLLER_NAMES
    budgets: tuple[int, ...] = (256, 2048)
    perceptions: tuple[str, ...] = ("lidar",)
    route: str = field(default="none", metadata={"choices": ROUTE_MODES})
    arrival: str = field(default="paper", metadata={"choices": ARRIVALS})
    navigator: NavigatorConfig = NavigatorConfig()  # the robot setting's tolerances and recoveries
    max_time_s: float = field(default=0.0, metadata={"range": (0.0, None)})  # 0: from the route length
    robot_radius_m: float = field(default=0.25, metadata={"range": (0.0, 10.0)})  # goal clearance; the planner's inflation
    keep_trajectories: bool = True  # of trial 0 at the largest budget
    # No background noise thread per controller: the same values (ControllerConfig), no thread per episode.
    controller: ControllerConfig = ControllerConfig(prefetch_noise=False)

    def __post_init__(self) -> None:
        unknown = [c for c in self.controllers if c not in CONTROLLERS]
        if unknown:
            raise EvaluationError(f"unknown controller(s) {unknown}; choose from {', '.join(CONTROLLER_NAMES)}")
        if self.route not in ROUTE_MODES:
            raise EvaluationError(f"unknown route mode {self.route!r}; choose from {', '.join(ROUTE_MODES)}")
        if self.arrival not in ARRIVALS:
            raise EvaluationError(f"unknown arrival {self.arrival!r}; choose from {', '.join(ARRIVALS)}")
        bad = [p for p in self.perceptions if p not in ("lidar", "oracle")]
        if bad:
            raise EvaluationError(f"unknown perception(s) {bad}; choose from lidar, oracle")
        if not self.maps_dir:
            for f in self.families:
                family_label(f, self.barn_dir)
        if not self.budgets or min(self.budgets) < 2:
            raise EvaluationError(f"budgets must be >= 2 samples, got {self.budgets}")

    @classmethod
    def standard(cls, **overrides) -> NavEvalConfig:
        """The run that settles whether CFU earns its cost: >= :data:`STANDARD_EPISODES` paired
        episodes per (controller, budget) cell over the three families, budgets 256 / 1024 /
        4096, LiDAR perception, CFU-MPPI against CU-MPPI, MPPI and Log-MPPI. ``overrides`` (any
        field) win; without ``tasks_per_family``, each family contributes an equal share."""
        cfg = cls(families=FAMILIES, budgets=(256, 1024, 4096), perceptions=("lidar",), controllers=("cfu-mppi", "cu-mppi", "mppi", "log-mppi"))
        cfg = replace(cfg, **overrides)
        if "tasks_per_family" not in overrides:
            cfg = replace(cfg, tasks_per_family=math.ceil(STANDARD_EPISODES / (len(cfg.families) * cfg.trials)))
        return cfg

    def controller_digest(self) -> str | None:
        """A short digest of the controller settings where they differ from the defaults (None
        where they do not: rows stored before the option existed stay valid)."""
        if self.controller == NavEvalConfig.controller:
            return None
        text = json.dumps(to_mapping(self.controller), sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:10]

    def episode_config(self, perception: str) -> EpisodeConfig:
        if self.arrival == "robot":
            return EpisodeConfig(perception=perception, max_time_s=self.max_time_s, record=True, start_speed_mps=0.0,
                                 goal_tolerance_m=self.navigator.goal_xy_tolerance_m, navigator=self.navigator)
        return EpisodeConfig(perception=perception, max_time_s=self.max_time_s, record=True)

    @property
    def episode_controller_config(self) -> ControllerConfig:
        """The controllers' settings as episodes run them (the robot setting may stop: speeds from 0),
        where the run does not set them itself (``--controller-config``)."""
        cfg = self.controller
        if self.arrival == "robot" and cfg.vehicle == NavEvalConfig.controller.vehicle:
            cfg = replace(cfg, vehicle=ROBOT_VEHICLE)
        return cfg

    def robot_planner_config(self) -> PlannerConfig:
        """The car's route planner of the robot setting (Hybrid A* from the start pose)."""
        return replace(PlannerConfig(), inflation_m=self.robot_radius_m)

    @property
    def suite_kind(self) -> str:
        return "maps" if self.maps_dir else "families"


@dataclass
class NavPlan:
    """The accepted tasks of a run, the rejected ones (as rows) and notes on what fell short."""

    tasks: list[NavTask]
    rejected: list[dict]
    notes: list[str]
    task_sources: dict[str, str]  # map id -> where its tasks came from (user maps)
    skipped_maps: list[dict] = field(default_factory=list)  # {"map": relpath, "reason"}: maps that could not be read
    task_shortfalls: list[dict] = field(default_factory=list)  # {"map", "asked", "sampled"}: fewer sampled tasks than asked


def _pose_lists(task) -> dict:
    """A task's ``start`` [x, y, yaw] and ``goal`` [x, y(, yaw)] for a row (to find and replay it)."""
    goal = [*task.goal] if task.goal_yaw is None else [*task.goal, task.goal_yaw]
    return {"start": [round(float(v), 4) for v in task.start], "goal": [round(float(v), 4) for v in goal]}


def plan_navigation(config: NavEvalConfig, model: ModelInfo | None = None) -> NavPlan:
    """The tasks of a run, each checked (:func:`cfu.evaluation.tasks.task_rejection`, and a route
    when routes are on) before any controller runs."""
    points = config.controller.cost.footprint.points()
    tasks: list[NavTask] = []
    rejected: list[dict] = []
    notes: list[str] = []
    sources: dict[str, str] = {}

    def check(suite: str, ref, map_id: str, map_tasks) -> int:
        grid = load_grid(ref)
        # Routes are checked when they are followed; the robot setting also takes its time limit from the route's length.
        needs_route = config.route == "plan" or config.arrival == "robot"
        planner = GlobalPlanner(planner_grid(ref), replace(PlannerConfig(), inflation_m=config.robot_radius_m)) if needs_route else None
        accepted = 0
        for i, t in enumerate(map_tasks):
            nav = NavTask(suite, map_id, i, t, ref)
            reason = task_rejection(grid, t, points, config.robot_radius_m)
            route = None
            if reason is None and planner is not None:
                try:
                    route = planner.plan(t.start[:2], t.goal).waypoints
                except PlanningError as exc:
                    if config.route == "plan":
                        reason = f"route: {exc}"
            if config.arrival == "robot" and reason is None:
                # The time limit's length (the same rule for both route modes); the car plans its own route in the episode.
                nav = replace(nav, route_length_m=path_length(route) if route is not None else None)
                route = None
            if reason is not None:
                rejected.append({"key": f"{suite}|{config.route}|{map_id}|{nav.task_id}|rejected", "suite": suite, "route": config.route,
                                 "map": map_id, "task": nav.task_id, **_pose_lists(t), "rejected": reason})
                continue
            tasks.append(replace(nav, route=route))
            accepted += 1
        return accepted

    if config.maps_dir:
        skipped: list[dict] = []
        short: list[dict] = []
        for m in user_maps(config.maps_dir, config.map_settings, config.robot_radius_m):
            if m.skipped is not None:
                skipped.append({"map": m.relpath, "reason": m.skipped})
                continue
            sources[m.map_id] = m.source
            if len(m.tasks) < m.asked:
                short.append({"map": m.map_id, "asked": m.asked, "sampled": len(m.tasks)})
                notes.append(f"{m.map_id}: {len(m.tasks)} of the {m.asked} tasks asked for could be sampled ({m.source})")
            check("maps", m.ref, m.map_id, m.tasks)
        if not tasks:
            why = "".join(f"; skipped {s['map']}: {s['reason']}" for s in skipped)
            raise EvaluationError(f"--maps {config.maps_dir}: no runnable task ({len(rejected)} rejected, {len(skipped)} maps skipped{why})")
        return NavPlan(tasks, rejected, notes, sources, skipped, short)
    for family in config.families:
        suite = family_label(family, config.barn_dir)
        accepted = n_maps = 0
        target = config.tasks_per_family
        for ref, name, map_tasks in family_maps(family, config.barn_dir, model):
            if (target and accepted >= target) or (not target and n_maps >= config.envs):
                break
            if target and n_maps >= 50 * target:
                break  # a family whose tasks are all rejected
            n_maps += 1
            accepted += check(suite, ref, name, map_tasks)
        if target and accepted < target:
            notes.append(f"{suite}: {accepted} tasks accepted on {n_maps} maps, fewer than the {target} asked for")
    return NavPlan(tasks, rejected, notes, sources)


@dataclass(frozen=True)
class EpisodeItem:
    """One episode to run: a task, a trial, a controller at a budget, a perception (a work item)."""

    task: NavTask
    trial: int
    controller: str
    budget: int
    perception: str
    config: NavEvalConfig
    model: str | None
    model_digest: str | None
    keep_trajectory: bool

    @property
    def key(self) -> str:
        t = self.task
        return f"{t.suite}|{self.config.route}|{self.perception}|{t.map_id}|{t.task_id}|r{self.trial}|{self.controller}|{self.budget}"

    @property
    def seed(self) -> int:
        return self.task.seed(self.trial)

    @property
    def time_limit_s(self) -> float:
        cfg = self.config.episode_config(self.perception)
        if self.task.route_length_m is not None:
            return time_limit_for(self.task.task, cfg, length_m=self.task.route_length_m)
        return time_limit_for(self.task.task, cfg, self.task.route)

    @property
    def uses_model(self) -> bool:
        return CONTROLLERS[self.controller].initialiser == "cfu"

    def expect(self) -> dict:
        """The settings a stored row must match to count as done."""
        return {"seed": self.seed, "time_limit_s": self.time_limit_s, "model": self.model_digest if self.uses_model else None,
                "controller_config": self.config.controller_digest(), "arrival": self.config.arrival if self.config.arrival != "paper" else None}


def controller_config_from_yaml(path) -> ControllerConfig:
    """The evaluation's controller settings with the fields of the YAML file ``path`` over them
    (``cfu eval navigation --controller-config``)."""
    try:
        return from_mapping(ControllerConfig, read_yaml(path), "", base=NavEvalConfig.controller)
    except (ConfigError, OSError) as exc:
        raise EvaluationError(f"--controller-config {path}: {exc}") from exc


def episode_items(plan: NavPlan, config: NavEvalConfig, model: ModelInfo | None) -> list[EpisodeItem]:
    """Every episode of a plan, task by task (so that an interrupted run leaves complete pairs),
    the largest budget first within a task."""
    needs_model = [c for c in config.controllers if CONTROLLERS[c].initialiser == "cfu"]
    if needs_model and model is None:
        raise EvaluationError(f"{', '.join(needs_model)} need a CFU model: pass --model (a .pt checkpoint or an exported folder)")
    kmax = max(config.budgets)
    items = []
    for task in plan.tasks:
        for trial in range(config.trials):
            for perception in config.perceptions:
                for budget in sorted(config.budgets, reverse=True):
                    for c in config.controllers:
                        keep = config.keep_trajectories and trial == 0 and budget == kmax
                        m = model if CONTROLLERS[c].initialiser == "cfu" else None
                        items.append(EpisodeItem(task, trial, c, budget, perception, config, m.path if m else None, m.digest if m else None, keep))
    return items


@lru_cache(maxsize=4)
def _policy_sampler(name: str, model: str | None, vehicle: BicycleParams) -> PolicySampler:
    """The initialiser ``name`` (``c-uniform`` or ``cfu``) for ``vehicle``, built once per process."""
    if name == "c-uniform":
        return cuniform_sampler(vehicle)
    if name == "cfu" and model:
        return load_cfu_sampler(model, vehicle, fast=True)
    raise EvaluationError(f"no {name!r} sampler (model {model!r})")


def episode_controller(item: EpisodeItem):
    """The controller of one episode: its kind, budget and the run's settings, seeded by the episode."""
    ctrl_cfg = replace(item.config.episode_controller_config, budget=item.budget)
    spec = CONTROLLERS[item.controller]
    samplers = {spec.initialiser: _policy_sampler(spec.initialiser, item.model, ctrl_cfg.vehicle)} if spec.initialiser else {}
    return make_controller(item.controller, ctrl_cfg, samplers, seed=item.seed)


def run_item_episode(item: EpisodeItem, controller=None):
    """Run one episode with ``controller`` (default :func:`episode_controller`); its result."""
    grid = load_grid(item.task.map_ref)
    controller = controller or episode_controller(item)
    config = item.config.episode_config(item.perception)
    planner = None
    if item.config.arrival == "robot":
        config = replace(config, max_time_s=item.time_limit_s)  # the same rule for both route modes
        if item.config.route == "plan":
            planner = _robot_planner(item.task.map_ref, item.config.robot_planner_config())
    return run_episode(grid, item.task.task, controller, config, np.random.default_rng(item.seed), route=item.task.route, planner=planner)


@lru_cache(maxsize=2)
def _robot_planner(ref, config: PlannerConfig) -> GlobalPlanner:
    """The car's route planner on a map's prior (:func:`cfu.evaluation.tasks.planner_grid`; the map
    itself unless its settings name one), built once per process and map (its costs are per map)."""
    return GlobalPlanner(planner_grid(ref), config)


def run_episode_item(item: EpisodeItem) -> dict:
    """Run one episode; a JSON-ready row."""
    t0 = time.perf_counter()
    seed = item.seed
    res = run_item_episode(item)
    traj = res.trajectory
    return {
        "key": item.key,
        "suite": item.task.suite,
        "route": item.config.route,
        "perception": item.perception,
        "map": item.task.map_id,
        "task": item.task.task_id,
        **_pose_lists(item.task.task),
        "trial": item.trial,
        "controller": item.controller,
        "budget": item.budget,
        "seed": seed,
        "model": item.model_digest,
        "controller_config": item.config.controller_digest(),
        "arrival": item.config.arrival if item.config.arrival != "paper" else None,
        "outcome": res.outcome,
        "recoveries": res.recoveries,
        "replans": res.replans,
        "events": res.events or None,
        "time_s": round(res.time_s, 2),
        "time_limit_s": res.time_limit_s,
        "path_length_m": round(res.path_length_m, 3),
        "cycle_ms_median": round(res.cycle_ms_median, 2),
        "steps": res.steps,
        "final_xy": [round(float(v), 3) for v in traj[-1][:2]] if traj is not None else None,
        # Kept for failures too: cfu eval plots every failed episode over its map (figures.failure_plots).
        "trajectory": np.round(traj[:, :3], 3).tolist() if traj is not None and (item.keep_trajectory or not res.success) else None,
        "wall_s": round(time.perf_counter() - t0, 2),
    }


def _estimate_seconds(store: ResultStore, todo: list[EpisodeItem], workers: int) -> float | None:
    """Seconds the remaining episodes should take, from the stored wall times per (controller, budget)."""
    walls: dict[tuple[str, int], list[float]] = {}
    for r in store:
        if "wall_s" in r:
            walls.setdefault((r["controller"], int(r["budget"])), []).append(r["wall_s"])
    if not walls:
        return None
    overall = float(np.median([w for ws in walls.values() for w in ws]))
    total = sum(float(np.median(walls[(i.controller, i.budget)])) if (i.controller, i.budget) in walls else overall for i in todo)
    return total / max(1, workers)


def run_navigation(config: NavEvalConfig, store: ResultStore, model: ModelInfo | None, parallel: Parallel = Parallel(workers=1),
                   log: Callable[[str], None] = print, target_episodes: int = 0) -> tuple[NavPlan, list[str]]:
    """Plan, record the rejected tasks, run what is not done yet as ``parallel`` says (default: one
    by one, in this process) with a progress bar; returns the plan and the keys of this run's
    episodes (its tables use exactly these rows).
    ``target_episodes``: paired episodes per cell the run is meant to reach (a note when short)."""
    plan = plan_navigation(config, model)
    for s in plan.skipped_maps:
        log(f"skipping {s['map']}: {s['reason']}")
    for row in plan.rejected:
        if not store.done(row["key"], {"rejected": row["rejected"]}):
            store.add(row)
    items = episode_items(plan, config, model)
    todo = [i for i in items if not store.done(i.key, i.expect())]
    n_cells = len(config.controllers) * len(config.budgets) * len(config.perceptions)
    log(f"navigation ({config.suite_kind}, route {config.route}): {len(plan.tasks)} tasks ({len(plan.rejected)} rejected) x {config.trials} trials "
        f"= {len(plan.tasks) * config.trials} paired episodes per (controller, budget, perception) cell x {n_cells} cells "
        f"= {len(items)} episodes; {len(items) - len(todo)} done, {len(todo)} to run")
    if len(plan.tasks) * config.trials < target_episodes:
        plan.notes.append(f"{len(plan.tasks) * config.trials} paired episodes per cell, fewer than the {target_episodes} of the standard run")
    for note in plan.notes:
        log(f"note: {note}")
    eta = _estimate_seconds(store, todo, parallel.n_workers if parallel.backend == "local" else 1)
    if eta is not None and todo:
        log(f"estimated time from the stored episodes: {eta / 3600:.1f} h ({eta / 60:.0f} min) on {parallel.n_workers} worker(s)")
    for _item, row in progress(parallel.map(run_episode_item, todo), desc="navigation", total=len(todo), disable=False):
        store.add(row)
    return plan, [i.key for i in items]
