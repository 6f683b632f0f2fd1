"""Data set -> training -> checkpoint -> export, on a tiny scale (seconds)."""

import pytest

pytest.importorskip("torch", reason="the train extra (not in the robot install)")
pytest.importorskip("ortools", reason="the train extra (not in the robot install)")

import json

import numpy as np

from cfu.dataset import build_dataset, load_split, split_of
from cfu.errors import DatasetError, TrainingError
from cfu.parallel import Parallel
from cfu.scenes import SceneSpec
from cfu.supervision.config import SupervisionConfig
from cfu.train import TrainConfig, evaluate_kl, load_checkpoint, train

SUP = SupervisionConfig(steps=3)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    manifest = build_dataset(out, "barn", n_envs=10, poses_per_env=1, seed=3, config=SUP, spec=SceneSpec(), parallel=Parallel(workers=1), scenes_per_shard=4)
    return out, manifest


def test_dataset_is_split_by_environment_and_resumable(tiny_dataset):
    out, manifest = tiny_dataset
    assert manifest["complete"] and manifest["scenes"] == 10
    assert manifest["splits"] == {"train": 8, "val": 1, "test": 1}
    recs = load_split(out, None)
    by_env = {}
    for r in recs:
        by_env.setdefault(r.meta["env"], set()).add(r.meta["split"])
        assert r.occupancy.shape == (121, 121)
        np.testing.assert_allclose(r.policy_probs.astype(np.float32).sum(1), 1.0, atol=2e-3)
        assert set(np.unique(r.policy_level)) <= {0, 1, 2}
        assert r.meta["counts"][-1] > 0
    assert all(len(s) == 1 for s in by_env.values())
    assert [split_of(i, 10, 3) for i in range(10)].count("train") == 8
    assert (out / "scenes.csv").exists() and (out / "summary.png").exists()
    # Re-running the same command does no new work.
    again = build_dataset(out, "barn", n_envs=10, poses_per_env=1, seed=3, config=SUP, spec=SceneSpec(), parallel=Parallel(workers=1), scenes_per_shard=4)
    assert "last_run" not in again or again["last_run"]["scenes"] == 0
    with pytest.raises(DatasetError, match="other settings"):
        build_dataset(out, "barn", n_envs=11, poses_per_env=1, seed=3, config=SUP, parallel=Parallel(workers=1))


