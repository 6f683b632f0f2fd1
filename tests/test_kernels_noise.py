"""The compiled normal draws (cfu.kernels.noise) against their numpy reference, as a distribution,
and as the samplers' stream (a seed gives the same perturbations on both paths, prefetched or not)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cfu import jit
from cfu.kernels import noise
from cfu.samplers import GaussianSampler, NLNSampler, PrefetchedNormals, SampleRequest

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason="numba is not installed")


def _both(seed: int, shape) -> tuple[np.ndarray, np.ndarray]:
    compiled = noise.standard_normal(np.random.default_rng(seed), shape)
    with jit.use(False):
        reference = noise.standard_normal(np.random.default_rng(seed), shape)
    return compiled, reference


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3000))
def test_kernel_equals_the_numpy_reference_within_ulps(seed, n):
    compiled, reference = _both(seed, n)
    assert compiled.dtype == np.float32 and compiled.shape == (n,)
    # Cephes' logf and sincos are within 1 ulp of numpy's float32 ones: a few ulps of the product.
    np.testing.assert_allclose(compiled, reference, rtol=2e-6, atol=2e-7)


def test_the_extreme_words_give_finite_normals_at_the_documented_bound():
    words = np.array([0, 2**64 - 1, 0xFFFFFFFF, 0xFFFFFFFF << 32, 0x0000_0100_0000_0100], np.uint64)
    out = np.empty(2 * len(words), np.float32)
    noise._normals(words, np.empty(len(words), np.int32), out)
    reference = noise.standard_normal_numpy(words, 2 * len(words))
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out, reference, rtol=2e-6, atol=2e-7)
    # u1 = 0.5 * 2^-24, the smallest: the radius sqrt(-2 ln(2^-25)), the module's 5.9 bound.
    assert math.isclose(float(np.hypot(out[0], out[1])), math.sqrt(50 * math.log(2)), rel_tol=1e-6)


def test_the_draws_are_standard_normal():
    z = noise.standard_normal(np.random.default_rng(7), 400_000).astype(np.float64)
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert stats.kstest(z, "norm").pvalue > 0.01
    # Pairs are independent: the two halves of a word's pair are uncorrelated, and so are neighbours.
    assert abs(np.corrcoef(z[0::2], z[1::2])[0, 1]) < 0.01
    assert abs(np.corrcoef(z[1:-1:2], z[2::2])[0, 1]) < 0.01
    assert abs(stats.kurtosis(z)) < 0.05  # the tails of a normal (excess kurtosis 0)


def test_a_seed_is_a_stream_shape_by_shape():
    a = noise.standard_normal(np.random.default_rng(3), (4, 5, 2))
    b = noise.standard_normal(np.random.default_rng(3), 40).reshape(4, 5, 2)
    np.testing.assert_array_equal(a, b)
    rng = np.random.default_rng(3)
    first, second = noise.standard_normal(rng, 40), noise.standard_normal(rng, 40)
    assert not np.array_equal(first, second)


def test_only_float32_is_drawn():
    with pytest.raises(ValueError, match="float32"):
        noise.standard_normal(np.random.default_rng(0), 4, dtype=np.float64)


@pytest.mark.parametrize("sampler", [GaussianSampler(), NLNSampler()], ids=["gaussian", "nln"])
def test_perturbations_are_the_same_prefetched_or_not_and_on_both_paths(sampler):
    request = SampleRequest(1.0, 0.1, 20, None, np.zeros((20, 2), np.float32))
    direct = sampler.sample(request, 256, np.random.default_rng(11)).noise
    stream = PrefetchedNormals(np.random.default_rng(11))
    try:
        prefetched = sampler.sample(request, 256, stream).noise
    finally:
        stream.close()
    np.testing.assert_array_equal(direct, prefetched)
    with jit.use(False):
        numpy_path = sampler.sample(request, 256, np.random.default_rng(11)).noise
    # The noise is clamped to the vehicle's limits after the draws: equal within the draws' ulps.
    np.testing.assert_allclose(direct, numpy_path, rtol=1e-5, atol=1e-6)
    assert direct.std(axis=(0, 1))[0] > 0.1  # the draws are scaled by sigma, not zero
