import pytest

pytest.importorskip("onnx", reason="the train extra (not in the robot install)")
pytest.importorskip("torch", reason="the train extra (not in the robot install)")

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import torch

from cfu.dynamics import BicycleParams
from cfu.inference import ModelMismatch, OnnxSampler, SessionConfig, make_session, onnx_field_sampler
from cfu.model import PRESETS, CFUSampler
from cfu.samplers import FieldPolicy, SampleRequest, sample_steering
from cfu.supervision.config import SupervisionConfig
from export.onnx_export import ExportConfig, export_checkpoint
from export.verify import check_graph, parity

SUP = SupervisionConfig()
CPU = SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=1)


def _tiny(head: str) -> CFUSampler:
    torch.manual_seed(0)
    preset = "field-small" if head == "field" else "mlp-small"
    model = CFUSampler(replace(PRESETS[preset], unet_base=4, feature_channels=8, field_rank=4, mlp_width=32, field_headings=8))
    # Make the distributions non-trivial: random BatchNorm statistics.
    for m in model.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    return model.eval()


@pytest.fixture(scope="module", params=["field", "mlp"])
def exported(request, tmp_path_factory):
    model = _tiny(request.param)
    out = tmp_path_factory.mktemp(f"export_{request.param}")
    graphs = ("policy", "sampler", "field", "table", "cells", "encoder") if request.param == "field" else ("policy", "sampler", "encoder", "head")
    paths = export_checkpoint(model, SUP, out, ExportConfig(steps=12, graphs=graphs))
    return model, paths


def test_graphs_pass_the_tensorrt_checks(exported):
    _, paths = exported
    for name, path in paths.items():
        report = check_graph(path)
        assert report.ok, (name, report.problems)
        assert report.opset == 17
        assert "GridSample" not in report.ops and "Loop" not in report.ops
        dynamic = {d for dims in report.inputs.values() for d in dims if isinstance(d, str)}
        assert dynamic <= {"K"}


def test_metadata_is_written(exported):
    model, paths = exported
    m = onnx.load(str(paths["sampler"]))
    props = {p.key: p.value for p in m.metadata_props}
    assert json.loads(props["action_bins_rad"]) == pytest.approx(SUP.actions_rad.tolist(), abs=1e-6)
    assert float(props["train_speed_mps"]) == 2.5 and float(props["train_dt_s"]) == 0.2
    assert props["sampler_steps"] == "12" and props["map_size"] == "121" and props["head"] == model.config.head
    info = make_session(paths["sampler"], CPU)
    assert info.provider == "CPUExecutionProvider" and info.warmup_ms > 0
    assert info.metadata.sampler_steps == 12
    from cfu.inference import _profile

    assert _profile(info.session.get_inputs(), 1024) == "uniforms:12x1024,jitter:12x1024"  # TensorRT profile


def test_onnxruntime_matches_pytorch(exported):
    model, paths = exported
    report = parity(model, SUP, paths, k=2048)
    for name, r in report.items():
        assert r["ok"], (name, r)
    assert report["sampler"]["sequence_agreement"] >= 0.999


def test_the_cells_graph_and_its_table_layer_give_the_table_graph(exported):
    """cells.onnx stops before the table layer, which its metadata carries exactly: the cells times
    the layer are the table graph's output (within float32 rounding of a 1e-4-relative Gemm)."""
    model, paths = exported
    if "cells" not in paths:
        pytest.skip("the MLP head has no field cells")
    sdf = (np.random.default_rng(0).random((1, 121, 121)) * 2.0).astype(np.float32)
    cells_info, table_info = make_session(paths["cells"], CPU), make_session(paths["table"], CPU)
    assert cells_info.metadata.graph == "cells" and cells_info.metadata.sampler_steps == 0
    layers = json.loads(cells_info.metadata.decoder)
    for key, t in (("weight", model.decoder.weight), ("bias", model.decoder.bias), ("table_weight", model.table_weight), ("table_bias", model.table_bias)):
        np.testing.assert_array_equal(np.asarray(layers[key], np.float32), t.detach().numpy())
    cells = cells_info.run({"sdf": sdf})[0]
    _, nr, _, nc = model.config.field_crop
    assert cells.shape == (nr * nc, model.config.feature_channels) and (cells >= 0).all()  # after the ReLU
    table = table_info.run({"sdf": sdf})[0]
    rows = (cells @ np.asarray(layers["table_weight"], np.float32) + np.asarray(layers["table_bias"], np.float32)).reshape(table.shape)
    np.testing.assert_allclose(rows, table, atol=1e-4 * max(1.0, float(np.abs(table).max())), rtol=0)


