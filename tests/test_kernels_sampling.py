"""The compiled C-Uniform and CFU sampling loops (cfu.kernels.sampling) against their numpy
references, and the CFU table sampler against the robot's unrolled graph.

Tolerance (the kernel module's docstring): at least 99.9 % of the sequences draw the same bins
(a pose an ulp away from numpy's can cross a cell border, a uniform within ulps of a CDF edge can
flip), and the poses of those agree within 1e-5 m per 5 m of path (an ulp of heading per step
grows with the distance) and 1e-5 rad; 1e-4 m against the unrolled graph, which propagates in
cell units.
"""

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cfu import jit
from cfu.dynamics import BicycleParams
from cfu.kernels.sampling import FieldTableKernel, table_steering
from cfu.modelconfig import ModelConfig, field_constants
from cfu.samplers import FieldPolicy, TablePolicy, sample_steering
from cfu.supervision.config import SupervisionConfig
from cfu.supervision.policy import PolicyTable

pytestmark = pytest.mark.skipif(not jit.AVAILABLE, reason="numba is not installed")

SUP = SupervisionConfig()
PARAMS = BicycleParams()


@pytest.fixture
def numpy_path():
    previous = jit.set_enabled(False)
    yield
    jit.set_enabled(previous)


def _random_table(seed: int, n_rows: int = 4000) -> PolicyTable:
    """A policy table over random cells of the discretisation (peaked rows, so that bins matter)."""
    rng = np.random.default_rng(seed)
    table = PolicyTable(SUP, np.zeros((0, 3), np.int64), np.zeros(0), np.zeros((0, SUP.n_actions)))
    d = table.disc
    flat = rng.choice(d.volume_size, n_rows, replace=False)
    probs = rng.dirichlet(np.full(SUP.n_actions, 0.3), n_rows)
    return PolicyTable(SUP, d.unflat(flat), rng.integers(0, SUP.steps, n_rows), probs)


def _agree(steer_a: np.ndarray, steer_b: np.ndarray) -> np.ndarray:
    """Which sequences ``(K, T)`` drew the same bins; asserts that at least 99.9 % did."""
    same = np.isclose(steer_a, steer_b, atol=1e-6, rtol=0).all(axis=1)
    assert same.mean() >= 0.999, same.mean()
    return same


def _both_paths(fn):
    steer_c, poses_c = fn()
    previous = jit.set_enabled(False)
    try:
        steer_n, poses_n = fn()
    finally:
        jit.set_enabled(previous)
    return steer_c, poses_c, steer_n, poses_n


def _pose_atol(speed: float, dt: float, steps: int) -> float:
    return 1e-5 * max(1.0, speed * dt * steps / 5.0)


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got.astype(np.float64) - want.astype(np.float64)) / np.spacing(np.maximum(np.abs(want), np.float32(1e-30)))


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_the_kernels_elementary_functions_are_within_one_ulp_of_numpy(seed):
    """tan (steering angles), sin and cos (wrapped headings, one turn either side) and the softmax
    CDF's exp: the vectorisable polynomials the propagation and the decoder use."""
    from cfu.dynamics import wrap_angle
    from cfu.kernels.sampling import _sincos, _softmax_cdf, _tan, _wrap

    rng = np.random.default_rng(seed)
    # The wrap is numpy's to the bit within the range a step can reach (pi itself wraps to -pi).
    raw = np.r_[rng.uniform(-2.9 * math.pi, 2.9 * math.pi, 300), np.pi, -np.pi, 2 * np.pi, 0.0, -1e-9].astype(np.float32)
    np.testing.assert_array_equal(np.array([_wrap(v) for v in raw], np.float32), wrap_angle(raw))
    steer = np.r_[rng.uniform(-math.pi / 4, math.pi / 4, 300), 0.0, -0.0, 1e-8].astype(np.float32)
    wide = rng.uniform(-1.4, 1.4, 300).astype(np.float32)  # beyond pi / 4 (tan = -1 / tan(x -+ pi / 2)): 2 ulps
    theta = np.r_[rng.uniform(-2 * math.pi, 2 * math.pi, 300), 0.0, np.pi, -np.pi].astype(np.float32)
    assert _ulps(np.array([_tan(v) for v in steer], np.float32), np.tan(steer)).max() <= 1.0
    assert _ulps(np.array([_tan(v) for v in wide], np.float32), np.tan(wide)).max() <= 2.0
    sc = np.array([_sincos(v) for v in theta], np.float32)
    assert _ulps(sc[:, 0], np.sin(theta)).max() <= 1.0 and _ulps(sc[:, 1], np.cos(theta)).max() <= 1.0
    logits = (rng.normal(0, 4, 31) + rng.choice([0, 60])).astype(np.float32)
    logits[rng.integers(31)] -= 200  # exp far below float32's range: clamped, a CDF step of 0
    out = np.empty(31, np.float32)
    _softmax_cdf(logits, np.empty(31, np.int32), out)
    e = np.exp(logits - logits.max())
    np.testing.assert_allclose(out, np.cumsum(e, dtype=np.float32) / e.sum(dtype=np.float32), rtol=1e-6, atol=1e-7)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), speed=st.floats(0.3, 3.0), dt=st.sampled_from([0.05, 0.1, 0.2]), steps=st.integers(1, 25))
