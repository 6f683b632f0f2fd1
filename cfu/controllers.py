"""MPPI, Log-MPPI and the hybrids CU-MPPI, CU-LogMPPI, CFU-MPPI, CFU-LogMPPI (paper Algorithm 2).

One :class:`Controller` covers all six: an optional *initialiser* (C-Uniform or CFU sampler) draws
``split * K`` steering sequences at the current speed and the cheapest becomes the nominal
sequence; then ``n_opt`` MPPI iterations with the remaining samples (Gaussian or NLN noise)
refine it; the first control is executed and the nominal is shifted for the next cycle (warm
start). Without an initialiser (plain MPPI / Log-MPPI) all ``K`` samples refine the warm-started
nominal. Everything happens in the local frame: the robot at the origin facing +x at speed v.

The MPPI update is ``U <- U + sum_k w_k dU_k`` with ``w = softmax(-S / lambda)`` and ``dU_k``
the perturbation actually applied (after clamping), then clamped again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .costs import CostConfig, FootprintTable, TrajectoryCost
from .dynamics import BicycleParams, rollout
from .perception import LocalMap
from .samplers import GaussianSampler, NLNSampler, PolicySampler, PrefetchedNormals, Rollouts, SampleRequest

__all__ = ["ControllerConfig", "Controller", "ControlResult", "mppi_weights", "CONTROLLER_NAMES", "make_controller"]

F32 = np.float32
CONTROLLER_NAMES = ("mppi", "log-mppi", "cu-mppi", "cu-logmppi", "cfu-mppi", "cfu-logmppi")


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of every controller (reference values of the paper)."""

    budget: int = field(default=4096, metadata={"range": (2, 10**6)})
    split: float = field(default=0.5, metadata={"range": (0.0, 1.0)})  # share of the budget for the initialiser
    horizon_s: float = field(default=1.2, metadata={"range": (0.01, 60.0)})
    dt_s: float = field(default=0.1, metadata={"range": (1e-3, 10.0)})
    temperature: float = field(default=0.5, metadata={"range": (1e-9, None)})
    sigma: tuple[float, float] = (0.5, 0.1)  # accel [m/s^2], steer [rad]
    n_opt: int = field(default=1, metadata={"range": (0, 100)})
    ln_mean: float = field(default=1.0, metadata={"range": (1e-6, None)})
    ln_std: float = field(default=2.0, metadata={"range": (0.0, None)})
    warm_start_candidate: bool = True  # hybrids also consider the shifted previous nominal
    prefetch_noise: bool = True  # draw the next perturbations in a background thread (same values)
    vehicle: BicycleParams = BicycleParams(min_speed_mps=0.5, max_speed_mps=2.5)
    cost: CostConfig = CostConfig()

    @property
    def steps(self) -> int:
        return max(1, int(round(self.horizon_s / self.dt_s)))


@dataclass
class ControlResult:
    """One cycle's command and diagnostics."""

    accel_mps2: float
    steer_rad: float
    nominal: np.ndarray  # (T, 2) after the update
    best_states: np.ndarray  # (T + 1, 4) rollout of the executed nominal
    init_rollouts: Rollouts | None
    init_costs: np.ndarray | None
    min_cost: float
    collision_free_fraction: float
    seconds: dict


def mppi_weights(costs: np.ndarray, temperature: float) -> np.ndarray:
    """``softmax(-S / lambda)``, shifted by the minimum for numerical safety."""
    z = -(costs.astype(np.float64) - costs.min()) / temperature
    w = np.exp(z)
    return (w / w.sum()).astype(F32)


