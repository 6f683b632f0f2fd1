#!/usr/bin/env python3
"""Controller cycle times against a peer: our MPPI and CFU-MPPI (the shipped model) and pytorch-mppi
(from the package index) on the same bicycle dynamics, cost terms, K and T (12 by default, the paper's 1.2 s; the robot's 20: --horizon-s 2.0).

    python benchmarks/bench_controllers.py [--iters 200] [--threads 1,2] [--horizon-s 1.2] [--json out.json]

Every measurement runs in its own fresh process, one thread setting at a time: on a busy 2-core
machine torch's and onnxruntime's thread pools spin against each other when they share a process
(pytorch-mppi then took 300-800 ms here, 19 ms alone). The ratio is against the peer's best thread
setting. pytorch-mppi's cost is per step, so it gets the same distance, footprint-occupancy,
collision penalty and terminal terms but no early exit (its interface cannot see a rollout's
history); its "disc" row is the cheap two-disc obstacle cost, a machine calibration.

Every row also gives nanoseconds per sample-step: its p50 / (K x T). For the "ours-rollout-critics"
row that is the issue's figure: the rollout of K clamped control sequences plus the critics on
them (``cfu.dynamics.rollout`` and the cycle's ``TrajectoryCost``, exactly the calls of the MPPI
refinement, without the noise draw and the weighted update). For the controllers it is the whole
command over the same K x T (noise, update, sampler included), so the peer's figure is an upper
bound of its rollout + costs.

    python benchmarks/bench_controllers.py --iters 30 --threads 1 --ks 2048 --horizon-s 2.0   # the robot's K and T
"""

import argparse
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats, timeit  # noqa: E402

from cfu.controllers import ControllerConfig, make_controller  # noqa: E402
from cfu.costs import FootprintTable  # noqa: E402
from cfu.dynamics import rollout  # noqa: E402
from cfu.envs import BarnSettings, generate_barn_env  # noqa: E402
from cfu.inference import SessionConfig, load_sampler  # noqa: E402
from cfu.machine import in_fresh_process  # noqa: E402
from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan  # noqa: E402
from cfu.samplers import SampleRequest  # noqa: E402


def scene():
    rng = np.random.default_rng(0)
    env = generate_barn_env(rng, BarnSettings(0.2, 3))
    scan = simulate_scan(env.grid, np.array([1.5, 0.2, 0.1]), LidarSpec(720, 4.0))
    return local_map_from_scan(scan.ranges_m, scan.angles_rad, LocalMapSpec()), np.array([4.0, 0.5], np.float32)


def pytorch_mppi_cycle(lm, goal, cfg: ControllerConfig, k: int, threads: int):
    import torch
    from pytorch_mppi import MPPI

    torch.set_num_threads(threads)
    veh, cost = cfg.vehicle, cfg.cost
    table = FootprintTable(lm.costmap, lm.geometry, cost.footprint)
    flat = torch.from_numpy(table._flat)
    centres = torch.from_numpy(table.centres)
    g = lm.geometry
    h, w = g.shape
    inv = 1.0 / g.resolution_m
    goal_t = torch.from_numpy(goal)
    dt = cfg.dt_s

    def dynamics(s, u):
        a = u[:, 0].clamp(-veh.max_accel_mps2, veh.max_accel_mps2)
        d = u[:, 1].clamp(-veh.max_steer_rad, veh.max_steer_rad)
        v = s[:, 3]
        th = s[:, 2] + v / veh.wheelbase_m * torch.tan(d) * dt
        th = torch.remainder(th + torch.pi, 2 * torch.pi) - torch.pi
        return torch.stack([s[:, 0] + v * torch.cos(th) * dt, s[:, 1] + v * torch.sin(th) * dt, th, (v + a * dt).clamp(veh.min_speed_mps, veh.max_speed_mps)], 1)

    def occupancy(s):
        c, sn = torch.cos(s[:, 2]), torch.sin(s[:, 2])
        total = torch.zeros(len(s))
        for cx, cy in centres:
            col = torch.round((s[:, 0] + c * cx - sn * cy) * inv - (g.origin_xy_m[0] * inv + 0.5)).long()
            row = torch.round((h - 1) + g.origin_xy_m[1] * inv + 0.5 - (s[:, 1] + sn * cx + c * cy) * inv).long()
            inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
            total += torch.where(inside, flat[row.clamp(0, h - 1) * w + col.clamp(0, w - 1)], torch.zeros(()))
        return total / len(centres)

    critics = {c.name: c for c in cost.critics if c.enabled}
    w_dist, w_term = critics["goal_distance"].weight, critics["terminal"].weight
    obstacle = critics["obstacle"]
    threshold, penalty = obstacle.params["threshold"], obstacle.params["penalty"]

    def running(s, u):
        d2 = ((s[:, :2] - goal_t) ** 2).sum(1)
        o = occupancy(s)
        return w_dist * d2 + torch.where(o > threshold, torch.full_like(o, penalty), obstacle.weight * o)

    def terminal(states, actions):
        return w_term * ((states[..., -1, :2] - goal_t) ** 2).sum(-1).reshape(-1)

    sigma = torch.diag(torch.tensor([cfg.sigma[0] ** 2, cfg.sigma[1] ** 2]))
    ctrl = MPPI(dynamics, running, 4, sigma, num_samples=k, horizon=cfg.steps, lambda_=cfg.temperature, terminal_state_cost=terminal,
                u_min=torch.tensor([-veh.max_accel_mps2, -veh.max_steer_rad]), u_max=torch.tensor([veh.max_accel_mps2, veh.max_steer_rad]))
    state = torch.tensor([0.0, 0.0, 0.0, 1.5])
    return lambda: ctrl.command(state)