@pytest.mark.parametrize("preset", ["field-small", "mlp-small"])
def test_training_learns_checkpoints_resumes_and_exports(tiny_dataset, tmp_path, preset):
    data, _ = tiny_dataset
    overrides = {"unet_base": 4, "feature_channels": 8, "field_rank": 4, "mlp_width": 32}
    cfg = TrainConfig(preset=preset, epochs=3, lr=3e-3, threads=1, scenes_per_batch=2, seed=0)
    summary = train(data, tmp_path, cfg, overrides, log=lambda *_: None)
    hist = json.loads((tmp_path / "metrics.json").read_text())["history"]
    assert len(hist) == 3 and hist[-1]["train_loss"] < hist[0]["train_loss"]  # it learns
    assert len(hist[-1]["kl_per_level"]) == 3
    for f in ("best.pt", "last.pt", "loss.png", "card.md", "card.json"):
        assert (tmp_path / f).exists(), f
    card = json.loads((tmp_path / "card.json").read_text())
    assert card["data"]["train_scenes"] == 8 and card["train_config"]["seed"] == 0 and "commit" in card
    # Resume with a larger budget continues from epoch 3.
    cfg5 = TrainConfig(preset=preset, epochs=5, lr=3e-3, threads=1, scenes_per_batch=2, seed=0)
    summary = train(data, tmp_path, cfg5, overrides, log=lambda *_: None)
    assert summary["epochs"] == 5
    assert len(json.loads((tmp_path / "metrics.json").read_text())["history"]) == 5
    with pytest.raises(TrainingError, match="another configuration"):
        train(data, tmp_path, TrainConfig(preset=preset, epochs=6, lr=1e-4, threads=1, scenes_per_batch=2), overrides, log=lambda *_: None)
    model, ckpt = load_checkpoint(tmp_path / "best.pt")
    from cfu.train import SceneTensors

    val = SceneTensors(load_split(data, "val"), SupervisionConfig(**ckpt["supervision"]))
    assert evaluate_kl(model, val)["kl"] == pytest.approx(ckpt["metrics"]["kl"], rel=1e-4)
    from export.cli import main

    assert main([str(tmp_path / "best.pt"), "--out", str(tmp_path / "onnx"), "--steps", "3"]) == 0
    assert (tmp_path / "onnx" / "sampler.onnx").exists()
    if preset != "field-small":
        return
    # Fine-tuning starts from the checkpoint's weights: its first validation is the checkpoint's.
    tuned = tmp_path / "tuned"
    logs = []
    train(data, tuned, TrainConfig(preset=preset, epochs=1, lr=0.0, threads=1, scenes_per_batch=2, init=str(tmp_path / "best.pt")), overrides, log=logs.append)
    assert any("initialised from" in m for m in logs)
    first = json.loads((tuned / "metrics.json").read_text())["history"][0]
    # lr 0: the checkpoint's weights (only BatchNorm's running statistics moved in the epoch).
    assert first["kl"] == pytest.approx(ckpt["metrics"]["kl"], rel=0.01)
    import torch

    start = torch.load(tmp_path / "best.pt", weights_only=True)["state_dict"]
    after = torch.load(tuned / "last.pt", weights_only=True)["state_dict"]
    learned = [k for k in start if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert learned and all(torch.equal(start[k], after[k]) for k in learned)
    # The leak term moves the mass the prediction puts on bins its targets give none.
    leaks = {}
    for weight in (0.0, 20.0):
        run = tmp_path / f"leak{weight:g}"
        train(data, run, TrainConfig(preset=preset, epochs=6, lr=3e-3, threads=1, scenes_per_batch=2, seed=0, init=str(tmp_path / "best.pt"), leak_weight=weight),
              overrides, log=lambda *_: None)
        last = json.loads((run / "metrics.json").read_text())["history"][-1]
        assert last["objective"] == pytest.approx(last["kl"] + weight * last["leak"], rel=1e-4)
        leaks[weight] = last["leak"]
    # (Seeded: the runs differ only by the leak term. BatchNorm's running statistics, which the
    # validation uses, follow the training mode slowly on this tiny set, hence the small margin.)
    assert leaks[20.0] < leaks[0.0] - 0.005
    with pytest.raises(TrainingError, match="model configuration differs"):
        train(data, tmp_path / "other", TrainConfig(preset=preset, epochs=1, threads=1, init=str(tmp_path / "best.pt")), {**overrides, "field_rank": 2}, log=lambda *_: None)


def test_the_leak_is_the_predicted_mass_on_bins_the_target_gives_none():
    import torch

    from cfu.train import _leak_rows

    q = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.1, 0.8]])
    target = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.5, 0.5]])
    assert _leak_rows(q.log(), target).tolist() == pytest.approx([0.5, 0.1])