class Controller:
    """A sampling-based MPC step; see the module docstring."""

    def __init__(self, name: str, config: ControllerConfig, initialiser: PolicySampler | None = None, rng: np.random.Generator | None = None):
        if name not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {name!r}; choose from {CONTROLLER_NAMES}")
        if name.startswith(("cu-", "cfu-")) and initialiser is None:
            raise ValueError(f"{name} needs an initialiser sampler")
        self.name = name
        self.config = config
        self.initialiser = initialiser if name.startswith(("cu-", "cfu-")) else None
        noise_cls = NLNSampler if name.endswith(("log-mppi", "logmppi")) else GaussianSampler
        kwargs = {"ln_mean": config.ln_mean, "ln_std": config.ln_std} if noise_cls is NLNSampler else {}
        self.perturb = noise_cls(params=config.vehicle, sigma=config.sigma, **kwargs)
        self.rng = rng or np.random.default_rng()
        # The perturbations come from their own stream (drawn a block ahead in the background
        # when ``prefetch_noise``): the same values either way.
        stream = np.random.default_rng(self.rng.integers(1 << 62))
        self.normals = PrefetchedNormals(stream) if config.prefetch_noise else stream
        self.nominal = np.zeros((config.steps, 2), F32)

    def reset(self) -> None:
        self.nominal = np.zeros((self.config.steps, 2), F32)

    def _shift(self, u: np.ndarray) -> np.ndarray:
        return np.concatenate([u[1:], u[-1:]], axis=0)

    def command(self, speed_mps: float, goal_xy: np.ndarray, local_map: LocalMap) -> ControlResult:
        """One control cycle for the robot at the local origin moving at ``speed_mps``."""
        cfg = self.config
        t0 = time.perf_counter()
        seconds: dict[str, float] = {}
        table = FootprintTable(local_map.costmap, local_map.geometry, cfg.cost.footprint)
        cost = TrajectoryCost(cfg.cost, table, goal_xy)
        seconds["cost_table"] = time.perf_counter() - t0
        state0 = np.array([0.0, 0.0, 0.0, speed_mps], F32)
        steps = cfg.steps
        k_init = int(round(cfg.split * cfg.budget)) if self.initialiser is not None else 0
        k_mppi = max(cfg.budget - k_init, 2)
        nominal = self.nominal
        init_rollouts = init_costs = None
        if self.initialiser is not None:
            t1 = time.perf_counter()
            # Steering sequences drawn at (nearly) zero speed would all be the same point.
            request = SampleRequest(max(speed_mps, cfg.vehicle.min_speed_mps), cfg.dt_s, steps, local_map)
            init_rollouts = self.initialiser.sample(request, k_init, self.rng)
            seconds["init_sample"] = time.perf_counter() - t1
            t2 = time.perf_counter()
            init_costs = cost(init_rollouts.states).total
            best = int(np.argmin(init_costs))
            nominal = init_rollouts.controls[best].copy()
            if cfg.warm_start_candidate:
                prev = rollout(state0, self.nominal[None], cfg.dt_s, cfg.vehicle)
                if cost(prev).total[0] < init_costs[best]:
                    nominal = self.nominal.copy()
            seconds["init_cost"] = time.perf_counter() - t2
        t3 = time.perf_counter()
        n_iter = cfg.n_opt if self.initialiser is not None else max(cfg.n_opt, 1)
        collision_free = np.nan
        for _ in range(n_iter):
            samples = self.perturb.sample(SampleRequest(speed_mps, cfg.dt_s, steps, local_map, nominal), k_mppi, self.normals)
            terms = cost(samples.states)
            w = mppi_weights(terms.total, cfg.temperature)
            nominal = nominal + np.tensordot(w, samples.noise, axes=1)
            nominal[:, 0] = np.clip(nominal[:, 0], -cfg.vehicle.max_accel_mps2, cfg.vehicle.max_accel_mps2)
            nominal[:, 1] = np.clip(nominal[:, 1], -cfg.vehicle.max_steer_rad, cfg.vehicle.max_steer_rad)
            collision_free = float(1.0 - terms.collided.mean())
        seconds["mppi"] = time.perf_counter() - t3
        best_states = rollout(state0, nominal[None], cfg.dt_s, cfg.vehicle)[0]
        min_cost = float(cost(best_states[None]).total[0])
        self.nominal = self._shift(nominal)
        seconds["total"] = time.perf_counter() - t0
        return ControlResult(
            float(nominal[0, 0]),
            float(nominal[0, 1]),
            nominal,
            best_states,
            init_rollouts,
            init_costs,
            min_cost,
            collision_free,
            seconds,
        )


def make_controller(name: str, config: ControllerConfig, cu_sampler: PolicySampler | None = None, cfu_sampler: PolicySampler | None = None, seed: int | None = None) -> Controller:
    """The named controller with the right initialiser."""
    init = cu_sampler if name.startswith("cu-") else cfu_sampler if name.startswith("cfu-") else None
    return Controller(name, config, init, np.random.default_rng(seed))
