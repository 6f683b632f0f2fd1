"""``cfu eval <experiment>``: the paper's experiments, resumable, in parallel, with tables and figures.

Experiments: ``uniformity`` (Table I), ``scaling`` (Table II), ``single-frame`` (Table III),
``navigation`` (Tables IV and V), ``figures`` and ``report`` (``docs/RESULTS.md``), or ``all``.
``--quick`` (default) runs a reduced set in minutes; ``--full`` runs the paper's scale.
Results go to ``--out`` (default ``results/``): ``<experiment>/rows.jsonl`` (one row per scene x
sampler or episode; a rerun skips finished rows), ``table.csv``, ``table.md``, ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import EvaluationError
from ..parallel import default_workers, map_unordered
from ..progress import progress
from .common import ResultStore

EXPERIMENTS = ("uniformity", "scaling", "single-frame", "navigation", "figures", "report")
EVAL_SEED = 1000  # evaluation environments never overlap the training seeds

SCALES = {
    # experiment -> (quick, full)
    "uniformity": ({"envs": 12, "poses": 2, "samples": 50_000}, {"envs": 150, "poses": 2, "samples": 50_000}),
    "scaling": ({"envs": 6, "poses": 2, "samples": 50_000}, {"envs": 150, "poses": 2, "samples": 50_000}),
    "single-frame": ({"envs": 12, "poses": 2, "samples": 10_000, "goals": 10}, {"envs": 150, "poses": 2, "samples": 50_000, "goals": 10}),
    "navigation": (
        {"envs": 8, "trials": 1, "budgets": (256, 2048), "perceptions": ("lidar",)},
        {"envs": 300, "trials": 3, "budgets": (128, 256, 512, 1024, 2048, 4096), "perceptions": ("lidar", "oracle")},
    ),
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("experiment", choices=EXPERIMENTS + ("all",))
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a reduced set that runs in minutes (default)")
    size.add_argument("--full", action="store_true", help="the paper's scale")
    p.add_argument("--model", default=None, help="CFU model: a checkpoint (.pt) or an exported folder (default: the shipped model)")
    p.add_argument("--out", type=Path, default=Path("results"))
    p.add_argument("--workers", type=int, default=default_workers())
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--envs", type=int, default=None, help="override the number of environments")
    p.add_argument("--budgets", default=None, help="navigation: comma-separated budgets (override)")
    p.add_argument("--trials", type=int, default=None, help="navigation: trials per task (override)")
    p.add_argument("--perceptions", default=None, help="navigation: lidar,oracle (override)")
    p.add_argument("--samplers", default="cfu,c-uniform,mppi,log-mppi")
    p.add_argument("--controllers", default=None, help="comma-separated subset of the six controllers")
    p.add_argument("--map", type=Path, action="append", default=[], help="navigation on your own map(s): a ROS map.yaml or a BARN grid_*.npy")
    p.add_argument("--start", type=float, nargs=3, default=None, metavar=("X", "Y", "YAW"), help="start pose for --map (ROS maps)")
    p.add_argument("--goal", type=float, nargs=2, default=None, metavar=("X", "Y"), help="goal for --map (ROS maps)")
    p.add_argument("--docs", type=Path, default=Path("docs/RESULTS.md"), help="where `report` writes")


def _model(args) -> str | None:
    if args.model:
        return str(args.model)
    from ..inference import default_model_dir

    d = default_model_dir()
    return str(d) if (d / "field.onnx").exists() or (d / "policy.onnx").exists() else None


@lru_cache(maxsize=64)
def _polygon_env(index: int):
    from ..envs_cli import environment

    return environment("polygon", index, EVAL_SEED)


# -- sampler experiments ---------------------------------------------------------------------------


def _sampler_item(item: tuple) -> list[dict]:
    from .sampler_metrics import SamplerEvalConfig, eval_scene_for, evaluate_scene

    env_index, pose_index, config_name, samplers, model, samples, goals, single = item
    env = _polygon_env(env_index)
    scene = eval_scene_for(env, env_index, pose_index, EVAL_SEED)
    built = _built_samplers(config_name, model, samplers)
    cfg = SamplerEvalConfig(samples=samples, goals_per_map=goals or 10)
    return evaluate_scene(scene, f"{env.name}/p{pose_index}", config_name, built, cfg, seed=EVAL_SEED + 97 * env_index + pose_index, single_frame=single)


@lru_cache(maxsize=8)
def _built_samplers(config_name: str, model: str | None, names: tuple[str, ...]):
    from .common import SamplerSet
    from .sampler_metrics import SCALING_CONFIGS

    return SamplerSet(SCALING_CONFIGS[config_name], model).build(names)


def run_sampler_experiment(name: str, args, scale: dict) -> ResultStore:
    store = ResultStore(args.out / name / "rows.jsonl")
    samplers = tuple(s for s in args.samplers.split(",") if s)
    model = _model(args)
    if "cfu" in samplers and model is None:
        raise EvaluationError("no CFU model: pass --model (a .pt checkpoint or an exported folder)")
    configs = ["nominal"] if name != "scaling" else ["scale_v", "scale_dt", "scale_v_dt", "scale_v_dt_T"]
    n_envs = args.envs or scale["envs"]
    items = []
    for e in range(n_envs):
        for p in range(scale["poses"]):
            for c in configs:
                scene_key = f"polygon_{e:04d}/p{p}"
                if any(f"{scene_key}|{c}|{s}" in store for s in samplers) or f"{scene_key}|{c}|rejected" in store:
                    continue
                items.append((e, p, c, samplers, model, scale["samples"], scale.get("goals"), name == "single-frame"))
    for _item, rows in progress(map_unordered(_sampler_item, items, args.workers, args.backend, args.ray_address), desc=name, total=len(items), disable=False):
        for row in rows:
            store.add(row)
    return store


# -- navigation -------------------------------------------------------------------------------------


def _nav_item(item: tuple) -> dict:
    from .navigation_eval import NavEvalConfig, run_nav_item

    env_ref, task_index, trial, controller, budget, perception, model, keep = item
    grid, task, env_key = _nav_env(env_ref)
    key = f"{env_key}|t{task_index}|r{trial}|{controller}|{budget}|{perception}"
    row = run_nav_item(grid, task[task_index], key, controller, budget, perception, EVAL_SEED + 7919 * trial + 31 * task_index, model, NavEvalConfig())
    row["env"] = env_key
    row["task"] = task_index
    row["trial"] = trial
    if not keep:
        row["trajectory"] = None
    return row


def _nav_env(ref):
    """``ref``: an int (polygon index) or ``(path, start, goal)`` for a user map."""
    from ..maps import MapTask, load_map

    if isinstance(ref, int):
        env = _polygon_env(ref)
        return env.grid, env.tasks, env.name
    path, start, goal = ref
    grid, task = load_map(path)
    if start is not None and goal is not None:
        task = MapTask(tuple(start), tuple(goal), Path(path).stem)
    if task is None:
        raise EvaluationError(f"{path}: give --start and --goal for this map")
    rev_start = (task.goal[0], task.goal[1], task.start[2] + np.pi)
    return grid, [task, MapTask(rev_start, task.start[:2], task.name)], Path(path).stem


def run_navigation(args, scale: dict) -> ResultStore:
    store = ResultStore(args.out / "navigation" / "rows.jsonl")
    scale = dict(scale)
    if args.budgets:
        scale["budgets"] = tuple(int(b) for b in args.budgets.split(","))
    if args.trials:
        scale["trials"] = args.trials
    if args.perceptions:
        scale["perceptions"] = tuple(args.perceptions.split(","))
    model = _model(args)
    from ..controllers import CONTROLLER_NAMES

    controllers = tuple(args.controllers.split(",")) if args.controllers else CONTROLLER_NAMES
    if model is None:
        controllers = tuple(c for c in controllers if not c.startswith("cfu-"))
    refs: list = [(str(p), args.start, args.goal) for p in args.map] or list(range(args.envs or scale["envs"]))
    items = []
    kmax = max(scale["budgets"])
    for ref in refs:
        env_key = _nav_env(ref)[2] if not isinstance(ref, int) else f"polygon_{ref:04d}"
        for task_index in (0, 1):
            for trial in range(scale["trials"]):
                for perception in scale["perceptions"]:
                    for budget in scale["budgets"]:
                        for c in controllers:
                            key = f"{env_key}|t{task_index}|r{trial}|{c}|{budget}|{perception}"
                            if key not in store:
                                keep = trial == 0 and budget == kmax
                                items.append((ref, task_index, trial, c, budget, perception, model, keep))
    # Longest first keeps the workers busy to the end.
    items.sort(key=lambda it: -it[4])
    for _item, row in progress(map_unordered(_nav_item, items, args.workers, args.backend, args.ray_address), desc="navigation", total=len(items), disable=False):
        store.add(row)
    return store


def run(args: argparse.Namespace) -> int:
    from .report import write_tables, write_report
    from .figures import make_figures

    full = bool(args.full)
    todo = EXPERIMENTS[:4] if args.experiment == "all" else (args.experiment,)
    t0 = time.perf_counter()
    for name in todo:
        if name in ("uniformity", "scaling", "single-frame"):
            run_sampler_experiment(name, args, SCALES[name][int(full)])
        elif name == "navigation":
            run_navigation(args, SCALES[name][int(full)])
        if name in SCALES:
            overrides = {k: str(getattr(args, k)) for k in ("envs", "budgets", "trials", "perceptions") if getattr(args, k, None)}
            meta = {"mode": "full" if full else "quick", **SCALES[name][int(full)], **overrides, "overrides": overrides}
            write_tables(args.out, name, meta)
    if args.experiment in ("figures", "all"):
        make_figures(args.out, _model(args))
    if args.experiment in ("report", "all"):
        write_report(args.out, args.docs)
        print(f"wrote {args.docs}")
    print(json.dumps({"experiments": list(todo), "seconds": round(time.perf_counter() - t0, 1), "out": str(args.out)}))
    return 0