def test_onnx_sampler_equals_the_numpy_field_sampler(exported):
    model, paths = exported
    if "field" not in paths:
        pytest.skip("MLP head has no field graph")
    sampler = OnnxSampler(make_session(paths["sampler"], CPU), BicycleParams())
    field = onnx_field_sampler(make_session(paths["field"], CPU), BicycleParams())
    rng = np.random.default_rng(0)
    occ = rng.random((121, 121)) < 0.02
    from cfu.maps import signed_distance
    from cfu.perception import LocalMap

    sdf = signed_distance(occ, 0.05)
    u = rng.random((1024, 12), dtype=np.float32)
    j = np.zeros((1024, 12), np.float32)
    steer_onnx, poses_onnx = sampler.info.run({"sdf": sdf[None], "uniforms": u.T.copy(), "jitter": j.T.copy(), "speed": np.array([2.0], np.float32), "dt": np.array([0.1], np.float32)})
    steer_onnx, poses_onnx = steer_onnx.T, poses_onnx.transpose(2, 1, 0)  # step-major -> per sample
    policy: FieldPolicy = field.policy
    policy.prepare(LocalMap(occ, sdf, sdf, None))
    steer_np, poses_np = sample_steering(policy, 1024, 12, 2.0, 0.1, BicycleParams(), SUP.actions_rad, u, j)
    assert np.isclose(steer_np, steer_onnx, atol=1e-6).all(axis=1).mean() >= 0.999
    np.testing.assert_allclose(poses_np[:, 1], poses_onnx[:, 1], atol=1e-5)


@pytest.mark.parametrize("steps", [12, 20])
def test_shipped_sampler_graphs_draw_what_the_shipped_field_gives(steps):
    """The robot's graphs (the loop of export/graphs.py) against the numpy sampler on the shipped
    field graph, on a real local map: the same sequences for the same uniforms, at both horizons."""
    from cfu.envs import BarnSettings, generate_barn_env
    from cfu.inference import default_model_dir
    from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan

    env = generate_barn_env(np.random.default_rng(3), BarnSettings(0.3, 3))
    scan = simulate_scan(env.grid, np.array([2.5, 0.3, 0.2]), LidarSpec(n_beams=720, max_range_m=4.0))
    lm = local_map_from_scan(scan.ranges_m, scan.angles_rad, LocalMapSpec(), max_range_m=4.0)
    sampler = OnnxSampler(make_session(default_model_dir() / f"sampler_T{steps}.onnx", CPU), BicycleParams())
    field = onnx_field_sampler(make_session(default_model_dir() / "field.onnx", CPU), BicycleParams())
    rng = np.random.default_rng(1)
    u = rng.random((1024, steps), dtype=np.float32)
    j = (rng.standard_normal((1024, steps)) * 0.004).astype(np.float32)
    feeds = {"sdf": lm.sdf.astype(np.float32)[None], "uniforms": u.T.copy(), "jitter": j.T.copy(), "speed": np.array([1.5], np.float32), "dt": np.array([0.1], np.float32)}
    steer_onnx, poses_onnx = sampler.info.run(feeds)
    field.policy.prepare(lm)
    steer_np, poses_np = sample_steering(field.policy, 1024, steps, 1.5, 0.1, BicycleParams(), SUP.actions_rad, u, j)
    same = np.isclose(steer_np, steer_onnx.T, atol=1e-5).all(axis=1)
    assert same.mean() >= 0.995
    assert len(np.unique(steer_onnx[0].round(3))) > 5  # a real distribution, not one action
    np.testing.assert_allclose(poses_np[same][:, :, :2], poses_onnx.transpose(2, 1, 0)[same][:, :, :2], atol=1e-4)