def pytorch_mppi_disc_cycle(k: int, threads: int):
    """pytorch-mppi with the cheap disc-obstacle cost the issue quotes (machine calibration)."""
    import torch
    from pytorch_mppi import MPPI

    torch.set_num_threads(threads)
    obs = torch.tensor([[2.0, 0.5], [3.0, -0.5]])
    goal = torch.tensor([4.0, 0.5])

    def dyn(s, u):
        v = s[:, 3]
        th = s[:, 2] + v / 0.324 * torch.tan(u[:, 1].clamp(-0.52, 0.52)) * 0.1
        return torch.stack([s[:, 0] + v * torch.cos(th) * 0.1, s[:, 1] + v * torch.sin(th) * 0.1, th, (v + u[:, 0] * 0.1).clamp(0.5, 2.5)], 1)

    def cost(s, u):
        return ((s[:, :2] - goal) ** 2).sum(1) + 1000.0 * (torch.cdist(s[:, :2], obs).min(1).values < 0.4)

    m = MPPI(dyn, cost, 4, torch.diag(torch.tensor([0.25, 0.01])), num_samples=k, horizon=12, lambda_=0.5)
    state = torch.tensor([0.0, 0.0, 0.0, 1.5])
    return lambda: m.command(state)


def rollout_critics_cycle(lm, goal, cfg: ControllerConfig, k: int):
    """The refinement's rollout + critics alone: K clamped perturbed control sequences (drawn
    once) rolled out from the robot's state and scored by this cycle's critics."""
    ctrl = make_controller("mppi", cfg, seed=0)
    cost = ctrl.cost_function(goal, lm)
    speed = 1.5
    controls = ctrl.perturb.sample(SampleRequest(speed, cfg.dt_s, cfg.steps, lm), k, np.random.default_rng(0)).controls
    state0 = np.array([0.0, 0.0, 0.0, speed], np.float32)
    return lambda: cost(rollout(state0, controls, cfg.dt_s, cfg.vehicle, clamped=True))


def ns_per_sample_step(p50_ms: float, k: int, steps: int) -> float:
    """A p50 [ms] spread over ``k`` samples of ``steps`` steps: nanoseconds per sample-step."""
    if k < 1 or steps < 1:
        raise ValueError(f"k and steps must be >= 1, got k={k}, steps={steps}")
    return round(p50_ms * 1e6 / (k * steps), 1)


