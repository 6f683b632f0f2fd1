"""MPPI, Log-MPPI and the hybrids CU-MPPI, CU-LogMPPI, CFU-MPPI, CFU-LogMPPI (paper Algorithm 2).

One :class:`Controller` covers all six: an optional *initialiser* (a policy sampler: C-Uniform or
CFU) draws ``split * K`` steering sequences at the current speed and the cheapest becomes the
nominal sequence; then ``n_opt`` MPPI iterations with the remaining samples (a noise sampler:
Gaussian or NLN) refine it; the first control is executed and the nominal is shifted for the
next cycle (warm start). Without an initialiser (plain MPPI / Log-MPPI) all ``K`` samples refine
the warm-started nominal. Everything happens in the local frame: the robot at the origin facing
+x at speed v. The six names are rows of :data:`CONTROLLERS` (initialiser, noise), built by
:func:`make_controller` from the samplers it is given: nothing is parsed from a name.

The MPPI update is ``U <- U + sum_k w_k dU_k`` with ``w = softmax(-S / lambda)`` and ``dU_k``
the perturbation actually applied (after clamping), then clamped again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import jit
from .costs import CostConfig, CostTerms, FootprintTable, TrajectoryCost
from .critics import build_critic
from .dynamics import BicycleParams, limit_steer_rate, rollout
from .moving import MovingObstacles, PredictionConfig, swept_occupancy
from .perception import LocalMap, LocalMapSpec
from .samplers import (
    GaussianSampler,
    NLNSampler,
    PolicySampler,
    PrefetchedDraws,
    PrefetchedNormals,
    Rollouts,
    SampleRequest,
)

__all__ = [
    "ControllerConfig",
    "ControllerSpec",
    "CONTROLLERS",
    "CONTROLLER_NAMES",
    "controller_spec",
    "register_controller",
    "controller_specs",
    "NOISE_SAMPLERS",
    "Controller",
    "ControlResult",
    "mppi_weights",
    "mppi_update_numpy",
    "warm_up",
    "make_controller",
]

F32 = np.float32


@dataclass(frozen=True)
class ControllerSpec:
    """What a controller is made of: the initialiser's name (None: plain MPPI) and the noise's."""

    initialiser: str | None
    noise: str


#: The paper's six controllers.
CONTROLLERS: dict[str, ControllerSpec] = {
    "mppi": ControllerSpec(None, "gaussian"),
    "log-mppi": ControllerSpec(None, "nln"),
    "cu-mppi": ControllerSpec("c-uniform", "gaussian"),
    "cu-logmppi": ControllerSpec("c-uniform", "nln"),
    "cfu-mppi": ControllerSpec("cfu", "gaussian"),
    "cfu-logmppi": ControllerSpec("cfu", "nln"),
}
CONTROLLER_NAMES = tuple(CONTROLLERS)


def register_controller(name: str, spec: ControllerSpec) -> ControllerSpec:
    """Make controller ``name`` available in this process (an installed package declares a
    ``cfu.controllers`` entry point instead: :mod:`cfu.plugins`)."""
    if not name or name in CONTROLLERS:
        raise ValueError(f"controller name {name!r} is empty or taken")
    if spec.noise not in NOISE_SAMPLERS:
        raise ValueError(f"controller {name!r}: unknown noise {spec.noise!r}; choose from {sorted(NOISE_SAMPLERS)}")
    CONTROLLERS[name] = spec
    return spec


def controller_specs() -> dict[str, object]:
    """Every controller by name: the paper's six (:data:`CONTROLLERS`) and the ``cfu.controllers``
    entry points of installed packages (:mod:`cfu.plugins`; one that cannot be used maps to its
    :class:`cfu.plugins.PluginError`)."""
    from .plugins import PluginError, merged

    out = merged("cfu.controllers", CONTROLLERS)
    for name, spec in out.items():
        if not isinstance(spec, (ControllerSpec, PluginError)):
            out[name] = PluginError(f"cfu.controllers plugin {name!r} is {spec!r}, not a ControllerSpec")
        elif isinstance(spec, ControllerSpec) and spec.noise not in NOISE_SAMPLERS:
            out[name] = PluginError(f"controller {name!r}: unknown noise {spec.noise!r}; choose from {sorted(NOISE_SAMPLERS)}")
    return out


def controller_spec(name: str) -> ControllerSpec:
    """The spec of controller ``name`` (built-in or plugin); ValueError naming the choices."""
    from .plugins import PluginError

    specs = controller_specs()
    spec = specs.get(name)
    if spec is None:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(specs)}")
    if isinstance(spec, PluginError):
        raise ValueError(str(spec))
    assert isinstance(spec, ControllerSpec)  # controller_specs maps anything else to a PluginError
    return spec
NOISE_SAMPLERS = {"gaussian": GaussianSampler, "nln": NLNSampler}


@dataclass(frozen=True)
class ControllerConfig:
    """Settings of every controller (reference values of the paper)."""

    budget: int = field(default=4096, metadata={"range": (2, 10**6)})  # samples K per cycle (the overload policy may use fewer)
    split: float = field(default=0.5, metadata={"range": (0.0, 1.0)})  # share of the budget for the initialiser
    horizon_s: float = field(default=1.2, metadata={"range": (0.01, 60.0)})  # the rollouts' length
    dt_s: float = field(default=0.1, metadata={"range": (1e-3, 10.0)})  # the rollouts' time step
    temperature: float = field(default=0.5, metadata={"range": (1e-9, None)})  # MPPI's lambda: lower weights the best samples more
    sigma: tuple[float, float] = (0.5, 0.1)  # accel [m/s^2], steer [rad]
    n_opt: int = field(default=1, metadata={"range": (0, 100)})  # MPPI refinement iterations per cycle
    ln_mean: float = field(default=1.0, metadata={"range": (1e-6, None)})  # Log-MPPI: the log-normal factor's mean
    ln_std: float = field(default=2.0, metadata={"range": (0.0, None)})  # Log-MPPI: the log-normal factor's std
    warm_start_candidate: bool = True  # hybrids also consider the shifted previous nominal
    #: The actuator's steering slew limit [rad/s]: the refinement's samples (and so the executed
    #: plan) turn at most this fast from the steering held now (``command(steer_rad=...)``), so a
    #: rollout is what the rate-limited actuator will drive. None: steering jumps (the paper's model).
    max_steer_rate_radps: float | None = field(default=None, metadata={"range": (1e-3, None)})

    prefetch_noise: bool = True  # draw the next perturbations in a background thread (same values)
    kernel_threads: int = field(default=1, metadata={"range": (1, 256)})  # threads of the compiled trajectory cost (cfu.kernels.cost: its samples in parallel); 1: the calling thread only
    #: The C-Uniform and CFU initialisers sample forward steering sequences at the current speed,
    #: but at no less than this (at ~0 m/s every sequence would be the same point). With the
    #: paper's speed range [0.5, 2.5] m/s this is its minimum, so nothing changes there; a robot
    #: whose vehicle may stop or reverse (``vehicle.min_speed_mps <= 0``) keeps its initialiser forward.
    initialiser_min_speed_mps: float = field(default=0.5, metadata={"range": (0.01, None)})
    vehicle: BicycleParams = BicycleParams(min_speed_mps=0.5, max_speed_mps=2.5)
    cost: CostConfig = CostConfig()
    #: Moving obstacles (:mod:`cfu.moving`): always scored by the ``dynamic_obstacle`` critic, when
    #: it is in the list. ``"sampler"``: the near future they sweep is also stamped into the local
    #: map the C-Uniform / CFU initialiser samples on (it is conditioned on a static map); ``"all"``:
    #: into the costmap the critics use too; ``"none"``: neither.
    moving_in_map: str = field(default="none", metadata={"choices": ("none", "sampler", "all")})
    prediction: PredictionConfig = PredictionConfig()

    @property
    def steps(self) -> int:
        return max(1, int(round(self.horizon_s / self.dt_s)))


@dataclass
class ControlResult:
    """One cycle's command and diagnostics.

    ``critics`` is each critic's cost of the executed nominal's rollout (``chosen``) and its mean
    over the refinement batch (``batch_mean``): which term decided a command.
    """

    accel_mps2: float
    steer_rad: float
    nominal: np.ndarray  # (T, 2) after the update
    best_states: np.ndarray  # (T + 1, 4) rollout of the executed nominal
    init_rollouts: Rollouts | None
    init_costs: np.ndarray | None
    min_cost: float
    collision_free_fraction: float
    seconds: dict
    budget: int = 0
    critics: dict = field(default_factory=dict)
    cost: TrajectoryCost | None = field(default=None, repr=False)  # this cycle's critics (footprint table included)
    collision_step: int | None = None  # the executed nominal's rollout collides at this step (None: it does not)
    samples: Rollouts | None = field(default=None, repr=False)  # the refinement's last batch (None after none)
    sample_costs: np.ndarray | None = field(default=None, repr=False)  # (K_mppi,) its total costs

    @property
    def collision_ahead_m(self) -> float | None:
        """How far [m] the executed nominal's rollout drives before it collides (None: it does not)."""
        if self.collision_step is None:
            return None
        xy = self.best_states[: self.collision_step + 1, :2]
        return float(np.hypot(*np.diff(xy, axis=0).T).sum())

    def thinned(self, n: int) -> tuple[np.ndarray, np.ndarray] | None:
        """``n`` of this cycle's sampled rollouts for a viewer: ``(xy (n, T + 1, 2), costs (n,))``
        float32, evenly spaced in cost rank over the initialiser's and the refinement's samples
        (the cheapest first, the dearest last: the spread, which the cheapest alone would hide);
        fewer where there were fewer samples, None where there were none."""
        sets = [(r.states, c) for r, c in ((self.init_rollouts, self.init_costs), (self.samples, self.sample_costs))
                if r is not None and c is not None and len(c)]
        if not sets or n < 1:
            return None
        costs = np.concatenate([c for _, c in sets]).astype(F32)
        order = np.argsort(costs, kind="stable")
        pick = order[np.unique(np.round(np.linspace(0, len(order) - 1, min(n, len(order)))).astype(np.int64))]
        xy = np.empty((len(pick), sets[0][0].shape[1], 2), F32)
        start = 0
        for states, c in sets:
            mine = (pick >= start) & (pick < start + len(c))
            xy[mine] = states[pick[mine] - start, :, :2]
            start += len(c)
        return xy, costs[pick]

    def speed_command(self, speed_mps: float, vehicle: BicycleParams, dt_s: float) -> float:
        """The speed to command [m/s]: ``v + a dt`` with the acceleration and speed in the vehicle's limits."""
        accel = min(max(self.accel_mps2, -vehicle.max_accel_mps2), vehicle.max_accel_mps2)
        return min(max(speed_mps + accel * dt_s, vehicle.min_speed_mps), vehicle.max_speed_mps)