def test_cuniform_kernel_draws_what_the_numpy_table_lookup_draws(seed, speed, dt, steps):
    policy = TablePolicy(_random_table(seed % 7))
    rng = np.random.default_rng(seed)
    k = 4096  # 99.9 % leaves 4 sequences to an ulp at a CDF edge or a cell border
    u = rng.random((k, steps), dtype=np.float32)
    j = (rng.standard_normal((k, steps)) * 0.02).astype(np.float32)  # some draws clamp at the limits
    steer_c, poses_c, steer_n, poses_n = _both_paths(lambda: sample_steering(policy, k, steps, speed, dt, PARAMS, SUP.actions_rad, u, j))
    assert steer_c.shape == (k, steps) and poses_c.shape == (k, steps + 1, 3) and steer_c.dtype == np.float32
    same = _agree(steer_c, steer_n)
    np.testing.assert_allclose(poses_c[same][..., :2], poses_n[same][..., :2], atol=_pose_atol(speed, dt, steps), rtol=0)
    np.testing.assert_allclose(poses_c[same][..., 2], poses_n[same][..., 2], atol=1e-5, rtol=0)
    assert (np.abs(steer_c) <= PARAMS.max_steer_rad).all()


def test_without_the_compiled_path_cuniform_runs_the_numpy_loop(numpy_path, monkeypatch):
    import cfu.kernels.sampling as kernels

    def fail(*args, **kwargs):
        raise AssertionError("the kernel ran with the compiled path off")

    monkeypatch.setattr(kernels, "table_steering", fail)
    policy = TablePolicy(_random_table(0, 50))
    u = np.random.default_rng(0).random((16, 4), dtype=np.float32)
    steer, poses = sample_steering(policy, 16, 4, 1.0, 0.1, PARAMS, SUP.actions_rad, u, np.zeros_like(u))
    assert steer.shape == (16, 4) and poses.shape == (16, 5, 3)


def test_cuniform_kernel_steers_uniformly_outside_the_table():
    """No stored cell (an empty table): every state uses the sentinel's uniform row."""
    policy = TablePolicy(PolicyTable(SUP, np.zeros((0, 3), np.int64), np.zeros(0), np.zeros((0, SUP.n_actions))))
    u = np.random.default_rng(0).random((4096, 3), dtype=np.float32)
    steer, _ = sample_steering(policy, 4096, 3, 1.0, 0.1, PARAMS, SUP.actions_rad, u, np.zeros_like(u))
    idx = np.rint((steer + PARAMS.max_steer_rad) / (2 * PARAMS.max_steer_rad) * (SUP.n_actions - 1)).astype(int)
    np.testing.assert_array_equal(idx, np.minimum((u * SUP.n_actions).astype(int), SUP.n_actions - 1))


def test_cuniform_kernel_refuses_bad_input():
    policy = TablePolicy(_random_table(0, 50))
    u = np.zeros((8, 4), np.float32)
    with pytest.raises(ValueError, match="uniforms has shape"):
        sample_steering(policy, 8, 5, 1.0, 0.1, PARAMS, SUP.actions_rad, u, u)
    with pytest.raises(ValueError, match="jitter has shape"):
        sample_steering(policy, 8, 4, 1.0, 0.1, PARAMS, SUP.actions_rad, u, u[:, :2])
    with pytest.raises(ValueError, match="non-finite"):
        sample_steering(policy, 8, 4, 1.0, 0.1, PARAMS, SUP.actions_rad, u, np.full_like(u, np.nan))
    with pytest.raises(ValueError, match="half a turn"):
        sample_steering(policy, 8, 4, 30.0, 0.5, PARAMS, SUP.actions_rad, u, u)
    t = policy.table
    with pytest.raises(ValueError, match="bins"):
        table_steering(t._row_of, t._cdf, 0.1, 0.1, 60, t.disc.radius_cells, SUP.actions_rad[:5], 0.5, 1.0, 0.1, 0.3, u, u)