def _measure(job: tuple) -> dict:
    """One row, in this (fresh) process: ``(kind, k, threads, iters, model, horizon_s)``."""
    kind, k, threads, iters, model, horizon_s = job
    os.environ["OMP_NUM_THREADS"] = str(threads)
    lm, goal = scene()
    cfg = ControllerConfig(budget=k) if horizon_s is None else ControllerConfig(budget=k, horizon_s=horizon_s)
    steps = 12 if kind == "pytorch-mppi-disc" else cfg.steps
    if kind == "ours-rollout-critics":
        fn = rollout_critics_cycle(lm, goal, cfg, k)
    elif kind == "ours-mppi":
        c = make_controller("mppi", cfg, seed=0)
        fn = lambda: c.command(1.5, goal, lm)  # noqa: E731
    elif kind == "ours-cfu-mppi":
        sampler = load_sampler(cfg.steps, cfg.vehicle, SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=threads), path=model or None)
        c = make_controller("cfu-mppi", cfg, {"cfu": sampler}, seed=0)
        fn = lambda: c.command(1.5, goal, lm)  # noqa: E731
    elif kind == "pytorch-mppi":
        fn = pytorch_mppi_cycle(lm, goal, cfg, k, threads)
    elif kind == "pytorch-mppi-disc":
        fn = pytorch_mppi_disc_cycle(k, threads)
    else:
        raise ValueError(kind)
    row = stats(timeit(fn, iters, warmup=10))
    row.update(kind=kind, k=k, steps=steps, threads=threads, ns_per_sample_step=ns_per_sample_step(row["p50_ms"], k, steps),
               load_avg=[round(v, 2) for v in os.getloadavg()])
    return row


def _measure_job(job: tuple) -> dict:
    """One row; a missing optional peer is a row that says how to install it."""
    try:
        return _measure(job)
    except ImportError as exc:
        return {"kind": job[0], "k": job[1], "threads": job[2], "error": f"{exc} (pip install 'cfu-onboard[bench]')"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--threads", default="1,2", help="intra-op thread settings (onnxruntime, torch), each in its own process")
    p.add_argument("--ks", default="128,1024,4096")
    p.add_argument("--model", default="", help="a sampler graph (default: the shipped one for the 12-step horizon)")
    p.add_argument("--horizon-s", type=float, default=None, help="horizon [s] (default: ControllerConfig's, 1.2 s = 12 steps; the robot's 2.0 s = 20)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    ks = [int(k) for k in args.ks.split(",")]
    steps = (ControllerConfig() if args.horizon_s is None else ControllerConfig(horizon_s=args.horizon_s)).steps
    head = machine()
    print(f"machine: {head['cpu']}, {head['cores']} cores, load {head['load_avg']}, threads {threads} (each in its own process), "
          f"T = {steps} steps", flush=True)
    rows = []
    for k in ks:
        for t in threads:
            for kind in ("ours-rollout-critics", "ours-mppi", "ours-cfu-mppi", "pytorch-mppi") + (("pytorch-mppi-disc",) if k == max(ks) else ()):
                iters = args.iters if kind.startswith("ours") else max(30, args.iters // 4)
                rows.append(in_fresh_process(_measure_job, (kind, k, t, iters, args.model, args.horizon_s)))
                r = rows[-1]
                print(f"  {kind:20s} K={k:5d} threads={t}: " + (f"p50 {r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms, {r['ns_per_sample_step']:.0f} ns per sample-step "
                      f"(T={r['steps']}), load {r['load_avg'][0]}" if "p50_ms" in r else r["error"]), flush=True)
    best: dict[tuple[str, int], dict] = {}
    for r in rows:
        if "p50_ms" in r:
            key = (r["kind"], r["k"])
            if key not in best or r["p50_ms"] < best[key]["p50_ms"]:
                best[key] = r
    ratios = {}
    for k in ks:
        ours, peer = best.get(("ours-mppi", k)), best.get(("pytorch-mppi", k))
        if ours and peer:
            ratios[f"K{k}"] = {"peer_best_p50_over_ours_best_p50": round(peer["p50_ms"] / ours["p50_ms"], 2),
                               "peer_threads": peer["threads"], "ours_threads": ours["threads"]}
    per_step = {f"K{k}": {kind: best[(kind, k)]["ns_per_sample_step"] for kind in ("ours-rollout-critics", "ours-mppi", "pytorch-mppi") if (kind, k) in best}
                for k in ks}
    for label, figures in per_step.items():
        print(f"ns per sample-step at {label}, T={steps}: " + ", ".join(f"{kind} {v:.0f}" for kind, v in figures.items()), flush=True)
    dump({"machine": head, "iters": args.iters, "horizon_steps": steps, "rows": rows, "ratio_to_peer_best": ratios,
          "ns_per_sample_step_best": per_step}, args.json)


if __name__ == "__main__":
    main()
