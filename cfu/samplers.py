"""Trajectory samplers behind one interface: Gaussian (MPPI), NLN (Log-MPPI), C-Uniform, CFU.

Every sampler takes a :class:`SampleRequest` (start speed, horizon, time step, local map, the
nominal sequence for the perturbation samplers) and returns :class:`Rollouts`: ``K`` control
sequences ``(K, T, 2)`` of ``(accel, steer)`` and their states ``(K, T + 1, 4)`` in the local
frame (the robot at the origin facing +x).

C-Uniform and CFU sample steering only, at the current speed (``accel = 0``): the policy's
action distribution is looked up for each state, an action bin is drawn by inverse CDF from a
uniform, a tiny jitter is added, and the exact fixed-speed dynamics propagate it. That is also
how a sampler trained at (2.5 m/s, 0.2 s, 1.2 s) is used at other speeds, steps and horizons
(operational scaling): the policy is a function of the state, wherever the dynamics take it.

NLN noise (Log-MPPI): ``eps = sigma * z * L`` with ``z ~ N(0, 1)`` and an independent lognormal
factor ``L = exp(mu_LN + sigma_LN z')`` of mean ``ln_mean`` and standard deviation ``ln_std``
(defaults 1 and 2: ``sigma_LN = sqrt(ln 5)``, ``mu_LN = -sigma_LN^2 / 2``). It is zero-mean and
heavy-tailed with standard deviation ``sigma * sqrt(ln_mean^2 + ln_std^2)`` = 2.24 sigma
(:meth:`NLNSampler.effective_std`): most samples stay closer to the nominal than Gaussian ones,
a few go much farther.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from . import jit
from .dynamics import BicycleParams, limit_steer_rate, rollout, step_fixed_speed
from .kernels import noise as noise_kernels
from .kernels import sampling as sampling_kernels
from .perception import LocalMap
from .supervision.config import SupervisionConfig
from .supervision.policy import PolicyTable

__all__ = [
    "SampleRequest",
    "Rollouts",
    "Sampler",
    "GaussianSampler",
    "NLNSampler",
    "PolicySampler",
    "TablePolicy",
    "FieldPolicy",
    "CallablePolicy",
    "sample_steering",
    "PrefetchedDraws",
    "PrefetchedNormals",
    "cuniform_sampler",
]

F32 = np.float32


@dataclass
class SampleRequest:
    """What a sampler needs for one control cycle."""

    speed_mps: float
    dt_s: float
    steps: int
    local_map: LocalMap | None = None
    nominal: np.ndarray | None = None  # (T, 2) for the perturbation samplers
    #: The steering the actuator holds now [rad] and the most it can turn per step [rad]: the
    #: perturbation samplers keep their sequences within that slew (None: steering jumps freely,
    #: the paper's model).
    steer0_rad: float | None = None
    max_steer_step_rad: float | None = None


@dataclass
class Rollouts:
    controls: np.ndarray  # (K, T, 2) accel [m/s^2], steer [rad]
    states: np.ndarray  # (K, T + 1, 4) x, y, theta, v
    noise: np.ndarray | None = None  # (K, T, 2) applied perturbations (after clamping), if any

    def __len__(self) -> int:
        return len(self.controls)

    @classmethod
    def step_major(cls, k: int, t: int, speed_mps: float) -> tuple[Rollouts, np.ndarray, np.ndarray]:
        """Rollouts at a constant speed (``accel = 0``) whose steering and poses are still to be
        written: views of ``(2, T, K)`` controls and ``(4, T + 1, K)`` states, the layout
        :func:`cfu.dynamics.rollout` returns and the costs read row by row. Returns them with the
        step-major rows a sampler writes, ``steer (T, K)`` and ``poses (3, T + 1, K)``."""
        controls = np.zeros((2, t, k), F32)
        states = np.empty((4, t + 1, k), F32)
        states[3] = speed_mps
        return cls(controls.transpose(2, 1, 0), states.transpose(2, 1, 0)), controls[1], states[:3]

    @classmethod
    def from_graph(cls, steer: np.ndarray, poses: np.ndarray, speed_mps: float) -> Rollouts:
        """Rollouts from the sampler graph's step-major outputs, ``steer (T, K)`` and ``poses
        (3, T + 1, K)`` (copied into :meth:`step_major`'s layout)."""
        t, k = steer.shape
        rollouts, steer_out, poses_out = cls.step_major(k, t, speed_mps)
        steer_out[:] = steer
        poses_out[:] = poses
        return rollouts


class Sampler(Protocol):
    name: str

    def sample(self, request: SampleRequest, k: int, rng: np.random.Generator) -> Rollouts: ...


def standard_normal(rng: np.random.Generator | PrefetchedNormals | PrefetchedDraws, shape: tuple) -> np.ndarray:
    """Float32 standard normals: a generator's through :func:`cfu.kernels.noise.standard_normal`
    (its raw words, Box-Muller, compiled), a prefetching stream's next block (drawn the same way)."""
    if isinstance(rng, np.random.Generator):
        return noise_kernels.standard_normal(rng, shape)
    return rng.standard_normal(shape, dtype=F32)


class PrefetchedNormals:
    """Standard normals drawn one block ahead in a background thread.

    ``standard_normal(shape)`` returns the next block of its own generator's stream (the same
    values, in the same order, as drawing them when asked) and starts drawing the next block of
    that shape while the caller rolls out and scores the current one. The generator is used by
    nothing else, so results stay reproducible; the draws (:func:`cfu.kernels.noise.standard_normal`)
    release the GIL while they fill the array.
    """

    def __init__(self, rng: np.random.Generator):
        import threading

        self._rng = rng
        self._cv = threading.Condition()
        self._want: tuple | None = None
        self._ready: tuple[tuple, np.ndarray] | None = None
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="prefetch", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the background thread (the controller is done)."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=1.0)

    def _draw(self, shape: tuple) -> np.ndarray:
        return noise_kernels.standard_normal(self._rng, shape)

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._want is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                shape, self._want = self._want, None
                assert shape is not None  # not closed: a request came
                self._busy = True
            block = self._draw(shape)
            with self._cv:
                self._ready, self._busy = (shape, block), False
                self._cv.notify_all()

    def _take(self, shape) -> np.ndarray:
        shape = tuple(shape)
        with self._cv:
            while self._busy or self._want is not None:
                self._cv.wait()
            ready, self._ready = self._ready, None
        if ready is not None and ready[0] == shape:
            block = ready[1]
        else:
            # Nothing, or another shape, was prefetched: that block is dropped (the same one in every
            # run, so results stay reproducible) and this one is drawn now.
            block = self._draw(shape)
        with self._cv:
            self._want = shape
            self._cv.notify_all()
        return block

    def standard_normal(self, shape, dtype=F32) -> np.ndarray:
        return self._take(shape).astype(dtype, copy=False)


class _PrefetchedUniforms(PrefetchedNormals):
    def _draw(self, shape: tuple) -> np.ndarray:
        return self._rng.random(shape, dtype=F32)

    def random(self, shape, dtype=F32) -> np.ndarray:
        return self._take(shape).astype(dtype, copy=False)


class PrefetchedDraws:
    """Uniforms and normals for a policy sampler, each drawn one block ahead in the background.

    Two child streams of ``rng`` (``rng.spawn(2)``): ``random`` reads the first, ``standard_normal``
    the second, each like :class:`PrefetchedNormals`. Reproducible for a seed; not the values of
    drawing both from ``rng`` itself (one stream per kind is what lets each be drawn ahead).
    """

    def __init__(self, rng: np.random.Generator):
        uniforms, normals = rng.spawn(2)
        self._uniforms = _PrefetchedUniforms(uniforms)
        self._normals = PrefetchedNormals(normals)

    def random(self, shape, dtype=F32) -> np.ndarray:
        return self._uniforms.random(shape, dtype)

    def standard_normal(self, shape, dtype=F32) -> np.ndarray:
        return self._normals.standard_normal(shape, dtype)

    def close(self) -> None:
        self._uniforms.close()
        self._normals.close()


def _clamp(controls: np.ndarray, params: BicycleParams) -> np.ndarray:
    out = np.empty_like(controls)
    np.clip(controls[..., 0], -params.max_accel_mps2, params.max_accel_mps2, out=out[..., 0])
    np.clip(controls[..., 1], -params.max_steer_rad, params.max_steer_rad, out=out[..., 1])
    return out


@dataclass
class GaussianSampler:
    """MPPI: ``U_k = clamp(U_nominal + eps_k)``, ``eps_k ~ N(0, diag(sigma^2))``."""

    params: BicycleParams = BicycleParams()
    sigma: tuple[float, float] = (0.5, 0.1)
    name: str = "mppi"

    def noise(self, k: int, t: int, rng: np.random.Generator | PrefetchedNormals) -> np.ndarray:
        z = standard_normal(rng, (k, t, 2))
        z *= np.asarray(self.sigma, dtype=F32)
        return z

    def effective_std(self) -> np.ndarray:
        return np.asarray(self.sigma, dtype=np.float64)

    def sample(self, request: SampleRequest, k: int, rng: np.random.Generator | PrefetchedNormals) -> Rollouts:
        t = request.steps
        nominal = np.zeros((t, 2), F32) if request.nominal is None else np.asarray(request.nominal, F32)
        controls = self.noise(k, t, rng)
        controls += nominal[None]
        controls = _clamp(controls, self.params)
        if request.max_steer_step_rad is not None:
            limit_steer_rate(controls[..., 1], request.steer0_rad or 0.0, request.max_steer_step_rad)
        states = rollout(np.array([0.0, 0.0, 0.0, request.speed_mps], F32), controls, request.dt_s, self.params, clamped=True)
        return Rollouts(controls, states, controls - nominal[None])


@dataclass
class NLNSampler(GaussianSampler):
    """Log-MPPI: normal-lognormal perturbations (see the module docstring)."""

    ln_mean: float = 1.0
    ln_std: float = 2.0
    name: str = "log-mppi"

    @property
    def _ln_params(self) -> tuple[float, float]:
        s2 = math.log(1.0 + (self.ln_std / self.ln_mean) ** 2)
        return math.log(self.ln_mean) - 0.5 * s2, math.sqrt(s2)

    def noise(self, k: int, t: int, rng: np.random.Generator | PrefetchedNormals) -> np.ndarray:
        mu, s = self._ln_params
        z = standard_normal(rng, (k, t, 2))
        ln = np.exp(F32(mu) + F32(s) * standard_normal(rng, (k, t, 2)))
        return z * ln * np.asarray(self.sigma, dtype=F32)

    def effective_std(self) -> np.ndarray:
        return np.asarray(self.sigma, dtype=np.float64) * math.sqrt(self.ln_mean**2 + self.ln_std**2)


# ----------------------------------------------------------------------------------------------
# Policy samplers (C-Uniform, CFU)
# ----------------------------------------------------------------------------------------------


class TablePolicy:
    """C-Uniform: the open-space policy table, looked up by cell (see :meth:`cdf`).

    :func:`sample_steering` runs the whole loop in a compiled kernel when :func:`cfu.jit.enabled`
    (:func:`cfu.kernels.sampling.table_steering`, compiled here, at construction); :meth:`cdf` is
    its numpy reference.
    """

    def __init__(self, table: PolicyTable):
        self.table = table
        self.n_actions = table.config.n_actions
        sampling_kernels.warm_up()

    def steering(self, params: BicycleParams, bins: np.ndarray, speed_mps: float, dt_s: float,
                 uniforms: np.ndarray, jitter: np.ndarray, out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:func:`sample_steering` of this policy in the compiled kernel (the same draws; ``out``: see
        :func:`cfu.kernels.sampling.table_steering`)."""
        disc = self.table.disc
        return sampling_kernels.table_steering(self.table._row_of, self.table._cdf, disc.cell_xy_m, disc.cell_theta_rad, disc.n_headings,
                                               disc.radius_cells, bins, params.max_steer_rad, speed_mps, dt_s, params.wheelbase_m,
                                               uniforms, jitter, out)

    def prepare(self, local_map: LocalMap | None) -> None:  # map-independent
        pass

    def cdf(self, poses: np.ndarray, step: int) -> np.ndarray:
        # Levels are disjoint, so a cell has one row: a state uses its cell's row whatever its step
        # (one that drifted into a cell of another level - a continuous state is no cell centre -
        # follows that level's policy, as the reference's nearest-state search over all levels
        # does); a state in no level's cell steers uniformly.
        rows = self.table.lookup(poses)
        return self.table._cdf[np.where(rows >= 0, rows, len(self.table))]


class FieldPolicy:
    """CFU with a policy-field head, in numpy: a per-map logit table ``(rows, cols, Hb, A)`` on the
    (cropped) cell grid, looked up at each state's nearest cell and heading bin: the numpy twin of
    :func:`cfu.model.field_rows` and the exported sampler graph.

    Args:
        field_fn: ``sdf (H, W) -> logits (rows, cols, Hb, A)``.
        model_config: the model's :class:`cfu.modelconfig.ModelConfig` (its field geometry).
    """

    def __init__(self, field_fn: Callable[[np.ndarray], np.ndarray], model_config):
        from .modelconfig import field_constants

        self.field_fn = field_fn
        self.n_actions = model_config.n_actions
        self._k = {name: np.asarray(v, F32) for name, v in field_constants(model_config).items()}
        self._flat: np.ndarray | None = None

    def prepare(self, local_map: LocalMap | None) -> None:
        if local_map is None:
            raise ValueError("the CFU sampler needs a local map")
        logits = np.asarray(self.field_fn(local_map.sdf), dtype=F32)
        nr, nc, hb, a = logits.shape
        self._flat = logits.reshape(nr * nc * hb, a)

    def rows(self, poses: np.ndarray) -> np.ndarray:
        """Flat table row of each pose (its nearest cell and heading bin)."""
        k = self._k
        col = np.clip(np.floor(poses[:, 0] * k["scale"][0] + k["offset"][0]), 0, k["hi"][0])
        row = np.clip(np.floor(poses[:, 1] * k["scale"][1] + k["offset"][1]), 0, k["hi"][1])
        u = poses[:, 2].astype(F32) * k["scale"][2] + k["offset"][2]
        u = u - np.floor(u * k["wrap"][2]) * k["period"][2]
        h = np.clip(np.floor(u), 0, k["hi"][2])
        return (row * k["coef"][1] + (col * k["coef"][0] + h)).astype(np.int64)

    def cdf(self, poses: np.ndarray, step: int) -> np.ndarray:
        assert self._flat is not None, "prepare() first"
        logits = self._flat[self.rows(poses)]
        logits = logits - logits.max(axis=1, keepdims=True)
        p = np.exp(logits)
        cdf = np.cumsum(p, axis=1, dtype=F32)
        cdf /= cdf[:, -1:]
        return cdf


class CallablePolicy:
    """CFU with a per-state head: ``prepare`` encodes the map once, ``probs_fn`` runs per step."""

    def __init__(self, encode_fn: Callable[[np.ndarray], object], probs_fn: Callable[[object, np.ndarray], np.ndarray], n_actions: int):
        self.encode_fn, self.probs_fn, self.n_actions = encode_fn, probs_fn, n_actions
        self._ctx: object = None

    def prepare(self, local_map: LocalMap | None) -> None:
        if local_map is None:
            raise ValueError("the CFU sampler needs a local map")
        self._ctx = self.encode_fn(local_map.sdf)

    def cdf(self, poses: np.ndarray, step: int) -> np.ndarray:
        cdf = np.cumsum(self.probs_fn(self._ctx, poses), axis=-1, dtype=F32)
        return cdf / np.maximum(cdf[:, -1:], F32(1e-12))


def sample_steering(
    policy,
    k: int,
    steps: int,
    speed_mps: float,
    dt_s: float,
    params: BicycleParams,
    bins: np.ndarray,
    uniforms: np.ndarray,
    jitter: np.ndarray,
    out: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw steering sequences ``(K, T)`` and poses ``(K, T + 1, 3)`` from a policy.

    ``uniforms`` ``(K, T)`` in [0, 1) drive the inverse-CDF draws; ``jitter`` ``(K, T)`` [rad] is
    added to the drawn bin before clamping. Fixed ``uniforms`` give the same samples on every
    backend (numpy here, onnxruntime or TensorRT for the exported graph, the compiled kernel for a
    :class:`TablePolicy` when :func:`cfu.jit.enabled`: the loop below is its reference).
    ``out``: the step-major ``steer (T, K)`` and ``poses (3, T + 1, K)`` to write (a
    :meth:`Rollouts.step_major` pair); the results are then views of them.
    """
    if isinstance(policy, TablePolicy) and jit.enabled():
        if np.shape(uniforms) != (k, steps):
            raise ValueError(f"uniforms has shape {np.shape(uniforms)}, the sampler needs {(k, steps)}")
        return policy.steering(params, bins, speed_mps, dt_s, uniforms, jitter, out)
    poses = np.zeros((k, steps + 1, 3), dtype=F32)
    steer = np.empty((k, steps), dtype=F32)
    a = len(bins) - 1
    for t in range(steps):
        cdf = policy.cdf(poses[:, t], t)
        idx = np.minimum((cdf < uniforms[:, t : t + 1]).sum(axis=1), a)
        steer[:, t] = np.clip(bins[idx] + jitter[:, t], -params.max_steer_rad, params.max_steer_rad)
        poses[:, t + 1] = step_fixed_speed(poses[:, t], steer[:, t], speed_mps, dt_s, params.wheelbase_m)
    if out is None:
        return steer, poses
    out[0][:] = steer.T
    out[1][:] = poses.transpose(2, 1, 0)
    return out[0].T, out[1].transpose(2, 1, 0)


@dataclass
class PolicySampler:
    """C-Uniform or CFU: steering sequences from a tabulated or learned policy at the current speed."""

    policy: Any  # a TablePolicy, FieldPolicy or CallablePolicy: prepare(local_map), cdf(poses, step)
    bins: np.ndarray
    params: BicycleParams = BicycleParams()
    name: str = "cfu"
    jitter_std_rad: float = math.radians(0.25)

    def sample(self, request: SampleRequest, k: int, rng: np.random.Generator | PrefetchedDraws) -> Rollouts:
        self.policy.prepare(request.local_map)
        t = request.steps
        uniforms = rng.random((k, t), dtype=F32)
        jitter = standard_normal(rng, (k, t)) * F32(self.jitter_std_rad)
        # Written into the rollouts' step-major rows (the compiled kernel directly): the costs read them without a copy.
        rollouts, steer_rows, pose_rows = Rollouts.step_major(k, t, request.speed_mps)
        sample_steering(self.policy, k, t, request.speed_mps, request.dt_s, self.params, self.bins, uniforms, jitter, out=(steer_rows, pose_rows))
        return rollouts


def cuniform_sampler(vehicle: BicycleParams, supervision: SupervisionConfig | None = None, cache_dir=None) -> PolicySampler:
    """The C-Uniform sampler: the open-space policy table of ``supervision`` (default: the CFU
    training settings with ``vehicle``'s wheelbase and steering limit), computed once and cached
    (:func:`cfu.supervision.pipeline.open_space_table`), sampled at the current speed."""
    from dataclasses import replace

    from .supervision.pipeline import open_space_table

    sup = supervision or replace(SupervisionConfig(), wheelbase_m=vehicle.wheelbase_m, max_steer_rad=vehicle.max_steer_rad)
    table = open_space_table(sup, cache_dir)
    return PolicySampler(TablePolicy(table), sup.actions_rad, vehicle, name="c-uniform")