# -- CFU ---------------------------------------------------------------------------------------


CONFIG = ModelConfig(field_headings=32, field_rank=8, n_actions=SUP.n_actions, field_x_range_m=(-1.4, 3.0), field_y_half_m=2.6)


def _policy(table: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> FieldPolicy:
    """The numpy reference: FieldPolicy on the decoded logits of ``table``."""
    _, nr, _, nc = CONFIG.field_crop
    policy = FieldPolicy(lambda sdf: (table @ weight.T + bias).reshape(nr, nc, CONFIG.field_headings, SUP.n_actions), CONFIG)
    policy.prepare(SimpleNamespace(sdf=None))
    return policy


def _field(seed: int):
    """A random low-rank field on the shipped model's geometry: table, decoder, kernel."""
    _, nr, _, nc = CONFIG.field_crop
    rng = np.random.default_rng(seed)
    table = rng.normal(0, 1.0, (nr * nc * CONFIG.field_headings, CONFIG.field_rank)).astype(np.float32)
    weight = rng.normal(0, 1.0, (SUP.n_actions, CONFIG.field_rank)).astype(np.float32)
    bias = rng.normal(0, 0.5, SUP.n_actions).astype(np.float32)
    kernel = FieldTableKernel(weight, bias, field_constants(CONFIG), len(table), SUP.actions_rad, PARAMS.max_steer_rad, PARAMS.wheelbase_m)
    return table, weight, bias, kernel


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), speed=st.floats(0.3, 3.0), dt=st.sampled_from([0.05, 0.1, 0.2]), steps=st.integers(1, 25))
def test_field_kernel_draws_what_the_numpy_field_policy_draws(seed, speed, dt, steps):
    table, weight, bias, kernel = _field(seed % 5)
    rng = np.random.default_rng(seed)
    k = 4096  # 99.9 % leaves 4 sequences to an ulp at a CDF edge or a cell border
    u = rng.random((steps, k), dtype=np.float32)
    j = (rng.standard_normal((steps, k)) * 0.02).astype(np.float32)
    # Twice: the second cycle (another map's table) must decode its own rows, not reuse the first's.
    for tab in (table, table[::-1].copy()):
        steer, poses = kernel.sample(tab, u, j, speed, dt)
        assert steer.shape == (steps, k) and poses.shape == (3, steps + 1, k)
        steer_n, poses_n = sample_steering(_policy(tab, weight, bias), k, steps, speed, dt, PARAMS, SUP.actions_rad, u.T, j.T)
        same = _agree(steer.T, steer_n)
        got = poses.transpose(2, 1, 0)[same]
        np.testing.assert_allclose(got[..., :2], poses_n[same][..., :2], atol=_pose_atol(speed, dt, steps), rtol=0)
        np.testing.assert_allclose(got[..., 2], poses_n[same][..., 2], atol=1e-5, rtol=0)


