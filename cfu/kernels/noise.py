"""Standard normal draws for the MPPI perturbations and the policy samplers' jitter, compiled.

numpy's ``Generator.standard_normal`` costs ~10 ns a float32 draw here (0.85 ms for the 2 x 2048 x 20
normals of one MPPI cycle, 14 % of a navigation episode's time). :func:`standard_normal` draws
the same distribution from the generator's raw 64-bit words instead: each word gives two 24-bit
uniforms, ``u1`` in (0, 1) and ``u2`` in [0, 1), and the Box-Muller pair ``sqrt(-2 ln u1) (cos,
sin)(2 pi u2)``, in float32. The compiled loop (Cephes' ``logf`` and the sampling kernels'
``sincos``, polynomials the compiler vectorises) takes 0.13 ms for those 81,920 normals and the
generator 0.12 ms for their 40,960 raw words: 0.24 ms a cycle (with :mod:`cfu.memory`'s reused
pages; 1.08 ms into fresh ones).

The stream is the generator's own (a seed gives the same normals on every run), the same on the
compiled and the numpy path: :func:`standard_normal_numpy` is the reference (numpy's float32
``log``, ``sqrt``, ``cos``, ``sin`` of the same uniforms) and the fallback where the compiled path
is off; the two agree within a few float32 ulps (``tests/test_kernels_noise.py``). The largest
normal is ``sqrt(-2 ln 2^-25) = 5.9``: a tail beyond it has probability 4e-9.
"""

from __future__ import annotations

import math

import numpy as np

from cfu import jit

from .sampling import _sincos

__all__ = ["standard_normal", "standard_normal_numpy", "warm_up"]

F32 = np.float32
_KW = {"error_model": "numpy"}
_TWO_PI = 2.0 * math.pi
_U24 = 2.0**-24
#: Cephes' logf: the polynomial of log(1 + x) - x + x^2 / 2 for x in [sqrt(1/2) - 1, sqrt(2) - 1).
_LOG_POLY = (7.0376836292e-2, -1.1514610310e-1, 1.1676998740e-1, -1.2420140846e-1, 1.4249322787e-1, -1.6668057665e-1,
             2.0000714765e-1, -2.4999993993e-1, 3.3333331174e-1)
_SQRTHF = 0.707106781186547524


def _uniforms(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two uniforms of each raw word: ``u1 = (hi24(low half) + 0.5) 2^-24`` in (0, 1) and
    ``u2 = hi24(high half) 2^-24`` in [0, 1), float32 (exact)."""
    lo = ((words & np.uint64(0xFFFFFFFF)) >> np.uint64(8)).astype(F32)
    hi = (words >> np.uint64(40)).astype(F32)
    return (lo + F32(0.5)) * F32(_U24), hi * F32(_U24)


def _pairs(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.sqrt(F32(-2.0) * np.log(u1))
    theta = F32(_TWO_PI) * u2 - F32(math.pi)  # in [-pi, pi): the kernel's sincos range
    return r * np.cos(theta), r * np.sin(theta)


def standard_normal_numpy(words: np.ndarray, n: int) -> np.ndarray:
    """The first ``n`` normals of the raw words ``(ceil(n / 2),)`` uint64, in numpy: word ``i``
    gives normals ``2i`` and ``2i + 1``."""
    c, s = _pairs(*_uniforms(np.asarray(words, np.uint64)))
    out = np.empty(2 * len(c), F32)
    out[0::2], out[1::2] = c, s
    return out[:n]


@jit.njit(**_KW)
def _normals(words, mant, out):
    m = words.shape[0]
    u1 = np.empty(m, np.float32)
    u2 = np.empty(m, np.float32)
    for i in range(m):  # vectorised: the two uniforms of each word
        w = words[i]
        u1[i] = (np.float32(np.int32((w & np.uint64(0xFFFFFFFF)) >> np.uint64(8))) + np.float32(0.5)) * np.float32(_U24)
        u2[i] = np.float32(np.int32(w >> np.uint64(40))) * np.float32(_U24)
    bits = u1.view(np.int32)
    expo = np.empty(m, np.float32)
    for i in range(m):  # vectorised: frexp by bits
        b = bits[i]
        expo[i] = np.float32(((b >> np.int32(23)) & np.int32(0xFF)) - np.int32(126))
        mant[i] = (b & np.int32(0x007FFFFF)) | np.int32(0x3F000000)
    frac = mant.view(np.float32)
    p0, p1, p2, p3, p4, p5, p6, p7, p8 = _LOG_POLY
    for i in range(m):  # vectorised: Cephes' logf, the radius, the angle's sin and cos
        f = frac[i]
        e = expo[i]
        small = f < np.float32(_SQRTHF)
        e = e - np.float32(1.0) if small else e
        x = (f + f if small else f) - np.float32(1.0)
        z = x * x
        y = ((((((((np.float32(p0) * x + np.float32(p1)) * x + np.float32(p2)) * x + np.float32(p3)) * x + np.float32(p4)) * x
                 + np.float32(p5)) * x + np.float32(p6)) * x + np.float32(p7)) * x + np.float32(p8)) * x * z
        y = y + np.float32(-2.12194440e-4) * e
        y = y - np.float32(0.5) * z
        lg = x + y + np.float32(0.693359375) * e
        r = np.sqrt(np.float32(-2.0) * lg)
        s, c = _sincos(np.float32(_TWO_PI) * u2[i] - np.float32(math.pi))
        out[2 * i] = r * c
        out[2 * i + 1] = r * s


def _words(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.bit_generator.random_raw((n + 1) // 2)


def standard_normal(rng: np.random.Generator, shape, dtype=F32) -> np.ndarray:
    """``shape`` standard normals (float32) from ``rng``'s raw words: compiled where
    :func:`cfu.jit.enabled`, else :func:`standard_normal_numpy` (the same values within ulps)."""
    if np.dtype(dtype) != F32:
        raise ValueError(f"standard_normal draws float32, not {np.dtype(dtype)}")
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    n = math.prod(shape)
    words = _words(rng, n)
    if not jit.enabled():
        return standard_normal_numpy(words, n).reshape(shape)
    out = np.empty(2 * len(words), F32)
    _normals(words, np.empty(len(words), np.int32), out)
    return out[:n].reshape(shape)


def warm_up() -> None:
    """Compile the kernel (or load it from numba's cache); a no-op when the compiled path is off."""
    if jit.enabled():
        standard_normal(np.random.default_rng(0), 3)
