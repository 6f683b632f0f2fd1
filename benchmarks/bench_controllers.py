#!/usr/bin/env python3
"""Controller cycle times: MPPI at K = 4096 (T = 12), one full CFU-MPPI cycle (2048 CFU + 2048
MPPI, horizon 1.2 s at 0.1 s) with the shipped default model, and pytorch-mppi (from the package
index) on the same bicycle dynamics, cost terms, K and T, in the same process.

    python benchmarks/bench_controllers.py [--iters 300] [--json out.json]

pytorch-mppi's cost is per step, so it gets the same distance, footprint-occupancy, collision
penalty and terminal terms but no early exit (its interface cannot see a rollout's history).
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import dump, machine, stats, timeit  # noqa: E402

from cfu.controllers import ControllerConfig, make_controller  # noqa: E402
from cfu.costs import FootprintTable  # noqa: E402
from cfu.envs import BarnSettings, generate_barn_env  # noqa: E402
from cfu.inference import OnnxSampler, SessionConfig, default_model_dir, make_session  # noqa: E402
from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan  # noqa: E402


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

    def running(s, u):
        d2 = ((s[:, :2] - goal_t) ** 2).sum(1)
        o = occupancy(s)
        return cost.distance.weight * d2 + torch.where(o > cost.obstacle.threshold, torch.full_like(o, cost.obstacle.penalty), cost.obstacle.weight * o)

    def terminal(states, actions):
        return cost.terminal.weight * ((states[..., -1, :2] - goal_t) ** 2).sum(-1).reshape(-1)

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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--threads", type=int, default=2, help="onnxruntime / torch intra-op threads")
    p.add_argument("--model", default=str(default_model_dir() / "sampler_T12.onnx"))
    p.add_argument("--json", default=None)
    args = p.parse_args()
    lm, goal = scene()
    results: dict = {"machine": machine(), "iters": args.iters}
    cfg = ControllerConfig(budget=4096)
    mppi = make_controller("mppi", cfg, seed=0)
    results["ours_mppi_K4096_T12"] = stats(timeit(lambda: mppi.command(1.5, goal, lm), args.iters))
    for k in (128, 1024):
        c = make_controller("mppi", ControllerConfig(budget=k), seed=0)
        results[f"ours_mppi_K{k}_T12"] = stats(timeit(lambda: c.command(1.5, goal, lm), args.iters))
    info = make_session(args.model, SessionConfig(intra_op_threads=args.threads))
    cfu = OnnxSampler(info, cfg.vehicle)
    cfu_mppi = make_controller("cfu-mppi", cfg, cfu_sampler=cfu, seed=0)
    results["ours_cfu_mppi_2048+2048"] = stats(timeit(lambda: cfu_mppi.command(1.5, goal, lm), args.iters))
    results["ours_cfu_mppi_2048+2048"]["provider"] = info.provider
    parts = [cfu_mppi.command(1.5, goal, lm).seconds for _ in range(50)]
    results["ours_cfu_mppi_parts_p50_ms"] = {k: round(1000 * float(np.median([p[k] for p in parts])), 3) for k in parts[0]}
    try:
        peer = pytorch_mppi_cycle(lm, goal, cfg, 4096, args.threads)
        results["pytorch_mppi_K4096_T12"] = stats(timeit(peer, max(50, args.iters // 3)))
        peer128 = pytorch_mppi_cycle(lm, goal, cfg, 128, args.threads)
        results["pytorch_mppi_K128_T12"] = stats(timeit(peer128, max(50, args.iters // 3)))
        results["pytorch_mppi_disc_cost_K4096_T12"] = stats(timeit(pytorch_mppi_disc_cycle(4096, args.threads), max(50, args.iters // 3)))
        results["speedup_vs_pytorch_mppi_K4096_p50"] = round(results["pytorch_mppi_K4096_T12"]["p50_ms"] / results["ours_mppi_K4096_T12"]["p50_ms"], 2)
        results["speedup_vs_pytorch_mppi_K4096_p99"] = round(results["pytorch_mppi_K4096_T12"]["p99_ms"] / results["ours_mppi_K4096_T12"]["p99_ms"], 2)
    except ImportError:
        results["pytorch_mppi"] = "not installed: pip install 'cfu-onboard[bench]'"
    results["targets"] = {"cfu_mppi_4096_p99_ms": 30.0, "mppi_4096_p99_ms": 5.0}
    dump(results, args.json)


if __name__ == "__main__":
    main()
