"""scripts/gpu_check.py on a machine without a GPU: its feeds, its parity arithmetic, its CPU part
end to end, and the clear refusal (exit status 2, no traceback) when no GPU is visible."""

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu_check.py"


@pytest.fixture(scope="module")
def gc():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = module  # dataclasses resolve their module by name
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def graphs(gc):
    from cfu.inference import default_model_dir

    return {g.name: g for g in gc.load_graphs(default_model_dir())}


def _run(*args, env=None):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)


def test_every_shipped_graph_is_found_with_its_interface(graphs):
    # the network-only graphs (the policy field, the field table, the cells the compiled sampler reads) and the unrolled samplers
    assert {"field", "table", "cells"} | {n for n in graphs if n.startswith("sampler")} == set(graphs)
    samplers = [g for g in graphs.values() if g.kind == "sampler"]
    assert len(samplers) >= 2 and all(g.is_sampler and g.dynamic and len(g.bins_rad) > 1 for g in samplers)
    for name in ("field", "table", "cells"):
        assert not graphs[name].dynamic and not graphs[name].is_sampler


def test_feeds_are_the_robots_and_fixed(gc, graphs):
    g = next(g for g in graphs.values() if g.is_sampler)
    steps = {n: s for n, s, _ in g.inputs}["uniforms"][0]
    a, b, c = gc.build_feeds(g, 300), gc.build_feeds(g, 300), gc.build_feeds(g, 301)
    assert a.keys() == {"sdf", "uniforms", "jitter", "speed", "dt"}
    for name, arr in a.items():
        assert arr.dtype == np.float32 and np.array_equal(arr, b[name])  # same (seed, K): the same draws on every path
    assert a["uniforms"].shape == a["jitter"].shape == (steps, 300) and c["uniforms"].shape == (steps, 301)
    assert 0.0 <= a["uniforms"].min() and a["uniforms"].max() < 1.0
    assert abs(float(a["jitter"].std()) - math.radians(0.25)) < 0.1 * math.radians(0.25)
    assert a["speed"].tolist() == [gc.SPEED_MPS] and a["dt"].tolist() == [pytest.approx(gc.DT_S)]
    sdf = a["sdf"]
    assert sdf.shape == (1, 121, 121) and sdf.min() < 0.3 < sdf.max()  # obstacles near the robot and free space
    assert not np.array_equal(gc.build_feeds(g, 300, seed=1)["uniforms"], a["uniforms"])
    with pytest.raises(ValueError, match="k must be"):
        gc.build_feeds(g, 0)


def _draws(rng, bins, t=12, k=2000):
    idx = rng.integers(0, len(bins), (t, k))
    jitter = rng.standard_normal((t, k)).astype(np.float32) * np.float32(math.radians(0.25))
    steer = (bins[idx] + jitter).astype(np.float32)
    poses = rng.uniform(-2, 2, (3, t + 1, k)).astype(np.float32)
    poses[2] = rng.uniform(-math.pi, math.pi, (t + 1, k))
    return idx, jitter, steer, poses


def test_parity_of_identical_draws_is_perfect_and_passes_fp32(gc):
    bins = np.linspace(-0.5236, 0.5236, 31)
    idx, jitter, steer, poses = _draws(np.random.default_rng(0), bins)
    assert np.array_equal(gc.steer_bins(steer, jitter, bins), idx)
    m = gc.sampler_parity(steer, poses, steer.copy(), poses.copy(), jitter, bins)
    assert m["draw_agreement"] == m["first_step_agreement"] == m["sample_agreement"] == 1.0
    assert m["max_bin_tv"] == 0.0 and m["pose_max_abs_err_m"] == 0.0
    assert gc.judge({"s": m}, gc.TOLERANCES["fp32"]) == []


def test_flipped_draws_are_counted_and_fail_fp32(gc):
    bins = np.linspace(-0.5236, 0.5236, 31)
    idx, jitter, steer, poses = _draws(np.random.default_rng(1), bins)
    got, got_poses = steer.copy(), poses.copy()
    flip = np.zeros(steer.shape, bool)
    flip[0, :100] = True  # 5 % of the first step's draws, one bin up (or down at the top)
    step = np.where(idx[flip] < len(bins) - 1, 1, -1)
    got[flip] = (bins[idx[flip] + step] + jitter[flip]).astype(np.float32)
    got_poses[:2, :, :100] += 1.0  # those samples diverge: their poses are not judged
    m = gc.sampler_parity(steer, poses, got, got_poses, jitter, bins)
    assert m["first_step_agreement"] == pytest.approx(0.95)
    assert m["draw_agreement"] == pytest.approx(1 - 100 / steer.size)
    assert m["sample_agreement"] == pytest.approx(0.95)
    assert 0.0 < m["max_bin_tv"] <= 0.05  # histograms move at most by the flipped share
    assert m["pose_max_abs_err_m"] == 0.0
    bad = gc.judge({"steer+poses": m}, gc.TOLERANCES["fp32"])
    assert any("first_step_agreement" in b for b in bad)


