"""The MPPI update as one compiled pass: weights, the weighted mean of the perturbations, the clamps.

Numpy reference: :func:`cfu.controllers.mppi_update_numpy` (``mppi_weights``, ``np.tensordot``
and the two clamps of ``Controller._refine``). The weights are formed in float64 as there
(``exp(-(S - min S) / lambda)``, normalised, then float32); the weighted sum accumulates in
float64 where BLAS's float32 ``sgemv`` rounds each partial sum, so the new nominal agrees with
the reference to ~1e-6 absolute (a few float32 ulp of controls of order 1; the tests check 1e-5).
"""

from __future__ import annotations

import math

import numpy as np

from cfu import jit

__all__ = ["mppi_update", "warm_up"]

F32 = np.float32


@jit.njit(error_model="numpy")
def _mppi_update(costs, temperature, noise, nominal, max_accel, max_steer, out):  # pragma: no cover - compiled
    k, t = noise.shape[0], noise.shape[1]
    lowest = np.float64(costs[0])
    for j in range(k):
        lowest = min(lowest, np.float64(costs[j]))
    w = np.empty(k, np.float64)
    total = 0.0
    for j in range(k):
        w[j] = math.exp(-(np.float64(costs[j]) - lowest) / temperature)
        total += w[j]
    du = np.zeros((t, 2), np.float64)
    for j in range(k):
        wj = np.float64(np.float32(w[j] / total))  # the reference's float32 weights
        for i in range(t):
            du[i, 0] += wj * noise[j, i, 0]
            du[i, 1] += wj * noise[j, i, 1]
    for i in range(t):
        out[i, 0] = min(max(nominal[i, 0] + np.float32(du[i, 0]), -max_accel), max_accel)
        out[i, 1] = min(max(nominal[i, 1] + np.float32(du[i, 1]), -max_steer), max_steer)


def mppi_update(costs: np.ndarray, temperature: float, noise: np.ndarray, nominal: np.ndarray,
                max_accel_mps2: float, max_steer_rad: float) -> np.ndarray:
    """``clamp(nominal + sum_k softmax(-S / lambda)_k noise_k)``: costs ``(K,)``, noise ``(K, T, 2)``,
    nominal ``(T, 2)`` float32 -> the new nominal ``(T, 2)``."""
    if costs.ndim != 1 or noise.ndim != 3 or noise.shape[0] != costs.shape[0] or noise.shape[1:] != nominal.shape:
        raise ValueError(f"costs (K,), noise (K, T, 2) and nominal (T, 2) expected, got {costs.shape}, {noise.shape}, {nominal.shape}")
    out = np.empty(nominal.shape, F32)
    _mppi_update(np.ascontiguousarray(costs, F32), float(temperature), np.ascontiguousarray(noise, F32),
                 np.ascontiguousarray(nominal, F32), F32(max_accel_mps2), F32(max_steer_rad), out)
    return out


def warm_up() -> None:
    """Compile the update at a small size."""
    mppi_update(np.zeros(2, F32), 1.0, np.zeros((2, 3, 2), F32), np.zeros((3, 2), F32), 1.0, 0.5)