def test_runtime_refuses_a_model_whose_metadata_does_not_match(exported):
    _, paths = exported
    info = make_session(paths["sampler"], CPU)
    with pytest.raises(ModelMismatch, match="max_steer_rad"):
        OnnxSampler(info, BicycleParams(max_steer_rad=0.4))
    sampler = OnnxSampler(info, BicycleParams())
    with pytest.raises(ModelMismatch, match="sampler_steps"):
        sampler.sample(SampleRequest(1.0, 0.1, 24, None), 8, np.random.default_rng(0))
    with pytest.raises(ModelMismatch, match="wheelbase_m"):
        info.metadata.check("m", wheelbase_m=0.5)


def test_session_factory_errors(tmp_path: Path):
    with pytest.raises(FileNotFoundError):
        make_session(tmp_path / "missing.onnx", CPU)
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelMismatch, match="junk.onnx"):
        make_session(tmp_path / "junk.onnx", CPU)


def test_checks_catch_forbidden_operators(tmp_path: Path):
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["N", 4])
    axis = helper.make_tensor("axis", TensorProto.INT64, [], [1])
    node = helper.make_node("CumSum", ["x", "axis"], ["y"])
    graph = helper.make_graph([node], "g", [x], [y], initializer=[axis])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, str(tmp_path / "bad.onnx"))
    report = check_graph(tmp_path / "bad.onnx")
    assert not report.ok
    assert any("CumSum" in p for p in report.problems)
    assert any("dynamic dimension 'N'" in p for p in report.problems)


def test_export_cli_refuses_opset_20(tmp_path: Path, capsys):
    """A good checkpoint, refused only for the opset (opset 20 renames GridSample's modes)."""
    from dataclasses import asdict

    from export.cli import main

    model = _tiny("field")
    ckpt = tmp_path / "tiny.pt"
    torch.save({"model_config": model.config.to_dict(), "state_dict": model.state_dict(), "supervision": asdict(SUP)}, ckpt)
    assert main([str(ckpt), "--out", str(tmp_path / "ok"), "--graphs", "sampler", "--steps", "3", "--no-verify"]) == 0
    assert main([str(ckpt), "--out", str(tmp_path / "o20"), "--opset", "20"]) == 2
    assert "opset" in capsys.readouterr().err
    assert not (tmp_path / "o20").exists()
    assert main([str(tmp_path / "missing.pt"), "--out", str(tmp_path)]) == 2


@pytest.mark.parametrize("y_half, x_range", [(2.6, (-1.4, 3.0)), (3.05, (-3.05, 3.05)), (1.0, (-3.05, 0.5)), (0.3, (1.0, 1.5))])
def test_the_cropped_unet_is_the_full_unet_on_the_crop(y_half, x_range):
    """The field head's encoder (training, evaluation and every exported graph) runs the U-Net's
    last stage on the field's crop and a halo: the same table as the whole U-Net cropped, also
    where the crop touches the grid's border."""
    import torch.nn.functional as F

    model = CFUSampler(replace(_tiny("field").config, field_y_half_m=y_half, field_x_range_m=x_range))
    model.load_state_dict(_tiny("field").state_dict())
    model.eval()
    r0, nr, c0, nc = model.config.field_crop
    sdf = torch.from_numpy(np.random.default_rng(0).uniform(-0.3, 2.0, (2, 121, 121)).astype(np.float32))
    with torch.no_grad():
        whole = F.relu(model.features(sdf)[:, :, r0 : r0 + nr, c0 : c0 + nc]).flatten(2).transpose(1, 2)
        ref = (whole @ model.table_weight + model.table_bias).reshape(-1, model.config.field_rank)
        np.testing.assert_allclose(model.encode(sdf).numpy(), ref.numpy(), atol=2e-6)