def test_headings_are_compared_across_the_wrap_and_poses_judged(gc):
    bins = np.linspace(-0.5236, 0.5236, 31)
    _, jitter, steer, poses = _draws(np.random.default_rng(2), bins)
    got = poses.copy()
    poses[2, 5, 0], got[2, 5, 0] = math.pi - 1e-4, -math.pi + 1e-4  # the same heading, 2e-4 rad apart
    m = gc.sampler_parity(steer, poses, steer, got, jitter, bins)
    assert m["heading_max_abs_err_rad"] == pytest.approx(2e-4, rel=1e-2)
    got[0, 3, 7] += 0.01  # 1 cm
    m = gc.sampler_parity(steer, poses, steer, got, jitter, bins)
    assert m["pose_max_abs_err_m"] == pytest.approx(0.01, rel=1e-3)
    assert any("pose_max_abs_err_m" in b for b in gc.judge({"s": m}, gc.TOLERANCES["fp32"]))
    assert gc.judge({"s": m}, gc.TOLERANCES["fp16"]) == []


def test_plain_outputs_are_judged_relative_to_their_scale(gc):
    ref = np.full((4, 5), 20.0, np.float32)
    got = ref.copy()
    got[1, 2] += 0.01  # 5e-4 of the scale 20
    m = gc.tensor_parity(ref, got)
    assert m["max_abs_err"] == pytest.approx(0.01, rel=1e-3) and m["scale"] == 20.0
    assert gc.judge({"logits": m}, gc.TOLERANCES["fp32"]) == []
    got[1, 2] += 0.1
    assert gc.judge({"logits": gc.tensor_parity(ref, got)}, gc.TOLERANCES["fp32"])
    got[0, 0] = np.nan
    assert any("non-finite" in b for b in gc.judge({"logits": gc.tensor_parity(ref, got)}, gc.TOLERANCES["fp16"]))


def test_fp16_is_looser_than_fp32_everywhere(gc):
    a, b = gc.TOLERANCES["fp32"], gc.TOLERANCES["fp16"]
    assert b.rel_max_abs > a.rel_max_abs and b.max_bin_tv > a.max_bin_tv and b.pose_atol_m > a.pose_atol_m
    assert b.min_draw_agreement < a.min_draw_agreement and b.min_first_step_agreement < a.min_first_step_agreement


def test_a_failed_parity_or_build_fails_the_run_and_a_skip_does_not(gc):
    ok, skipped = gc.Row("g", "cpu-ep", "fp32"), gc.Row("g", "ort-trt-ep", "fp16", skipped="no provider")
    assert gc.exit_status([ok, skipped]) == 0
    assert gc.exit_status([ok, gc.Row("g", "trt-builder", "fp16", failures=["steer+poses: ..."])]) == 1
    assert gc.exit_status([ok, gc.Row("g", "trt-builder", "fp32", error="RuntimeError: ...")]) == 1


def test_no_gpu_is_a_message_and_exit_status_2():
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")  # hides any GPU, so this holds on a GPU machine too
    res = _run("--out", "unused", env=env)
    assert res.returncode == 2, res.stderr
    assert "no NVIDIA GPU" in res.stderr and "--cpu-only" in res.stderr
    assert "Traceback" not in res.stderr + res.stdout


def test_help_and_bad_arguments():
    res = _run("--help")
    assert res.returncode == 0 and "--cpu-only" in res.stdout and "Exit status" in res.stdout
    res = _run("--cpu-only", "--ks", "a,b")
    assert res.returncode == 2 and "--ks" in res.stderr and "Traceback" not in res.stderr


