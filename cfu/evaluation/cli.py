"""``cfu eval <experiment>``: the paper's experiments, resumable, in parallel, with tables and figures.

Experiments: ``uniformity`` (Table I, per level, with the scene's own CFU targets), ``scaling``
(Table II), ``single-frame`` (Table III), ``navigation`` (Tables IV and V as paired episodes),
``figures`` and ``report`` (``docs/RESULTS.md``), or ``all``; and ``crowd``, the robot runtime
crossing crowds (:mod:`onboard.crowd_eval`, not part of ``all``). ``--quick`` (default) runs a
reduced set in minutes; ``--full`` the paper's scale; ``--standard`` (navigation) the run that
settles whether CFU earns its cost (:meth:`NavEvalConfig.standard`).

Scenes and maps: the families ``polygon`` (the paper's), ``barn`` (generated; the real grids with
``--barn-dir``) and ``indoor``, all of seed ``EVAL_SEED`` (never a training seed); or, for
navigation, every map under ``--maps DIR``. Results go to ``--out`` (default ``results/``):
``<experiment>/rows.jsonl`` (one row per scene x configuration x sampler, or per episode; a rerun
skips finished rows), ``summary.json``, ``table.md``, CSV files (and per-level plots for
uniformity), each from the rows of that run only, and for navigation ``failures/``: every episode
of the run that did not succeed, drawn over its map. Navigation on your maps goes to
``navigation-maps/`` (``docs/tasks.md``: maps, settings and task files).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from ..errors import EvaluationError
from ..parallel import Parallel
from ..progress import progress
from .common import (
    EVAL_SEED,
    FAMILIES,
    LIDARS,
    SAMPLERS,
    SCENE_SAMPLERS,
    ModelInfo,
    ResultStore,
    barn_grid_indices,
    resolve_model,
)

EXPERIMENTS = ("uniformity", "scaling", "single-frame", "navigation", "figures", "report", "crowd")
SAMPLER_EXPERIMENTS = ("uniformity", "scaling", "single-frame")
DEFAULT_SAMPLERS = "cfu,targets,c-uniform,mppi,log-mppi"
DEFAULT_LIDARS = {"uniformity": ("reference", "navigation"), "scaling": ("navigation",), "single-frame": ("navigation",)}

SCALES: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    # experiment -> (quick, full)
    "uniformity": ({"envs": 12, "poses": 2, "samples": 50_000}, {"envs": 150, "poses": 2, "samples": 50_000}),
    "scaling": ({"envs": 6, "poses": 2, "samples": 50_000}, {"envs": 150, "poses": 2, "samples": 50_000}),
    "single-frame": ({"envs": 12, "poses": 2, "samples": 10_000, "goals": 10}, {"envs": 150, "poses": 2, "samples": 50_000, "goals": 10}),
    "navigation": (
        {"envs": 8, "trials": 1, "budgets": (256, 2048), "perceptions": ("lidar",)},
        {"envs": 300, "trials": 3, "budgets": (128, 256, 512, 1024, 2048, 4096), "perceptions": ("lidar", "oracle")},
    ),
}


def _csv(text: str | None) -> tuple[str, ...] | None:
    return tuple(s.strip() for s in text.split(",") if s.strip()) if text else None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", choices=EXPERIMENTS + ("all",))
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a reduced set that runs in minutes (default)")
    size.add_argument("--full", action="store_true", help="the paper's scale")
    size.add_argument("--standard", action="store_true",
                      help="navigation: the run that settles the question (>= 300 paired episodes per controller and budget; "
                           "families polygon,barn,indoor; budgets 256,1024,4096; LiDAR; cfu-mppi,cu-mppi,mppi,log-mppi)")
    p.add_argument("--model", default=None, help="CFU model: a checkpoint (.pt) or an exported folder (default: the shipped model)")
    p.add_argument("--out", type=Path, default=Path("results"), help="results folder (default: results; reruns resume)")
    Parallel.add_arguments(p)
    g = p.add_argument_group("scenes and maps")
    g.add_argument("--families", default=None, help=f"comma-separated map families of {','.join(FAMILIES)} (default: polygon; --standard: all three)")
    g.add_argument("--barn-dir", type=Path, default=None, help="the barn family from the real BARN grids in this folder (grid_*.npy; those held out of the model's training)")
    g.add_argument("--envs", type=int, default=None, help="environments per family (override)")
    g.add_argument("--poses", type=int, default=None, help="sampler experiments: scenes per environment (override)")
    g.add_argument("--lidar", default=None, help=f"sampler experiments: LiDARs that perceive each scene, of {','.join(LIDARS)} "
                                                 "(reference: 180 beams, 3 m; navigation: 720 beams, 4 m; default: both for uniformity, navigation otherwise)")
    s = p.add_argument_group("sampler experiments")
    s.add_argument("--samplers", default=DEFAULT_SAMPLERS, help=f"of {','.join(SAMPLERS + SCENE_SAMPLERS)} (default: {DEFAULT_SAMPLERS})")
    s.add_argument("--samples", type=int, default=None, help="trajectories per sampler and scene (override)")
    n = p.add_argument_group("navigation")
    n.add_argument("--budgets", default=None, help="comma-separated budgets (override)")
    n.add_argument("--trials", type=int, default=None, help="trials (seeds) per task (override)")
    n.add_argument("--tasks", type=int, default=None, help="accepted tasks per family: maps are added until reached (instead of --envs maps)")
    n.add_argument("--perceptions", default=None, help="lidar,oracle (override)")
    c = p.add_argument_group("crowd")
    c.add_argument("--crossings", type=int, default=100, help="crowd: generated crossings (default 100)")
    c.add_argument("--reactive", default="no,yes", help="crowd: people who do not (no) and who do (yes) avoid the robot (default: no,yes)")
    c.add_argument("--variants", default="people,static",
                   help="crowd: people (tracker, dynamic critic, speed and separation: as shipped), static (none of them), "
                        "sampler (people, and their swept space in the sampler's map) (default: people,static)")
    c.add_argument("--time-limit", type=float, default=180.0, help="crowd: seconds per crossing (default 180; the tables count arrivals within 30-180 s too)")
    c.add_argument("--density", type=float, default=None, help="crowd: people per m^2 (default: drawn per crossing in 0.05-0.3)")
    c.add_argument("--max-speed", type=float, default=1.0, help="crowd: the robot's top speed [m/s] (default 1.0)")
    c.add_argument("--budget", type=int, default=2048, help="crowd: samples K per plan (default 2048)")
    c.add_argument("--no-blind", action="store_true", help="crowd: without the blind straight-line reference")
    c.add_argument("--no-plots", action="store_true", help="no plot per contact (crowd) or per failed episode (navigation)")
    n.add_argument("--controllers", default=None, help="comma-separated controllers (default: all six; --standard: cfu-mppi,cu-mppi,mppi,log-mppi)")
    n.add_argument("--route", choices=("none", "plan"), default="none", help="none: goal only, as the paper; plan: follow a GlobalPlanner route")
    n.add_argument("--arrival", choices=("paper", "robot"), default="paper",
                   help="paper: forward speeds, success when the path passes the goal point (the paper's tables); robot: the goal "
                        "pose within tolerance and stopped, with stop, reverse, recovery and the car's own re-planned route (default: paper)")
    n.add_argument("--no-recovery", action="store_true",
                   help="--arrival robot without backups, progress checks and re-plans (the comparison run; default: with them)")
    n.add_argument("--max-time", type=float, default=None, help="fixed time limit [s] (default: from the route length, cfu.navigation.time_limit_for)")
    n.add_argument("--controller-config", type=Path, default=None,
                   help="YAML of controller settings (fields of cfu.controllers.ControllerConfig, e.g. 'warm_start_candidate: false') "
                        "over the evaluation's defaults, for every controller; rows record its digest, so another setting is run afresh")
    n.add_argument("--maps", type=Path, default=None, help="navigate every map under this folder (ROS .yaml + image, MovingAI .map, .npz), "
                                                          "with tasks from <stem>.tasks next to each ('sx sy syaw gx gy [gyaw]' per line), "
                                                          "a MovingAI .scen, or sampled; <stem>.settings.yaml beside a map: its cell size, "
                                                          "unknown cells, prior map (docs/tasks.md). A map that cannot be read is skipped")
    n.add_argument("--cell-size", type=float, default=None, help="--maps: cell size [m] of MovingAI .map files whose settings file gives none")
    n.add_argument("--tasks-per-map", type=int, default=8, help="--maps: tasks sampled on a map without a task file, or taken (spread) from a .scen (default: 8)")
    n.add_argument("--task-distance", type=float, nargs=2, default=(4.0, 10.0), metavar=("MIN", "MAX"), help="--maps: route length [m] of sampled tasks (default: 4 10)")
    n.add_argument("--task-detour", type=float, default=3.0, metavar="MAX", help="--maps: sampled tasks' most route length / straight line (default: 3; 1: straight routes only)")
    n.add_argument("--task-clearance", type=float, default=0.4, metavar="M", help="--maps: sampled starts and goals this far [m] from any obstacle's edge (default: 0.4)")
    n.add_argument("--goal-yaw", choices=("none", "route"), default="none", help="--maps: sampled tasks' goal heading: none (any heading arrives) or the route's final heading")
    p.add_argument("--docs", type=Path, default=Path("docs/RESULTS.md"), help="where `report` writes")


def _model(args) -> ModelInfo | None:
    """The model under evaluation: ``--model``, else the shipped one when it is there."""
    return resolve_model(args.model)


def _command_line(args: argparse.Namespace) -> str:
    """The ``cfu eval`` command that reproduces a run (its options that differ from the defaults)."""
    p = argparse.ArgumentParser()
    add_arguments(p)
    defaults = vars(p.parse_args([args.experiment]))
    parts = ["cfu eval", args.experiment]
    for k, v in vars(args).items():
        if k not in defaults or k in ("experiment", "workers", "backend", "ray_address", "docs") or v == defaults[k]:
            continue
        flag = "--" + k.replace("_", "-")
        if v is True:
            parts.append(flag)
        elif isinstance(v, (list, tuple)):
            parts += [flag, *(str(x) for x in v)]
        else:
            parts += [flag, str(v)]
    return " ".join(parts)


def _families(args, default: tuple[str, ...]) -> tuple[str, ...]:
    families = _csv(args.families) or default
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise EvaluationError(f"unknown map families {unknown}; choose from {', '.join(FAMILIES)}")
    return families


# -- sampler experiments ---------------------------------------------------------------------------


def run_sampler_experiment(name: str, args, model: ModelInfo | None) -> tuple[list[str], dict]:
    """Evaluate the scenes of a sampler experiment that are not done; the run's row keys and meta."""
    from .sampler_metrics import SamplerEvalConfig, SceneItem, scene_rows

    scale = dict(SCALES[name][int(bool(args.full))])
    for k in ("envs", "poses", "samples"):
        if getattr(args, k, None):
            scale[k] = getattr(args, k)
    samplers = _csv(args.samplers) or ()
    unknown = [s for s in samplers if s not in SAMPLERS + SCENE_SAMPLERS]
    if unknown:
        raise EvaluationError(f"unknown samplers {unknown}; choose from {', '.join(SAMPLERS + SCENE_SAMPLERS)}")
    if "cfu" in samplers and model is None:
        raise EvaluationError("no CFU model: pass --model (a .pt checkpoint or an exported folder), or leave cfu out of --samplers")
    lidars = _csv(args.lidar) or DEFAULT_LIDARS[name]
    bad = [lid for lid in lidars if lid not in LIDARS]
    if bad:
        raise EvaluationError(f"unknown LiDARs {bad}; choose from {', '.join(LIDARS)}")
    families = _families(args, ("polygon",))
    barn_dir = str(args.barn_dir) if args.barn_dir else None
    configs = ("nominal",) if name != "scaling" else ("scale_v", "scale_dt", "scale_v_dt", "scale_v_dt_T")
    eval_cfg = SamplerEvalConfig(samples=scale["samples"], goals_per_map=scale.get("goals") or 10)
    store = ResultStore(args.out / name / "rows.jsonl")
    keys, items, scenes = [], [], []
    for family in families:
        indices = barn_grid_indices(barn_dir, model)[: scale["envs"]] if family == "barn" and barn_dir else range(scale["envs"])
        for e in indices:
            for pose in range(scale["poses"]):
                for lidar in lidars:
                    item = SceneItem(family, e, pose, lidar, configs, samplers, model.path if model else None, model.digest if model else None,
                                     eval_cfg, name == "single-frame", barn_dir if family == "barn" else None)
                    scenes.append(item.scene_key)
                    keys += item.row_keys()
                    if f"{item.scene_key}|rejected" in store:
                        continue
                    # A configuration at which the scene was rejected has nothing left to do.
                    pending = [k for k in item.row_keys() if f"{k.rsplit('|', 1)[0]}|rejected" not in store]
                    if not all(store.done(k, item.expect(k.rsplit("|", 1)[1])) for k in pending):
                        items.append(item)
    total = len(scenes)
    print(f"{name}: {total} scenes ({', '.join(families)} x {', '.join(lidars)} LiDAR) x {len(configs)} configuration(s) x "
          f"{len(samplers)} samplers x {scale['samples']} samples; {total - len(items)} done, {len(items)} to run")
    for _item, rows in progress(Parallel.from_args(args).map(scene_rows, items), desc=name, total=len(items), disable=False):
        for row in rows:
            store.add(row)
    rejected = [k for sk in scenes for k in (f"{sk}|rejected", *(f"{sk}|{c}|rejected" for c in configs)) if k in store]
    meta = {"mode": "full" if args.full else "quick", "command": _command_line(args), "families": families, "lidars": lidars, "samplers": samplers,
            "configs": configs, **scale, "eval_seed": EVAL_SEED, "model": model.digest if model else None, "rejected": [store.rows[k] for k in rejected]}
    return keys, meta