def _cells_field(seed: int, channels: int = 32):
    """Random non-negative cell features and a table layer on the shipped geometry, the table they
    make (numpy, float32) and the kernel that computes the rows it visits from them."""
    _, nr, _, nc = CONFIG.field_crop
    rng = np.random.default_rng(seed)
    cells = np.maximum(rng.normal(0, 1.0, (nr * nc, channels)), 0).astype(np.float32)
    layer_w = rng.normal(0, 0.3, (channels, CONFIG.field_headings * CONFIG.field_rank)).astype(np.float32)
    layer_b = rng.normal(0, 0.3, CONFIG.field_headings * CONFIG.field_rank).astype(np.float32)
    table = (cells @ layer_w + layer_b).reshape(-1, CONFIG.field_rank)
    _, weight, bias, table_kernel = _field(seed)
    kernel = FieldTableKernel(weight, bias, field_constants(CONFIG), len(table), SUP.actions_rad, PARAMS.max_steer_rad, PARAMS.wheelbase_m,
                              (layer_w, layer_b))
    return cells, table, weight, bias, kernel, table_kernel


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 10_000), speed=st.floats(0.3, 3.0), dt=st.sampled_from([0.05, 0.1, 0.2]), steps=st.integers(1, 25))
def test_field_kernel_on_cells_draws_what_it_draws_on_their_table(seed, speed, dt, steps):
    """The rows computed from the cells (on first visit) against the table of the same layer
    (numpy's Gemm), through the table kernel and the numpy field policy."""
    cells, table, weight, bias, kernel, table_kernel = _cells_field(seed % 5)
    rng = np.random.default_rng(seed)
    k = 4096
    u = rng.random((steps, k), dtype=np.float32)
    j = (rng.standard_normal((steps, k)) * 0.02).astype(np.float32)
    # Twice: the second cycle's cells must give their own rows, not the first's.
    w, b = kernel_layer(kernel)
    flipped = cells[::-1].copy()
    for c, tab in ((cells, table), (flipped, (flipped @ w + b).reshape(-1, CONFIG.field_rank))):
        steer, poses = kernel.sample(c, u, j, speed, dt)
        steer_t, poses_t = table_kernel.sample(tab, u, j, speed, dt)
        same = _agree(steer.T, steer_t.T)
        np.testing.assert_allclose(poses.transpose(2, 1, 0)[same], poses_t.transpose(2, 1, 0)[same], atol=_pose_atol(speed, dt, steps), rtol=0)
        assert kernel.rows_decoded == table_kernel.rows_decoded or not same.all()  # the same rows visited, each computed once
        steer_n, _ = sample_steering(_policy(tab, weight, bias), k, steps, speed, dt, PARAMS, SUP.actions_rad, u.T, j.T)
        _agree(steer.T, steer_n)


def kernel_layer(kernel: FieldTableKernel) -> tuple[np.ndarray, np.ndarray]:
    """The table layer back in the model's layout, ``(C, Hb * rank)`` and ``(Hb * rank,)``."""
    hb, rank, c = kernel.layer_w.shape
    return kernel.layer_w.transpose(2, 0, 1).reshape(c, hb * rank), kernel.layer_b.reshape(-1)


def test_the_layer_rows_are_within_ulps_of_a_float64_product():
    """Each computed row against the exact product: the reassociated channel sums stay within a
    few float32 ulps of the sum's magnitude (the tolerance the bins' agreement rests on)."""
    from cfu.kernels.sampling import _layer_row

    rng = np.random.default_rng(0)
    for channels in (1, 7, 32, 33):
        feats = np.maximum(rng.normal(0, 1, channels), 0).astype(np.float32)
        block = rng.normal(0, 1, (8, channels)).astype(np.float32)
        bias = rng.normal(0, 1, 8).astype(np.float32)
        out = np.empty(8, np.float32)
        _layer_row(feats, block, bias, out)
        exact = block.astype(np.float64) @ feats + bias
        scale = np.abs(block.astype(np.float64)) @ feats + np.abs(bias)
        assert (np.abs(out - exact) <= 4 * channels * np.finfo(np.float32).eps * scale).all(), channels


def test_field_kernel_refuses_bad_input():
    table, _, _, kernel = _field(0)
    u = np.zeros((4, 8), np.float32)
    with pytest.raises(ValueError, match="field table has shape"):
        kernel.sample(table[:-1], u, u, 1.0, 0.1)
    with pytest.raises(ValueError, match="jitter has shape"):
        kernel.sample(table, u, u.T, 1.0, 0.1)
    with pytest.raises(ValueError, match="half a turn"):
        kernel.sample(table, u, u, 1.0, 5.0)
    bad = table.copy()
    bad[:] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        kernel.sample(bad, u, u, 1.0, 0.1)
    kernel.sample(table, u, u, 1.0, 0.1)  # and the next cycle runs
    with pytest.raises(ValueError, match="table rows"):
        FieldTableKernel(np.zeros((31, 8)), np.zeros(31), field_constants(ModelConfig()), 10, SUP.actions_rad, 0.5, 0.3)
    cells, table, _, _, kernel, _ = _cells_field(0)
    with pytest.raises(ValueError, match="cell features has shape"):
        kernel.sample(table, u, u, 1.0, 0.1)
    bad = cells.copy()
    bad[:] = np.inf
    with pytest.raises(ValueError, match="cell features has non-finite"):
        kernel.sample(bad, u, u, 1.0, 0.1)
    w, b = kernel_layer(kernel)
    args = (np.zeros((31, 8)), np.zeros(31), field_constants(CONFIG), len(table), SUP.actions_rad, 0.5, 0.3)
    with pytest.raises(ValueError, match="table layer weight has shape"):
        FieldTableKernel(*args, (w[:, :-8], b))
    with pytest.raises(ValueError, match="table layer bias has shape"):
        FieldTableKernel(*args, (w, b[:-1]))
    with pytest.raises(ValueError, match="table layer weight has non-finite"):
        FieldTableKernel(*args, (np.full_like(w, np.nan), b))