def test_cpu_only_writes_the_report_with_every_graph(tmp_path, graphs):
    res = _run("--cpu-only", "--ks", "32,64", "--iters", "2", "--warmup", "1", "--out", str(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    rows = report["rows"]
    assert {r["graph"] for r in rows} == set(graphs)
    assert {(r["path"], r["precision"]) for r in rows} == {("cpu-ep", "fp32"), ("cpu-ep-unoptimised", "fp32")}
    for r in rows:
        assert not r["failures"] and not r["error"] and not r["skipped"]
        assert set(r["latency"]) == ({"32", "64"} if graphs[r["graph"]].dynamic else {"-"})
    sampler = next(r for r in rows if r["path"] == "cpu-ep-unoptimised" and graphs[r["graph"]].is_sampler)
    assert sampler["parity"]["steer+poses"]["draw_agreement"] >= report["tolerances"]["fp32"]["min_draw_agreement"]
    assert report["exit_status"] == 0 and report["gpus"] == []
    md = (tmp_path / "gpu_check.md").read_text()
    assert "| cpu-ep | fp32 |" in md and "K=64 p50 / p99 [ms]" in md


def test_gpu_rows_without_the_libraries_are_skipped_with_the_reason(gc, graphs, tmp_path):
    """The GPU paths on a machine whose onnxruntime has no TensorRT provider and no CUDA runtime:
    each row says why it did not run, and a skip does not fail the check."""
    import onnxruntime as ort

    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has the TensorRT provider")
    args = gc.parse_args(["--ks", "16,32", "--iters", "1", "--warmup", "0"])
    lines = []
    rows = gc.check_graph(graphs["field"], args, tmp_path, None, float("inf"), None, lines.append)
    gpu = {(r.path, r.precision): r for r in rows if r.path in ("ort-trt-ep", "trt-builder")}
    assert set(gpu) == {(p, q) for p in ("ort-trt-ep", "trt-builder") for q in ("fp32", "fp16")}
    assert all("TensorrtExecutionProvider" in gpu["ort-trt-ep", q].skipped for q in ("fp32", "fp16"))
    assert all("CUDA runtime" in gpu["trt-builder", q].skipped for q in ("fp32", "fp16"))
    assert gc.exit_status(rows) == 0 and any("skipped" in ln for ln in lines)
    late = gc.check_graph(graphs["field"], args, tmp_path, None, 0.0, None, lines.append)  # the time bound already spent
    assert all("time budget" in r.skipped for r in late if r.path != "cpu-ep")


def test_a_provider_that_fails_is_a_failed_row_with_onnxruntimes_reason(gc, graphs, tmp_path, monkeypatch):
    """The provider list is fixed at compile time: a TensorRT provider that is listed but does not
    run the graph (onnxruntime then runs it on the CPU with a Python warning) is a failed row,
    not a CPU row passed off as TensorRT's."""
    import onnxruntime as ort

    if "TensorrtExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has the TensorRT provider")
    listed = [*ort.get_available_providers(), "TensorrtExecutionProvider"]
    monkeypatch.setattr(ort, "get_available_providers", lambda: listed)
    with pytest.warns(UserWarning), pytest.raises(RuntimeError, match=r"ran field.onnx on CPUExecutionProvider, not the TensorRT provider"):
        gc.ort_trt_runner(graphs["field"], True, tmp_path, [16, 32])


def _shell(tmp_path, fake_smi: bool):
    """scripts/gpu_check.sh with PATH holding only the tools it needs (and a fake nvidia-smi that
    reports a CUDA 13 driver), pip kept off every index."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for tool in ("bash", "sed", "head", "find", "sort", "paste", "dirname", "cat"):
        path = next((Path(d) / tool for d in os.environ["PATH"].split(os.pathsep) if (Path(d) / tool).is_file()), None)
        if path is not None:
            (bin_dir / tool).symlink_to(path)
    if fake_smi:
        smi = bin_dir / "nvidia-smi"
        smi.write_text("#!/bin/sh\necho '| NVIDIA-SMI 580.65   Driver Version: 580.65   CUDA Version: 13.0 |'\n")
        smi.chmod(0o755)
    env = {"PATH": str(bin_dir), "HOME": str(tmp_path), "PYTHON": sys.executable, "GPU_CHECK_VENV": str(tmp_path / "venv"),
           "PIP_NO_INDEX": "1", "GPU_CHECK_NVIDIA_INDEX": ""}
    return subprocess.run([str(bin_dir / "bash"), str(ROOT / "scripts" / "gpu_check.sh")], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)


def test_the_shell_script_without_a_gpu_says_so_and_exits_2(tmp_path):
    res = _shell(tmp_path, fake_smi=False)
    assert res.returncode == 2 and "no NVIDIA GPU" in res.stderr and "--cpu-only" in res.stderr
    assert not (tmp_path / "venv").exists()  # nothing installed


def test_the_shell_script_picks_the_cuda_13_pins_and_reports_a_failed_install(tmp_path):
    res = _shell(tmp_path, fake_smi=True)
    assert "driver's CUDA: 13; installing onnxruntime-gpu[cuda,cudnn]==1.32.0 tensorrt-cu13==10.16.1.11" in res.stdout
    assert res.returncode == 3 and "installing" in res.stderr and "failed" in res.stderr
    assert (tmp_path / "venv" / "bin" / "python").exists()