def mppi_weights(costs: np.ndarray, temperature: float) -> np.ndarray:
    """``softmax(-S / lambda)``, shifted by the minimum for numerical safety."""
    z = -(costs.astype(np.float64) - costs.min()) / temperature
    w = np.exp(z)
    return (w / w.sum()).astype(F32)


def mppi_update_numpy(costs: np.ndarray, temperature: float, noise: np.ndarray, nominal: np.ndarray,
                      vehicle: BicycleParams) -> np.ndarray:
    """``clamp(nominal + sum_k w_k noise_k)`` with ``w = softmax(-S / lambda)``: costs ``(K,)``, noise
    ``(K, T, 2)`` (the perturbations applied), nominal ``(T, 2)``; the reference of
    :func:`cfu.kernels.mppi.mppi_update`."""
    w = mppi_weights(costs, temperature)
    nominal = nominal + np.tensordot(w, noise, axes=1)
    nominal[:, 0] = np.clip(nominal[:, 0], -vehicle.max_accel_mps2, vehicle.max_accel_mps2)
    nominal[:, 1] = np.clip(nominal[:, 1], -vehicle.max_steer_rad, vehicle.max_steer_rad)
    return nominal


def warm_up(config: ControllerConfig | None = None) -> str:
    """Compile every kernel a controller runs (:mod:`cfu.kernels`) at small sizes, so that no
    control cycle compiles (numba caches them on disk: later processes load them). Call it once at
    start-up, before the first cycle; returns :func:`cfu.jit.describe`'s line (logs the numpy path's
    line when the compiled path is off, and compiles nothing then)."""
    if jit.enabled():
        from .kernels import cost, mppi, noise, perception, rollout

        perception.warm_up()  # the local map and the footprint table of every cycle
        noise.warm_up()
        rollout.warm_up()
        cost.warm_up(config.kernel_threads if config is not None else 1)
        mppi.warm_up()
    return jit.describe()