# -- the shipped model: the table sampler against the robot's unrolled graph --------------------


@pytest.fixture(scope="module")
def local_map():
    pytest.importorskip("onnxruntime")
    from cfu.envs import BarnSettings, generate_barn_env
    from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan

    env = generate_barn_env(np.random.default_rng(3), BarnSettings(0.3, 3))
    scan = simulate_scan(env.grid, np.array([2.5, 0.3, 0.2]), LidarSpec(n_beams=720, max_range_m=4.0))
    return local_map_from_scan(scan.ranges_m, scan.angles_rad, LocalMapSpec(), max_range_m=4.0)


CPU_KW = {"providers": ("CPUExecutionProvider",), "intra_op_threads": 1}


@pytest.mark.parametrize("steps, speed, graph", [(20, 1.5, "cells"), (12, 2.5, "cells"), (20, 1.5, "table"), (12, 2.5, "table")])
def test_table_sampler_draws_what_the_unrolled_graph_draws(local_map, steps, speed, graph):
    from cfu.inference import (
        OnnxSampler,
        SessionConfig,
        TableSampler,
        default_model_dir,
        load_sampler,
        sampler_file_name,
    )
    from cfu.samplers import SampleRequest

    cfg = SessionConfig(**CPU_KW)
    new = load_sampler(steps, PARAMS, cfg, path=default_model_dir() / f"{graph}.onnx")
    old = load_sampler(steps, PARAMS, cfg, path=default_model_dir() / sampler_file_name(steps))
    assert isinstance(new, TableSampler) and isinstance(old, OnnxSampler)
    assert new.meta.sampler_steps == steps and new.info.metadata.graph == graph
    request = SampleRequest(speed, 0.1, steps, local_map)
    a, b = old.sample(request, 2048, np.random.default_rng(5)), new.sample(request, 2048, np.random.default_rng(5))
    assert a.controls.shape == b.controls.shape and a.states.shape == b.states.shape
    same = np.isclose(a.controls[..., 1], b.controls[..., 1], atol=1e-5, rtol=0).all(axis=1)
    assert same.mean() >= 0.999, same.mean()
    assert len(np.unique(b.controls[:, 0, 1].round(3))) > 5  # a real distribution, not one action
    np.testing.assert_allclose(b.states[same], a.states[same], atol=1e-4, rtol=0)
    assert 0 < new.kernel.rows_decoded < 2048 * steps  # the memo decoded each visited row once


def test_the_shipped_cells_sampler_is_the_default_and_draws_what_the_table_sampler_draws(local_map):
    """load_sampler prefers cells.onnx where the compiled path runs; on the same uniforms and
    jitter it draws the table sampler's bins (poses: the same propagation kernel, 1e-5 m)."""
    from cfu.inference import SessionConfig, default_model_dir, load_sampler
    from cfu.samplers import SampleRequest

    cfg = SessionConfig(**CPU_KW)
    cells = load_sampler(20, PARAMS, cfg)
    table = load_sampler(20, PARAMS, cfg, path=default_model_dir() / "table.onnx")
    assert cells.info.path.name == "cells.onnx" and table.info.metadata.graph == "table"
    for seed, speed in ((5, 1.5), (6, 0.8)):
        request = SampleRequest(speed, 0.1, 20, local_map)
        a, b = table.sample(request, 2048, np.random.default_rng(seed)), cells.sample(request, 2048, np.random.default_rng(seed))
        same = np.isclose(a.controls[..., 1], b.controls[..., 1], atol=1e-6, rtol=0).all(axis=1)
        assert same.mean() >= 0.999, same.mean()
        np.testing.assert_allclose(b.states[same], a.states[same], atol=_pose_atol(speed, 0.1, 20), rtol=0)
        assert cells.kernel.rows_decoded == table.kernel.rows_decoded or not same.all()


