"""``cfu-bench-latency``: the robot's control-cycle latency, MPPI, CU-MPPI and CFU-MPPI side by side.

The cycle is the robot's (``--config``, default ``config/robot.yaml``): its budget K, its horizon
and time step (the sampler graph unrolled for that many steps), its local map. A cycle is
perception (one S2 revolution -> local SDF/costmap) plus the controller's command. For each
intra-op thread count (``--threads 1,2``) one fresh process measures the three controllers
interleaved, cycle by cycle, so they share the machine's state and their ratios are fair;
perception alone and a K sweep follow. The people tracker (``cfu.tracking``) is timed on its own:
one ``Tracker.update`` of a 1600-beam scan with 20 people walking in a room. Nothing here needs torch: the paper-size network
is timed from a folder exported with ``export-model --random-init paper --steps T --out DIR``
(``--paper-model DIR``).

Every report starts with the machine: CPU model, load average, cores, thread settings and
library versions. JSON and Markdown out (``--out``).

    cfu-bench-latency [--config config/robot.yaml] [--threads 1,2] [--iters 500] [--ks 256,1024,2048,4096]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cfu import jit
from cfu.controllers import make_controller
from cfu.dynamics import rollout
from cfu.inference import SessionConfig, make_session
from cfu.machine import describe, in_fresh_process
from cfu.perception import LidarSpec, local_map_from_scan, simulate_scan
from cfu.samplers import SampleRequest, cuniform_sampler

__all__ = ["main", "measure", "measure_tracker", "machine_header"]

#: The robot service's configuration (systemd/cfu-onboard.service): the default where it exists.
SERVICE_CONFIG = Path("/etc/cfu-onboard/robot.yaml")

F32 = np.float32
CONTROLLERS = ("mppi", "cu-mppi", "cfu-mppi")


def machine_header(threads: int | None = None) -> dict:
    """What a number was measured on (printed first by every benchmark)."""
    import onnxruntime as ort

    d = describe()
    d.update(onnxruntime=ort.__version__, providers=ort.get_available_providers(), platform=platform.platform(),
             omp_num_threads=os.environ.get("OMP_NUM_THREADS"), intra_op_threads=threads)
    return d


def _scene():
    """One S2 revolution (1600 beams, 12 m) in a cluttered BARN-style map, robot mid-field."""
    from cfu.envs import BarnSettings, generate_barn_env

    env = generate_barn_env(np.random.default_rng(0), BarnSettings(0.25, 3))
    return simulate_scan(env.grid, np.array([2.5, 0.3, 0.2]), LidarSpec(n_beams=1600, max_range_m=12.0))


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": len(a)}


def measure(config_path: str | None, threads: int, iters: int, ks: tuple[int, ...], model: str | None, warmup: int = 30,
            route: bool = False) -> dict:
    """All measurements at one thread count, in this process (see the module docstring)."""
    from dataclasses import replace

    from .config import load_config
    from .planner import load_robot_sampler, planning_mpc

    cfg = load_config(config_path)
    cfg = replace(cfg, model=replace(cfg.model, path=model or cfg.model.path, session=replace(cfg.model.session, intra_op_threads=threads, providers=("CPUExecutionProvider",))))
    mpc = planning_mpc(cfg)  # as the robot plans (its steering rate limit included)
    spec = cfg.control.local_map
    scan = _scene()
    cfu = load_robot_sampler(cfg, mpc)
    session = cfu.info
    samplers: dict[str, Any] = {"c-uniform": cuniform_sampler(mpc.vehicle), "cfu": cfu}  # a PolicySampler and an OnnxSampler
    goal = np.array([3.5, 0.8], F32)

    # --route: every cycle follows a route to the goal (the route critics of config/sim_route.yaml
    # added where the configuration has none), as a robot on a mapped floor plans.
    path = np.column_stack([np.linspace(0.0, 3.5, 36), np.linspace(0.0, 0.8, 36)]).astype(F32)
    robot_critics = mpc.cost.critics
    if route:
        mpc = replace(mpc, cost=replace(mpc.cost, critics=_route_critics(mpc)))

    def cycle(ctrl, k):
        lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, spec, max_range_m=cfg.lidar.max_range_m)
        return ctrl.command(1.0, goal, lm, path_xy=path if route else None, budget=k, steer_rad=0.0)

    out: dict[str, Any] = {"machine": machine_header(threads), "config": str(config_path), "budget": mpc.budget, "steps": mpc.steps, "dt_s": mpc.dt_s,
           "model": str(session.path), "threads": threads, "iters": iters, "kernels": jit.describe(), "route": route}
    # 1. The robot's budget: the three controllers interleaved, cycle by cycle.
    ctrls = {name: make_controller(name, mpc, samplers, seed=0) for name in CONTROLLERS}
    times: dict[str, list[float]] = {name: [] for name in ctrls}
    parts: dict[str, list[dict]] = {name: [] for name in ctrls}
    for c in ctrls.values():
        for _ in range(warmup):
            cycle(c, mpc.budget)
    for _ in range(iters):
        for name, c in ctrls.items():
            t0 = time.perf_counter()
            res = cycle(c, mpc.budget)
            times[name].append((time.perf_counter() - t0) * 1000.0)
            parts[name].append(res.seconds)
    out["cycle"] = {name: _stats(v) for name, v in times.items()}
    out["parts_p50_ms"] = {name: {k: round(1000 * float(np.median([p[k] for p in ps])), 3) for k in ps[0]} for name, ps in parts.items()}
    base = out["cycle"]["mppi"]
    out["ratio_to_mppi"] = {name: {q: round(s[q] / base[q], 3) for q in ("p50", "p99")} for name, s in out["cycle"].items()}
    # 1b. Rollout + critics alone (the refinement's two calls on K perturbations, no noise draw or
    # update), per sample-step (K x T bicycle steps, each scored by every critic): the robot's
    # critics, and with a route ahead the route critics of config/sim_route.yaml as well.
    lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, spec, max_range_m=cfg.lidar.max_range_m)
    controls = ctrls["mppi"].perturb.sample(SampleRequest(1.0, mpc.dt_s, mpc.steps, lm), mpc.budget, np.random.default_rng(0)).controls
    state0 = np.array([0.0, 0.0, 0.0, 1.0], F32)
    per_step = 1e6 / (mpc.budget * mpc.steps)  # ms -> ns per sample-step
    out["rollout_critics"], out["ns_per_sample_step"] = {}, {}
    for label, critics, route_xy in (("robot critics", robot_critics, None), ("route critics", _route_critics(mpc), path)):
        ctrl = make_controller("mppi", replace(mpc, cost=replace(mpc.cost, critics=critics)), samplers, seed=0)
        cost = ctrl.cost_function(goal, lm, route_xy)
        rc = []
        for i in range(warmup + iters):
            t0 = time.perf_counter()
            cost(rollout(state0, controls, mpc.dt_s, mpc.vehicle, clamped=True))
            if i >= warmup:
                rc.append((time.perf_counter() - t0) * 1000.0)
        ctrl.close()
        out["rollout_critics"][label] = _stats(rc)
        out["ns_per_sample_step"][label] = round(out["rollout_critics"][label]["p50"] * per_step, 1)
    out["ns_per_sample_step"]["cycles"] = {name: round(s["p50"] * per_step, 1) for name, s in out["cycle"].items()}
    # 2. Perception alone.
    per = []
    for _ in range(iters):
        t0 = time.perf_counter()
        local_map_from_scan(scan.ranges_m, scan.angles_rad, spec, max_range_m=cfg.lidar.max_range_m)
        per.append((time.perf_counter() - t0) * 1000.0)
    out["perception"] = _stats(per)
    # 3. A K sweep (MPPI and CFU-MPPI interleaved).
    out["sweep"] = {}
    sweep_iters = max(50, iters // 4)
    for k in ks:
        row: dict[str, Any] = {}
        pair = {"mppi": make_controller("mppi", mpc, samplers, seed=0), "cfu-mppi": make_controller("cfu-mppi", mpc, samplers, seed=0)}
        tt: dict[str, list[float]] = {n: [] for n in pair}
        for c in pair.values():
            for _ in range(10):
                cycle(c, k)
        for _ in range(sweep_iters):
            for n, c in pair.items():
                t0 = time.perf_counter()
                cycle(c, k)
                tt[n].append((time.perf_counter() - t0) * 1000.0)
        for n, v in tt.items():
            row[n] = _stats(v)
        row["ratio_p50"] = round(row["cfu-mppi"]["p50"] / row["mppi"]["p50"], 3)
        out["sweep"][str(k)] = row
    return out


def _route_critics(mpc):
    """The robot's critics plus config/sim_route.yaml's route critics (path_align, path_angle)."""
    from cfu.critics import CriticConfig

    have = {c.name for c in mpc.cost.critics}
    extra = (CriticConfig("path_align", weight=5.0, params={"point_step": 4}), CriticConfig("path_angle", weight=2.0, params={"point_step": 4}))
    return tuple(mpc.cost.critics) + tuple(c for c in extra if c.name not in have)


def _people_scans(n_scans: int, n_people: int = 20, n_beams: int = 1600) -> tuple[list[np.ndarray], tuple[float, float]]:
    """World-frame returns of a LiDAR at rest in a 16 x 12 m room (12 m range) with ``n_people``
    discs walking to and fro at 1 m/s on parallel lanes, one scan per 0.1 s."""
    from cfu.crowd import cast_discs
    from cfu.maps import GridGeometry, OccupancyGrid

    geometry = GridGeometry((240, 320), 0.05, (-8.0, -6.0))
    occupied = np.zeros(geometry.shape, bool)
    occupied[[0, -1], :] = occupied[:, [0, -1]] = True
    sensor = (0.5, 0.0)
    background = simulate_scan(OccupancyGrid(occupied, geometry), np.array([*sensor, 0.0]), LidarSpec(n_beams=n_beams, max_range_m=12.0))
    lanes = np.arange(n_people)
    cos, sin = np.cos(background.angles_rad), np.sin(background.angles_rad)
    scans = []
    for k in range(n_scans):
        phase = (0.01 * k + 0.37 * lanes) % 2.0
        centres = np.column_stack([-7.0 + 0.7 * lanes, -5.0 + 10.0 * np.where(phase < 1.0, phase, 2.0 - phase)])
        r = cast_discs(sensor, background.angles_rad, centres, np.full(n_people, 0.25), background.ranges_m, 12.0)
        hit = np.isfinite(r) & (r > 0)
        scans.append(np.column_stack([sensor[0] + r[hit] * cos[hit], sensor[1] + r[hit] * sin[hit]]))
    return scans, sensor


def measure_tracker(iters: int = 200, warmup: int = 20) -> dict:
    """The cost of one :meth:`cfu.tracking.Tracker.update` (1600 beams, 20 people), in this process."""
    from cfu.tracking import Tracker

    scans, sensor = _people_scans(warmup + iters)
    tracker = Tracker()
    ms = []
    for k, points in enumerate(scans):
        t0 = time.perf_counter()
        tracker.update(points, 0.1 * k, sensor)
        if k >= warmup:
            ms.append((time.perf_counter() - t0) * 1000.0)
    return {"machine": describe(), "beams": 1600, "people": 20, "returns_p50": int(np.median([len(s) for s in scans])),
            "tracks": len(tracker.tracks), "moving": len(tracker.moving(0.1 * (len(scans) - 1))), "update": _stats(ms)}


def _paper_row(paper_dir: Path, threads: int, iters: int, steps: int, k: int) -> dict:
    """The paper-size network's sampler graph (exported separately, untrained: latency only)."""
    info = make_session(paper_dir / "sampler.onnx", SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=threads))
    assert info.metadata is not None, f"{paper_dir / 'sampler.onnx'}: no metadata"
    t = info.metadata.sampler_steps
    rng = np.random.default_rng(0)
    feeds = {"sdf": np.zeros((1, 121, 121), F32) + 1.0, "uniforms": rng.random((t, k), dtype=F32), "jitter": np.zeros((t, k), F32),
             "speed": np.array([1.0], F32), "dt": np.array([0.1], F32)}
    ms = []
    for _ in range(min(iters, 20)):
        t0 = time.perf_counter()
        info.run(feeds)
        ms.append((time.perf_counter() - t0) * 1000.0)
    return {"steps": t, "k": k, "sampler_graph": _stats(ms), "note": "" if t == steps else f"exported for {t} steps, the robot runs {steps}"}