# -- navigation -------------------------------------------------------------------------------------


def navigation_config(args: argparse.Namespace):
    """The :class:`NavEvalConfig` of the command line: a scale (quick, full or standard) and overrides."""
    from dataclasses import replace

    from .navigation_eval import NavEvalConfig
    from .tasks import UserMapSettings

    overrides: dict = {}
    if args.envs:
        overrides["envs"] = args.envs
    if args.tasks:
        overrides["tasks_per_family"] = args.tasks
    if args.trials:
        overrides["trials"] = args.trials
    if args.budgets:
        overrides["budgets"] = tuple(int(b) for b in _csv(args.budgets) or ())
    if args.perceptions:
        overrides["perceptions"] = _csv(args.perceptions)
    if args.controllers:
        overrides["controllers"] = _csv(args.controllers)
    if args.families:
        overrides["families"] = _families(args, FAMILIES)
    if args.max_time:
        overrides["max_time_s"] = args.max_time
    if args.controller_config:
        from .navigation_eval import controller_config_from_yaml

        overrides["controller"] = controller_config_from_yaml(args.controller_config)
    overrides["route"] = args.route
    overrides["arrival"] = args.arrival
    if args.no_recovery:
        from ..navigator import NavigatorConfig

        overrides["navigator"] = NavigatorConfig(recovery=False)
    overrides["barn_dir"] = str(args.barn_dir) if args.barn_dir else None
    if args.maps:
        overrides["maps_dir"] = str(args.maps)
        lo, hi = args.task_distance
        if not 0 < lo <= hi:
            raise EvaluationError(f"--task-distance {lo} {hi}: need 0 < MIN <= MAX")
        if not args.task_detour >= 1.0:
            raise EvaluationError(f"--task-detour {args.task_detour}: need MAX >= 1 (route length / straight line)")
        if not args.task_clearance >= 0.0:
            raise EvaluationError(f"--task-clearance {args.task_clearance}: need M >= 0")
        if args.tasks_per_map < 1:
            raise EvaluationError(f"--tasks-per-map {args.tasks_per_map}: need at least 1")
        if args.cell_size is not None and not args.cell_size > 0:
            raise EvaluationError(f"--cell-size {args.cell_size}: need a cell size > 0 m")
        overrides["map_settings"] = UserMapSettings(cell_size_m=args.cell_size, tasks_per_map=args.tasks_per_map, task_distance_m=(lo, hi),
                                                    task_max_detour=args.task_detour, task_clearance_m=args.task_clearance, goal_yaw=args.goal_yaw)
    if args.standard:
        return NavEvalConfig.standard(**overrides)
    scale = dict(SCALES["navigation"][int(bool(args.full))])
    return replace(NavEvalConfig(**{k: scale[k] for k in ("envs", "trials", "budgets", "perceptions")}), **overrides)


