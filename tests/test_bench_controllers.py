"""benchmarks/bench_controllers.py's per-sample-step figure: its arithmetic and what it times."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_controllers.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_controllers", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ns_per_sample_step_spreads_the_median_over_k_times_t(bench):
    assert bench.ns_per_sample_step(4.096, 2048, 20) == 100.0  # 4.096 ms / 40960 sample-steps
    assert bench.ns_per_sample_step(1.2, 1000, 12) == 100.0
    with pytest.raises(ValueError, match="k and steps"):
        bench.ns_per_sample_step(1.0, 0, 20)


def test_the_timed_call_is_the_refinements_rollout_and_critics(bench):
    from cfu.controllers import ControllerConfig

    lm, goal = bench.scene()
    cfg = ControllerConfig(budget=64, horizon_s=2.0)
    terms = bench.rollout_critics_cycle(lm, goal, cfg, 64)()
    assert terms.total.shape == (64,) and np.isfinite(terms.total).all()
    assert cfg.steps == 20