def _markdown(report: dict) -> str:
    m = report["runs"][0]["machine"]
    lines = ["# Control-cycle latency", "",
             f"- machine: {m['cpu']}, {m['cores']} cores, load average {m['load_avg']} at the start; {m['platform']}",
             f"- onnxruntime {m['onnxruntime']} (CPU provider), numpy {m['numpy']}, Python {m['python']}; OMP_NUM_THREADS={m['omp_num_threads']}",
             f"- configuration {report['config']}: budget K = {report['runs'][0]['budget']}, horizon {report['runs'][0]['steps']} steps of {report['runs'][0]['dt_s']} s; "
             f"model {report['runs'][0]['model']}", ""]
    for r in report["runs"]:
        if "error" in r:
            lines += [f"## {r.get('threads')} thread(s): failed ({r['error']})", ""]
            continue
        lines += [f"## {r['threads']} intra-op thread(s), {r['iters']} interleaved cycles each" + (", on a route (route critics on)" if r.get("route") else ""), "",
                  "| controller | cycle p50 | p90 | p99 | max | ratio to MPPI (p50 / p99) |", "|---|---|---|---|---|---|"]
        for name, s in r["cycle"].items():
            ratio = r["ratio_to_mppi"][name]
            lines.append(f"| {name} | {s['p50']:.2f} | {s['p90']:.2f} | {s['p99']:.2f} | {s['max']:.2f} | {ratio['p50']:.2f} / {ratio['p99']:.2f} |")
        p = r["perception"]
        lines += ["", f"Perception alone: {p['p50']:.2f} / {p['p99']:.2f} ms (p50 / p99). Parts of a cycle (p50 ms): "
                  + "; ".join(f"{n}: " + ", ".join(f"{k} {v}" for k, v in parts.items()) for n, parts in r["parts_p50_ms"].items()), "",
                  "| K | MPPI p50 / p99 | CFU-MPPI p50 / p99 | ratio p50 |", "|---|---|---|---|"]
        for k, row in r["sweep"].items():
            lines.append(f"| {k} | {row['mppi']['p50']:.2f} / {row['mppi']['p99']:.2f} | {row['cfu-mppi']['p50']:.2f} / {row['cfu-mppi']['p99']:.2f} | {row['ratio_p50']:.2f} |")
        lines.append("")
        ns = r["ns_per_sample_step"]
        lines += [f"Rollout + critics alone (K = {r['budget']}, T = {r['steps']}, {r['kernels']}): "
                  + "; ".join(f"{label} p50 {s['p50']:.2f} ms = {ns[label]:.0f} ns per sample-step" for label, s in r["rollout_critics"].items())
                  + ". Whole cycles over the same K x T: " + ", ".join(f"{n} {v:.0f}" for n, v in ns["cycles"].items()) + " ns.", ""]
    if report.get("paper"):
        pp = report["paper"]
        lines += ["## Paper-size network (untrained; latency only)", "", f"Sampler graph, K = {pp['k']}, {pp['steps']} steps: p50 {pp['sampler_graph']['p50']:.1f} ms, "
                  f"p99 {pp['sampler_graph']['p99']:.1f} ms (n = {pp['sampler_graph']['n']}). {pp['note']}", ""]
    if report.get("tracker"):
        lines += [_tracker_line(report["tracker"]), ""]
    lines += ["All times in ms. Cycle = perception + the controller's command at the robot's budget; CFU-MPPI and CU-MPPI split it 50/50 "
              "between their sampler and the MPPI refinement. Each thread setting ran in its own process."]
    return "\n".join(lines) + "\n"