def test_table_sampler_draws_what_the_numpy_field_policy_draws(local_map):
    from cfu.inference import SessionConfig, default_model_dir, load_sampler, make_session, onnx_field_sampler

    cfg = SessionConfig(**CPU_KW)
    new = load_sampler(20, PARAMS, cfg)
    field = onnx_field_sampler(make_session(default_model_dir() / "field.onnx", cfg), PARAMS)
    rng = np.random.default_rng(1)
    u = rng.random((20, 1024), dtype=np.float32)
    j = (rng.standard_normal((20, 1024)) * 0.004).astype(np.float32)
    table = new.info.run({"sdf": local_map.sdf.astype(np.float32)[None]})[0]
    steer, poses = new.kernel.sample(table, u, j, 1.5, 0.1)
    field.policy.prepare(local_map)
    steer_n, poses_n = sample_steering(field.policy, 1024, 20, 1.5, 0.1, PARAMS, SUP.actions_rad, u.T, j.T)
    same = np.isclose(steer.T, steer_n, atol=1e-5, rtol=0).all(axis=1)
    assert same.mean() >= 0.999, same.mean()
    np.testing.assert_allclose(poses.transpose(2, 1, 0)[same], poses_n[same], atol=1e-5, rtol=0)


def test_without_the_compiled_path_the_unrolled_graph_runs(local_map, numpy_path):
    from cfu.inference import (
        ModelMismatch,
        OnnxSampler,
        SessionConfig,
        TableSampler,
        default_model_dir,
        load_sampler,
        make_session,
    )

    cfg = SessionConfig(**CPU_KW)
    assert type(load_sampler(20, PARAMS, cfg)) is OnnxSampler
    for graph in ("table.onnx", "cells.onnx"):
        with pytest.raises(ModelMismatch, match="compiled path"):
            TableSampler(make_session(default_model_dir() / graph, cfg), PARAMS, 20)


def test_table_sampler_refuses_what_does_not_match(local_map):
    from cfu.inference import ModelMismatch, SessionConfig, TableSampler, default_model_dir, make_session
    from cfu.samplers import SampleRequest

    cfg = SessionConfig(**CPU_KW)
    info = make_session(default_model_dir() / "table.onnx", cfg)
    with pytest.raises(ModelMismatch, match="max_steer_rad"):
        TableSampler(info, BicycleParams(max_steer_rad=0.4), 20)
    with pytest.raises(ModelMismatch, match="not a field table graph"):
        TableSampler(make_session(default_model_dir() / "field.onnx", cfg), PARAMS, 20)
    cells = make_session(default_model_dir() / "cells.onnx", cfg)
    with pytest.raises(ModelMismatch, match="'decoder' or 'model_config' is malformed"):
        TableSampler(replace(cells, metadata=replace(cells.metadata, decoder=info.metadata.decoder)), PARAMS, 20)  # no table layer
    with pytest.raises(ModelMismatch, match="the table graph must map 'sdf' to one output 'table'"):
        TableSampler(replace(cells, metadata=replace(cells.metadata, graph="table")), PARAMS, 20)
    sampler = TableSampler(info, PARAMS, 20)
    with pytest.raises(ModelMismatch, match="sampler_steps"):
        sampler.sample(SampleRequest(1.0, 0.1, 12, local_map), 8, np.random.default_rng(0))
    with pytest.raises(ValueError, match="local map"):
        sampler.sample(SampleRequest(1.0, 0.1, 20, None), 8, np.random.default_rng(0))
    assert math.isclose(sampler.meta.max_steer_rad, PARAMS.max_steer_rad, rel_tol=1e-6)


def test_warm_up_compiles_what_the_samplers_call(local_map):
    """No compilation inside a control cycle: after warm_up, the shipped samplers' calls add no
    signature to the kernels (a float64 or read-only array would compile a new one)."""
    from cfu.dynamics import BicycleParams as Params
    from cfu.inference import SessionConfig, load_sampler
    from cfu.kernels import sampling
    from cfu.samplers import PolicySampler, SampleRequest

    sampling.warm_up()
    kernels = (sampling._table_loop, sampling._field_loop, sampling._layer_row, sampling._propagate)
    before = [len(k.signatures) for k in kernels]
    cfu_sampler = load_sampler(20, Params(), SessionConfig(**CPU_KW))
    cu_sampler = PolicySampler(TablePolicy(_random_table(1, 200)), SUP.actions_rad, Params(), name="c-uniform")
    request = SampleRequest(1.2, 0.1, 20, local_map)
    rng = np.random.default_rng(0)
    cfu_sampler.sample(request, 256, rng)
    cu_sampler.sample(request, 256, rng)
    assert [len(k.signatures) for k in kernels] == before