def test_envs_command_writes_maps_and_previews(tmp_path):
    from cfu.cli import main

    assert main(["envs", "--kind", "barn", "-n", "2", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["barn_0000.npz", "barn_0000.png", "barn_0001.npz", "barn_0001.png", "manifest.json"]
    from cfu.envs import load_environment

    env = load_environment(tmp_path / "barn_0000.npz")
    assert env.grid.occupied.shape == (92, 172) and env.tasks[0].goal == (6.5, 0.0)


def test_the_local_map_spec_travels_from_the_data_set_into_the_model_and_its_export(tmp_path):
    """A data set built on a 0.1 m local map trains a model on 0.1 m SDFs and exports metadata that
    says 0.1 m: the map geometry has one home, the data set's manifest."""
    from cfu.inference import SessionConfig, make_session
    from cfu.maps import signed_distance
    from cfu.perception import LocalMapSpec
    from cfu.train import SceneTensors, data_sources
    from export.cli import main as export_main

    spec = SceneSpec(local_map=LocalMapSpec(size_cells=61, resolution_m=0.1, inflation_radius_cells=1))
    data = tmp_path / "ds"
    build_dataset(data, "barn", n_envs=10, poses_per_env=1, seed=4, config=SUP, spec=spec, parallel=Parallel(workers=1))
    dirs, sup, local_map, _ = data_sources([data])
    assert local_map.resolution_m == 0.1 and local_map.size_cells == 61
    records = load_split(data, "train")
    assert records[0].occupancy.shape == (61, 61)
    tensors = SceneTensors(records, sup, local_map.resolution_m)
    np.testing.assert_allclose(tensors.sdf[0], signed_distance(records[0].occupancy, 0.1), atol=1e-6)  # metres, at 0.1 m per pixel
    summary = train(data, tmp_path / "run", TrainConfig(epochs=1, threads=1, scenes_per_batch=2), {"unet_base": 4, "feature_channels": 8, "field_rank": 4},
                    log=lambda *_: None)
    assert summary["model_config"]["map_resolution_m"] == 0.1 and summary["model_config"]["map_size"] == 61
    assert export_main([str(tmp_path / "run" / "best.pt"), "--out", str(tmp_path / "onnx"), "--steps", "3", "--graphs", "sampler"]) == 0
    meta = make_session(tmp_path / "onnx" / "sampler.onnx", SessionConfig(providers=("CPUExecutionProvider",), intra_op_threads=1)).metadata
    assert meta.map_resolution_m == 0.1 and meta.map_size == 61


def test_calibration_folds_the_temperature_of_the_lowest_rollout_kl_into_the_model(tiny_dataset, tmp_path):
    import torch

    from cfu.calibrate import fold_temperature
    from cfu.cli import main

    data, _ = tiny_dataset
    overrides = {"unet_base": 4, "feature_channels": 8, "field_rank": 4}
    train(data, tmp_path / "run", TrainConfig(preset="field-small", epochs=1, lr=3e-3, threads=1, scenes_per_batch=2, seed=0), overrides, log=lambda *_: None)
    out = tmp_path / "cal"
    assert main(["calibrate", "--model", str(tmp_path / "run" / "best.pt"), "--data", str(data), "--out", str(out),
                 "--temperatures", "1,0.5,0.25", "--scenes", "2", "--samples", "500"]) == 0
    result = json.loads((out / "calibration.json").read_text())
    grid = {r["temperature"]: r for r in result["grid"]}
    assert set(grid) == {1.0, 0.5, 0.25} and len(result["scenes"]) == 1  # the tiny set has one validation scene
    assert result["temperature"] == min(grid, key=lambda t: grid[t]["kl"])
    assert 0.0 <= result["targets"]["kl"] < min(r["kl"] for r in result["grid"])  # the tables it imitates, followed
    for f in ("best.pt", "calibration.csv", "calibration.png", "card.md", "card.json"):
        assert (out / f).exists(), f
    assert json.loads((out / "card.json").read_text())["calibration"]["temperature"] == result["temperature"]
    # The calibrated network is the trained one with its logits divided by tau.
    base, _ = load_checkpoint(tmp_path / "run" / "best.pt")
    tuned, ckpt = load_checkpoint(out / "best.pt")
    assert ckpt["calibration"]["temperature"] == result["temperature"]
    sdf = torch.from_numpy(np.full((1, 121, 121), 1.5, np.float32))
    states = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.2, 0.3]])
    with torch.no_grad():
        expect = base.logits(base.encode(sdf), states) / result["temperature"]
        torch.testing.assert_close(tuned.logits(tuned.encode(sdf), states), expect, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        fold_temperature(ckpt["state_dict"], "field", 0.0)
    assert main(["calibrate", "--model", str(out / "best.pt"), "--data", str(data), "--out", str(tmp_path / "x"), "--temperatures", "1,a"]) == 2