def run_navigation_experiment(args, model: ModelInfo | None) -> tuple[str, list[str], dict]:
    """Run (or resume) the navigation episodes; ``(experiment folder name, the run's keys, meta)``.
    Every episode of the run that did not succeed is drawn over its map (``failures/``)."""
    from .figures import failure_plots
    from .navigation_eval import run_navigation
    config = navigation_config(args)
    name = "navigation-maps" if config.maps_dir else "navigation"
    store = ResultStore(args.out / name / "rows.jsonl")
    from .navigation_eval import STANDARD_EPISODES

    plan, keys = run_navigation(config, store, model, Parallel.from_args(args),
                                target_episodes=STANDARD_EPISODES if args.standard else 0)
    fields = ("families", "barn_dir", "maps_dir", "envs", "tasks_per_family", "trials", "controllers", "budgets", "perceptions", "route", "arrival", "max_time_s", "robot_radius_m")
    meta = {
        "mode": "standard" if args.standard else ("full" if args.full else "quick"),
        "command": _command_line(args),
        **{k: getattr(config, k) for k in fields},
        "eval_seed": EVAL_SEED,
        "model": model.digest if model else None,
        "controller_config": config.controller_digest(),
        "tasks": len(plan.tasks),
        "rejected": plan.rejected,
        # Skipped maps are notes too, so that table.md lists them.
        "notes": plan.notes + [f"skipped {s['map']}: {s['reason']}" for s in plan.skipped_maps],
        "task_sources": plan.task_sources,
        "skipped_maps": plan.skipped_maps,
        "task_shortfalls": plan.task_shortfalls,
    }
    plotted: list
    why_not: str | None
    if args.no_plots:
        plotted, why_not = [], "--no-plots"
    else:
        plotted, why_not = failure_plots(args.out / name / "failures", store.select(keys), plan.tasks)
    meta["failure_plots"] = len(plotted) if why_not is None else why_not
    if why_not is not None:
        print(f"failures: no plots ({why_not})")
    elif plotted:
        print(f"failures: {len(plotted)} plots in {args.out / name / 'failures'}")
    if config.maps_dir:
        meta.pop("families")
        # The same episodes run with the other route mode (goal only / routed), when they are stored:
        # the table then shows both, side by side (routed against goal only on the same tasks).
        from .navigation_eval import ROUTE_MODES
        mine = f"|{config.route}|"
        other = [k.replace(mine, f"|{m}|", 1) for m in ROUTE_MODES if m != config.route for k in keys]
        also = [k for k in other if k in store.rows]
        if also:
            keys = keys + also
            meta["also_shown"] = f"the same {len(also)} episodes with route mode(s) other than {config.route!r}, from earlier runs"
    return name, keys, meta