def _tracker_line(tr: dict) -> str:
    if "error" in tr:
        return f"People tracker: failed ({tr['error']})"
    u = tr["update"]
    return (f"People tracker (cfu.tracking): one update of {tr['beams']} beams ({tr['returns_p50']} returns), {tr['people']} people: "
            f"p50 {u['p50']:.2f} ms, p90 {u['p90']:.2f} ms, p99 {u['p99']:.2f} ms, max {u['max']:.2f} ms (n = {u['n']}; "
            f"{tr['moving']} moving tracks at the end).")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cfu-bench-latency", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=None, help=f"robot configuration (default: {SERVICE_CONFIG} where it exists, else config/robot.yaml)")
    p.add_argument("--model", default=None, help="a sampler graph (default: the configuration's, i.e. the shipped one for its horizon)")
    p.add_argument("--paper-model", type=Path, default=None, help="folder of an exported paper-size network (export-model --random-init paper)")
    p.add_argument("--threads", default="1,2", help="intra-op thread counts, each in its own process (default 1,2)")
    p.add_argument("--ks", default="256,1024,2048,4096", help="budgets of the K sweep")
    p.add_argument("--iters", type=int, default=500)
    p.add_argument("--route", action="store_true", help="every cycle follows a route to the goal, with the route critics (path_align, path_angle)")
    p.add_argument("--out", type=Path, default=Path("results/latency"))
    args = p.parse_args(argv)
    from .cli import _default_config

    found = next((c for c in (SERVICE_CONFIG, _default_config(False)) if c is not None and Path(c).exists()), None)
    config = args.config or (str(found) if found else None)
    if config is None:
        print(f"cfu-bench-latency: no configuration: give --config (the service's is {SERVICE_CONFIG})", file=sys.stderr)
        return 2
    ks = tuple(int(k) for k in args.ks.split(","))
    header = machine_header()
    print(f"machine: {header['cpu']}, {header['cores']} cores, load {header['load_avg']}, onnxruntime {header['onnxruntime']}", file=sys.stderr)
    runs = []
    for threads in (int(t) for t in args.threads.split(",")):
        print(f"measuring at {threads} intra-op thread(s) in a fresh process ...", file=sys.stderr)
        runs.append(in_fresh_process(measure, config, threads, args.iters, ks, args.model, 30, args.route))
    report = {"config": config, "runs": runs}
    failed = [r["error"] for r in runs if "error" in r]
    if failed:
        print(f"cfu-bench-latency: the measurement failed: {failed[0]}", file=sys.stderr)
        return 1
    print("measuring the people tracker in a fresh process ...", file=sys.stderr)
    report["tracker"] = in_fresh_process(measure_tracker, args.iters)
    if args.paper_model is not None and runs and "steps" in runs[0]:
        report["paper"] = _paper_row(args.paper_model, int(args.threads.split(",")[0]), args.iters, runs[0]["steps"], runs[0]["budget"] // 2)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "latency.json").write_text(json.dumps(report, indent=1))
    md = _markdown(report)
    (args.out / "latency.md").write_text(md)
    print(md)
    return 0 if all("error" not in r for r in runs) and "error" not in report["tracker"] else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