def test_the_sampler_graph_stays_finite_whatever_the_network_says():
    """Logits far beyond float32's exp range (a diverged model): the logit clip keeps every
    draw a valid steering angle and every pose finite."""
    from export.graphs import SamplerGraph

    model = _tiny("field")
    with torch.no_grad():
        model.decoder.weight.mul_(1e4)
    graph = SamplerGraph.for_supervision(model, 6, SUP)
    rng = np.random.default_rng(0)
    u = torch.from_numpy(rng.random((6, 256), dtype=np.float32))
    with torch.no_grad():
        steer, poses = graph(torch.ones(1, 121, 121), u, torch.zeros(6, 256), torch.tensor([2.0]), torch.tensor([0.1]))
    assert torch.isfinite(poses).all()
    assert (steer.abs() <= SUP.max_steer_rad + 1e-6).all()
    assert len(torch.unique(steer)) > 1


def test_the_sampler_graph_draws_in_float16_as_in_float32():
    """A TensorRT fp16 engine runs the graph's exp and CDF in float16 (largest value 65504, so
    exp(11.1) overflows). On the shipped model's logits over real local maps, the rows whose
    largest centred logit passes 11 included, the fp16 draws are the fp32 draws, and a uniform
    row (open space) still draws every bin."""
    from cfu.envs import BarnSettings, generate_barn_env
    from cfu.inference import default_model_dir
    from cfu.perception import LidarSpec, LocalMapSpec, local_map_from_scan, simulate_scan
    from cfu.train import load_checkpoint
    from export.graphs import SamplerGraph

    model, _ = load_checkpoint(default_model_dir() / "checkpoint.pt")
    graph = SamplerGraph.for_supervision(model, 3, SUP)
    rng = np.random.default_rng(1)
    rows = []
    for seed in range(40):
        env = generate_barn_env(np.random.default_rng(seed), BarnSettings(rng.uniform(0.1, 0.35), 3))
        pose = np.array([rng.uniform(1, 4), rng.uniform(-1, 1), rng.uniform(-3, 3)])
        scan = simulate_scan(env.grid, pose, LidarSpec(n_beams=720, max_range_m=4.0))
        sdf = local_map_from_scan(scan.ranges_m, scan.angles_rad, LocalMapSpec(), max_range_m=4.0).sdf
        with torch.no_grad():
            table = model.encode(torch.from_numpy(sdf.astype(np.float32))[None])
            rows.append(graph.centred_decoder @ table.t() + graph.centred_bias)  # (A, rows): centred
    centred = torch.cat(rows, dim=1)
    peaked = centred[:, centred.max(dim=0).values > 11.0]
    assert peaked.shape[1] >= 100  # the rows an unshifted fp16 exp would overflow
    for logits in (centred[:, rng.choice(centred.shape[1], 20000, replace=False)], peaked):
        u = torch.from_numpy(rng.random(logits.shape[1], dtype=np.float32))
        with torch.no_grad():
            b32 = graph._below(logits - graph.EXP_SHIFT, u).sum(dim=0)
            b16 = graph._below((logits - graph.EXP_SHIFT).half(), u.half()).sum(dim=0).float()
        assert (b32 == b16).float().mean() >= 0.98
    flat = torch.zeros(SUP.n_actions, 4096) - graph.EXP_SHIFT
    u = torch.from_numpy(rng.random(4096, dtype=np.float32)).half()
    assert len(torch.unique(graph._below(flat.half(), u).sum(dim=0))) == SUP.n_actions