def run_crowd_experiment(args) -> None:
    """``cfu eval crowd``: :mod:`onboard.crowd_eval` (the robot runtime in lockstep among people)."""
    from onboard.crowd_eval import VARIANTS, CrowdEvalConfig, run_crowd

    reactive = tuple({"no": False, "yes": True}[v] for v in _csv(args.reactive) or ("no", "yes"))
    variants = _csv(args.variants) or ("people", "static")
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise EvaluationError(f"--variants: unknown {bad}; choose from {VARIANTS}")
    cfg = CrowdEvalConfig(crossings=args.crossings, reactive=reactive, controllers=_csv(args.controllers) or ("cfu-mppi",), variants=variants,
                          blind=not args.no_blind, time_limit_s=args.time_limit, max_speed_mps=args.max_speed, budget=args.budget,
                          density_per_m2=args.density, plots=not args.no_plots)
    parallel = Parallel.from_args(args)
    run_crowd(cfg, args.out, parallel)
    print((args.out / "crowd" / "table.md").read_text())


def run(args: argparse.Namespace) -> int:
    from .figures import make_figures, uniformity_level_plots
    from .report import write_report, write_tables

    todo = EXPERIMENTS[:4] if args.experiment == "all" else (args.experiment,)
    if args.standard and any(n != "navigation" for n in todo if n in SCALES):
        raise EvaluationError("--standard is the navigation run: use `cfu eval navigation --standard`")
    if args.maps and "navigation" not in todo:
        raise EvaluationError("--maps is for `cfu eval navigation`")
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as exc:
            raise EvaluationError("--backend ray needs Ray: pip install 'cfu-onboard[distributed]'") from exc
    model = _model(args) if any(n in SCALES or n == "figures" for n in todo) else None
    t0 = time.perf_counter()
    for name in todo:
        if name in SAMPLER_EXPERIMENTS:
            keys, meta = run_sampler_experiment(name, args, model)
            table = write_tables(args.out, name, meta, keys)
            if name == "uniformity":
                uniformity_level_plots(table, args.out / name)
            print((args.out / name / "table.md").read_text())
        elif name == "navigation":
            folder, keys, meta = run_navigation_experiment(args, model)
            write_tables(args.out, folder, meta, keys)
            print((args.out / folder / "table.md").read_text())
        elif name == "crowd":
            run_crowd_experiment(args)
    if args.experiment in ("figures", "all"):
        make_figures(args.out, model.path if model else None)
    if args.experiment in ("report", "all"):
        write_report(args.out, args.docs)
        print(f"wrote {args.docs}")
    print(json.dumps({"experiments": list(todo), "seconds": round(time.perf_counter() - t0, 1), "out": str(args.out)}))
    return 0