class Controller:
    """A sampling-based MPC step; see the module docstring.

    Args:
        config: the controller's settings (budget ``K``, horizon, noise, critics, vehicle).
        noise: the perturbation sampler (Gaussian or NLN) of the MPPI refinement.
        initialiser: a policy sampler that proposes the nominal sequence, or None (plain MPPI).
        rng: the random stream (policy uniforms); the perturbations get their own stream from it.
        name: a label for logs and tables.
    """

    def __init__(self, config: ControllerConfig, noise: GaussianSampler, initialiser: PolicySampler | None = None,
                 rng: np.random.Generator | None = None, name: str = ""):
        self.name = name
        self.config = config
        self.initialiser = initialiser
        self.perturb = noise
        self.critics = [build_critic(c, f"cost.critics[{i}]") for i, c in enumerate(config.cost.critics)]
        rng = rng or np.random.default_rng()
        # The perturbations come from their own stream, drawn a block ahead in the background when
        # ``prefetch_noise`` (the same values either way); so are the initialiser's uniforms and
        # jitter (then from child streams of ``rng``: reproducible, not the values without it).
        stream = np.random.default_rng(rng.integers(1 << 62))
        self.normals = PrefetchedNormals(stream) if config.prefetch_noise else stream
        self.rng = PrefetchedDraws(rng) if config.prefetch_noise and initialiser is not None else rng
        self.nominal = np.zeros((config.steps, 2), F32)
        # Whether the compiled kernels run (rollout, cost, update): asked once here, so an install
        # without them says so (one log line) when its controller is built, not in a cycle.
        self.compiled = jit.enabled()

    def reset(self) -> None:
        self.nominal = np.zeros((self.config.steps, 2), F32)

    def close(self) -> None:
        """Release the background threads (``prefetch_noise``)."""
        for stream in (self.normals, self.rng):
            close = getattr(stream, "close", None)
            if close is not None:
                close()

    def _shift(self, u: np.ndarray) -> np.ndarray:
        return np.concatenate([u[1:], u[-1:]], axis=0)

    def cost_function(self, goal_xy: np.ndarray, local_map: LocalMap, path_xy: np.ndarray | None = None,
                      goal_yaw_rad: float | None = None, moving: MovingObstacles | None = None) -> TrajectoryCost:
        """This cycle's critics: goal (its heading, and the route) in the local frame, the local
        map's footprint table, the moving obstacles' predictions."""
        cfg = self.config
        table = FootprintTable(local_map.costmap, local_map.geometry, cfg.cost.footprint)
        cost = TrajectoryCost(cfg.cost, table, goal_xy, path_xy, self.critics, cfg.dt_s, goal_yaw_rad, moving)
        cost.threads = cfg.kernel_threads
        return cost

    def command(self, speed_mps: float, goal_xy: np.ndarray, local_map: LocalMap, path_xy: np.ndarray | None = None,
                budget: int | None = None, steer_rad: float | None = None, goal_yaw_rad: float | None = None,
                moving: MovingObstacles | None = None, map_spec: LocalMapSpec | None = None) -> ControlResult:
        """One control cycle for the robot at the local origin moving at ``speed_mps``.

        Args:
            goal_xy: ``(2,)`` goal [m] in the robot frame.
            local_map: the robot-centred local map.
            path_xy: ``(N, 2)`` route ahead [m] in the robot frame, for the path critics (or None).
            budget: samples ``K`` this cycle (default ``config.budget``; the runtime's overload
                policy lowers it).
            steer_rad: the steering the actuator holds now, where ``config.max_steer_rate_radps``
                starts its slew limit (None: 0, straight ahead).
            goal_yaw_rad: the goal's heading in the robot frame, for the ``goal_angle`` critic (None: any).
            moving: predicted moving obstacles in the robot frame (:func:`cfu.moving.predict_local`), or None.
            map_spec: the local map's spec, where ``moving_in_map`` rebuilds a map with their swept space.
        """
        cfg = self.config
        budget = int(budget or cfg.budget)
        t0 = time.perf_counter()
        seconds: dict[str, float] = {}
        sampler_map, local_map = self._maps_with_moving(local_map, moving, map_spec)
        cost = self.cost_function(goal_xy, local_map, path_xy, goal_yaw_rad, moving)
        seconds["cost_table"] = time.perf_counter() - t0
        state0 = np.array([0.0, 0.0, 0.0, speed_mps], F32)
        k_init = int(round(cfg.split * budget)) if self.initialiser is not None else 0
        nominal, init_rollouts, init_costs = self._initialise(cost, state0, speed_mps, sampler_map, k_init, seconds)
        t3 = time.perf_counter()
        k_mppi = max(budget - k_init, 2)
        nominal, terms, collision_free, samples = self._refine(cost, nominal, speed_mps, local_map, k_mppi, steer_rad)
        seconds["mppi"] = time.perf_counter() - t3
        best_states = rollout(state0, nominal[None], cfg.dt_s, cfg.vehicle)[0]
        chosen = cost(best_states[None])
        self.nominal = self._shift(nominal)  # the warm start of the next cycle
        seconds["total"] = time.perf_counter() - t0
        return ControlResult(
            float(nominal[0, 0]),
            float(nominal[0, 1]),
            nominal,
            best_states,
            init_rollouts,
            init_costs,
            float(chosen.total[0]),
            collision_free,
            seconds,
            budget,
            _critic_costs(chosen, terms),
            cost,
            int(chosen.first_collision[0]) if chosen.collided[0] else None,
            samples,
            None if terms is None else terms.total,
        )

    def _maps_with_moving(self, local_map: LocalMap, moving: MovingObstacles | None,
                          map_spec: LocalMapSpec | None) -> tuple[LocalMap, LocalMap]:
        """``(sampler_map, critics_map)``: the local map the initialiser samples on and the one the
        critics score, each with the moving obstacles' swept space stamped in as ``moving_in_map`` says."""
        cfg = self.config
        sampler_map = local_map
        if moving is not None and cfg.moving_in_map != "none" and map_spec is not None:
            sampler_map = swept_occupancy(local_map, moving, map_spec, cfg.prediction.swept_horizon_s)
            if cfg.moving_in_map == "all":
                local_map = sampler_map
        return sampler_map, local_map

    def _initialise(self, cost: TrajectoryCost, state0: np.ndarray, speed_mps: float, sampler_map: LocalMap,
                    k_init: int, seconds: dict[str, float]) -> tuple[np.ndarray, Rollouts | None, np.ndarray | None]:
        """The nominal ``(T, 2)`` the refinement starts from: the cheapest of ``k_init`` initialiser
        samples (or the shifted previous nominal, when it is cheaper still and
        ``warm_start_candidate``); without an initialiser the shifted previous nominal itself.
        Returns it with the initialiser's rollouts and their costs ``(k_init,)`` (None without one);
        times ``init_sample`` and ``init_cost`` into ``seconds``."""
        cfg = self.config
        if self.initialiser is None:
            return self.nominal, None, None
        t1 = time.perf_counter()
        # Steering sequences drawn at (nearly) zero speed would all be the same point.
        speed = max(speed_mps, cfg.vehicle.min_speed_mps, cfg.initialiser_min_speed_mps)
        request = SampleRequest(speed, cfg.dt_s, cfg.steps, sampler_map)
        init_rollouts = self.initialiser.sample(request, k_init, self.rng)
        seconds["init_sample"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        if cfg.warm_start_candidate:
            # The shifted previous nominal is scored in the same call as the samples.
            prev = rollout(state0, self.nominal[None], cfg.dt_s, cfg.vehicle)
            if self.compiled:  # a rollout's cost is its own: two calls, no (K + 1)-row copy
                init_costs, prev_cost = cost(init_rollouts.states).total, cost(prev).total[0]
            else:
                both = cost(_stack_states(init_rollouts.states, prev)).total
                init_costs, prev_cost = both[:-1], both[-1]
        else:
            init_costs, prev_cost = cost(init_rollouts.states).total, np.inf
        best = int(np.argmin(init_costs))
        nominal = init_rollouts.controls[best].copy()
        if prev_cost < init_costs[best]:
            nominal = self.nominal.copy()
        seconds["init_cost"] = time.perf_counter() - t2
        return nominal, init_rollouts, init_costs

    def _refine(self, cost: TrajectoryCost, nominal: np.ndarray, speed_mps: float, local_map: LocalMap,
                k_mppi: int, steer_rad: float | None) -> tuple[np.ndarray, CostTerms | None, float, Rollouts | None]:
        """``n_opt`` MPPI iterations (at least one without an initialiser) of ``k_mppi`` perturbations
        around ``nominal`` ``(T, 2)``, clamped to the vehicle's limits and, with
        ``max_steer_rate_radps``, slew-limited from ``steer_rad``. Returns the new nominal, the last
        batch's cost terms (None after no iteration), its collision-free share (NaN after none) and
        its rollouts (None after none)."""
        cfg = self.config
        n_iter = cfg.n_opt if self.initialiser is not None else max(cfg.n_opt, 1)
        collision_free = np.nan
        terms: CostTerms | None = None
        samples: Rollouts | None = None
        slew = None if cfg.max_steer_rate_radps is None else cfg.max_steer_rate_radps * cfg.dt_s
        steer0 = float(steer_rad or 0.0)
        for _ in range(n_iter):
            request = SampleRequest(speed_mps, cfg.dt_s, cfg.steps, local_map, nominal, steer0, slew)
            samples = self.perturb.sample(request, k_mppi, self.normals)
            terms = cost(samples.states)
            assert samples.noise is not None  # a noise sampler's rollouts carry their noise
            if self.compiled:
                from .kernels.mppi import mppi_update

                nominal = mppi_update(terms.total, cfg.temperature, samples.noise, nominal,
                                      cfg.vehicle.max_accel_mps2, cfg.vehicle.max_steer_rad)
            else:
                nominal = mppi_update_numpy(terms.total, cfg.temperature, samples.noise, nominal, cfg.vehicle)
            collision_free = float(1.0 - terms.collided.mean())
        if slew is not None:  # a weighted mean of slew-limited samples already is; an unrefined nominal may not be
            limit_steer_rate(nominal[None, :, 1], steer0, slew)
        return nominal, terms, collision_free, samples


def _critic_costs(chosen: CostTerms, batch: CostTerms | None) -> dict:
    """Each critic's cost of the executed nominal's rollout (``chosen``) and, after a refinement,
    its mean over the last batch (``batch_mean``): :attr:`ControlResult.critics`."""
    critics = {"chosen": {k: float(v[0]) for k, v in chosen.parts.items()}}
    if batch is not None:
        critics["batch_mean"] = {k: float(v.mean()) for k, v in batch.parts.items()}
    return critics


def _stack_states(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(Ka + Kb, T + 1, 4)`` states, stored component-major like :func:`cfu.dynamics.rollout`'s
    (the costs read one contiguous row per component and step)."""
    return np.concatenate([a.transpose(2, 1, 0), b.transpose(2, 1, 0)], axis=2).transpose(2, 1, 0)


def make_controller(name: str, config: ControllerConfig, samplers: dict[str, PolicySampler] | None = None,
                    seed: int | None = None) -> Controller:
    """The controller ``name`` (a row of :data:`CONTROLLERS`, or a ``cfu.controllers`` plugin) from
    the policy samplers given by name (``{"c-uniform": ..., "cfu": ...}``; only the one it needs
    must be there)."""
    spec = controller_spec(name)
    init = None
    if spec.initialiser is not None:
        init = (samplers or {}).get(spec.initialiser)
        if init is None:
            raise ValueError(f"{name} needs the {spec.initialiser!r} sampler")
    noise_cls = NOISE_SAMPLERS[spec.noise]
    kwargs: dict[str, Any] = {"ln_mean": config.ln_mean, "ln_std": config.ln_std} if noise_cls is NLNSampler else {}
    noise = noise_cls(params=config.vehicle, sigma=config.sigma, **kwargs)
    return Controller(config, noise, init, np.random.default_rng(seed), name)
