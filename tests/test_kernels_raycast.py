"""The compiled LiDAR ray march (cfu.kernels.raycast) against its numpy references, bit for bit."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cfu import jit
from cfu.maps import GridGeometry, OccupancyGrid
from cfu.perception import LidarSpec, simulate_scan

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason=f"no compiled path: {jit.REASON}")


def _random_grid(seed: int, shape=(120, 160), res=0.05, fill=0.02) -> OccupancyGrid:
    rng = np.random.default_rng(seed)
    occ = rng.random(shape) < fill
    for _ in range(6):  # a few boxes, like the BARN and polygon maps' obstacles
        r, c = rng.integers(0, shape[0] - 10), rng.integers(0, shape[1] - 10)
        occ[r : r + rng.integers(2, 10), c : c + rng.integers(2, 10)] = True
    return OccupancyGrid(occ, GridGeometry(shape, res, (-1.0, -2.0)))


def _both(grid, pose, spec):
    with jit.use(True):
        fast = simulate_scan(grid, pose, spec).ranges_m
    with jit.use(False):
        ref = simulate_scan(grid, pose, spec).ranges_m
    return fast, ref


@settings(max_examples=15, deadline=None)
# (No subnormal floats: an onnxruntime session made earlier in the process flushes them, session.set_denormal_as_zero.)
@given(seed=st.integers(0, 10_000), x=st.floats(-0.9, 6.9, allow_subnormal=False), y=st.floats(-1.9, 3.9, allow_subnormal=False),
       yaw=st.floats(-7.0, 7.0, allow_subnormal=False),
       beams=st.sampled_from([90, 720, 1600]), max_range=st.sampled_from([2.0, 4.0, 12.0]))
def test_the_compiled_march_gives_the_reference_s_ranges_exactly(seed, x, y, yaw, beams, max_range):
    # Both references: the dense march (small scans) and the sphere tracing (large ones) agree with it.
    grid = _random_grid(seed)
    fast, ref = _both(grid, np.array([x, y, yaw]), LidarSpec(n_beams=beams, max_range_m=max_range))
    np.testing.assert_array_equal(fast, ref)


def test_rays_from_outside_the_map_and_into_open_space_match_too():
    grid = OccupancyGrid(np.zeros((40, 40), bool), GridGeometry((40, 40), 0.05, (0.0, 0.0)))
    for pose, inside in (([1.0, 1.0, 0.3], True), ([-0.5, 1.0, 0.0], False), ([1.0, 1.0, 3.0], True)):
        fast, ref = _both(grid, np.array(pose), LidarSpec(n_beams=360, max_range_m=8.0))
        np.testing.assert_array_equal(fast, ref)
        assert np.isfinite(ref).all() == inside  # the map's edge is a wall; outside, the sensor is in it
