"""Start-up refuses what would go wrong later: every problem is named, the exit status is 2 and no
CAN frame is ever sent (docs/safety.md, rows "configuration", "model", "storage")."""

from pathlib import Path

import can
import pytest

from onboard.cli import check_config, main

ROOT = Path(__file__).resolve().parents[1]
ROBOT = (ROOT / "config" / "robot.yaml").read_text()


def _robot(tmp_path, replace_lines: dict[str, str] | None = None, extra: str = "") -> Path:
    text = ROBOT
    for old, new in (replace_lines or {}).items():
        assert old in text, old
        text = text.replace(old, new)
    text = text.replace("    channel: can0", "    interface: virtual\n    channel: cfu-startup-test").replace("    interface: socketcan\n", "")
    text = text.replace("/var/lib/cfu-onboard/last-run", str(tmp_path / "run")).replace("/var/cache/cfu-onboard/trt", str(tmp_path / "trt"))
    path = tmp_path / "robot.yaml"
    path.write_text(text + extra)
    return path


@pytest.fixture()
def bus():
    b = can.Bus(interface="virtual", channel="cfu-startup-test")
    yield b
    assert b.recv(timeout=0.2) is None  # no frame was ever sent
    b.shutdown()


@pytest.mark.parametrize("old, new, key", [
    ("  auto_rearm: false", "  auto_rearm: true", "safety.auto_rearm"),
    ("  stale_after_s: 0.25", "  stale_after_s: 10", "lidar.stale_after_s"),
    ("  deadman_timeout_s: 0.2 ", "  deadman_timeout_s: 10 ", "safety.deadman_timeout_s"),
    ("  deadman_refresh_s: 0.02 ", "  deadman_refresh_s: 0.0 ", "safety.deadman_timeout_s"),  # no refresh: 0.2 s is not 50 ms before the VESC's 0.1 s
    ("  deadman_refresh_s: 0.02 ", "  deadman_refresh_s: 0.06 ", "safety.deadman_refresh_s"),  # frames not 50 ms before the VESC's 0.1 s timeout
    ("    max_steer_rad: 0.5236", "    max_steer_rad: 1.2", "actuator.actuator.max_steer_rad"),  # beyond the servo's travel
    ("    allowed_sources: [192.168.10.1]   # the Vicon PC (Tracker) only: set its address", "", "pose.vicon"),  # 0.0.0.0, anyone
    ("  deadman_timeout_s: 0.2 ", "  deadman_timeout_s: 0.2\n  deadman_timeout_s: 0.1 ", "duplicate key"),
    ("  stale_after_s: 0.3\n", "  stale_after_s: 0.3\n  jump_margin_m: 10.0\n", "pose.jump_margin_m: 10.0 breaks the safety limit"),  # onboard.limits
])
def test_a_bad_robot_configuration_is_named_and_exits_2(tmp_path, capsys, bus, old, new, key):
    path = _robot(tmp_path, {old: new})
    assert main(["--config", str(path)]) == 2
    assert key in capsys.readouterr().err
    assert main(["check-config", str(path)]) == 2


def test_an_empty_configuration_is_refused(tmp_path, capsys, bus):
    path = tmp_path / "empty.yaml"
    path.write_text("# nothing here\n")
    assert main(["--config", str(path)]) == 2
    assert "empty configuration" in capsys.readouterr().err


def test_check_config_names_the_world_run_folder_vicon_host_and_can_interface(tmp_path):
    port = tmp_path / "rplidar"
    port.write_bytes(b"")  # stands for the S2's device node: it exists, this user may read and write it
    ok = _robot(tmp_path, {"    host: 0.0.0.0 ": "    host: 127.0.0.1 ", "    port: /dev/rplidar": f"    port: {port}"})
    problems = check_config(ok, sim=False)
    assert problems == [] or all("actuator.bus" in p for p in problems), problems  # a virtual bus: nothing to check
    blocked = tmp_path / "blocked"
    blocked.write_text("a file, not a folder")
    bad = _robot(tmp_path, {"    host: 0.0.0.0 ": "    host: 10.255.255.254 ", "    interface: socketcan\n": "    interface: socketcan\n"},
                 extra="")
    text = bad.read_text().replace(str(tmp_path / "run"), str(blocked / "run")).replace("    interface: virtual\n    channel: cfu-startup-test", "    interface: socketcan\n    channel: cannot-exist0")
    bad.write_text(text)
    problems = check_config(bad, sim=False)
    joined = "\n".join(problems)
    assert "pose.vicon.host" in joined and "log.run_dir" in joined and "actuator.bus.channel" in joined
    assert "lidar.driver.port: /dev/rplidar does not exist" in joined
    sim = tmp_path / "sim.yaml"
    sim.write_text((ROOT / "config" / "sim.yaml").read_text().replace("config/worlds/s_turn.yaml", str(tmp_path / "nowhere.yaml")))
    assert any("sim.world" in p for p in check_config(sim, sim=True))


def test_a_model_with_copied_metadata_but_other_inputs_is_refused(tmp_path, capsys, bus):
    """A valid ONNX graph carrying the shipped sampler's metadata, whose inputs are not the sampler's."""
    pytest.importorskip("onnx", reason="not in the robot install")
    import onnx
    from onnx import TensorProto, helper

    from cfu.inference import default_model_dir

    good = onnx.load(str(default_model_dir() / "sampler_T20.onnx"))
    x = helper.make_tensor_value_info("sdf", TensorProto.FLOAT, [1, 121, 121])
    u = helper.make_tensor_value_info("uniforms", TensorProto.FLOAT, ["K", 20])
    steer = helper.make_tensor_value_info("steer", TensorProto.FLOAT, ["K", 20])
    graph = helper.make_graph([helper.make_node("Identity", ["uniforms"], ["steer"])], "fake", [x, u], [steer])
    fake = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    for p in good.metadata_props:
        fake.metadata_props.add(key=p.key, value=p.value)
    path = tmp_path / "fake.onnx"
    onnx.save(fake, str(path))
    cfg = _robot(tmp_path, {'  path: ""': f"  path: {path}"}, extra="")
    cfg.write_text(cfg.read_text().replace("    intra_op_threads: 2", "    intra_op_threads: 1\n    providers: [CPUExecutionProvider]"))
    assert main(["--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "inputs are" in err and "the sampler needs" in err


class _Payload:
    def __reduce__(self):  # what a crafted checkpoint would run on unpickling
        return (Path(__file__).parent.joinpath("pwned-marker").write_text, ("ran",))


def test_export_model_never_runs_code_from_a_checkpoint(tmp_path):
    pytest.importorskip("torch", reason="not in the robot install")
    import torch

    from export.cli import main as export_main

    path = tmp_path / "crafted.pt"
    torch.save({"model_config": {}, "state_dict": {}, "supervision": {}, "x": _Payload()}, path)
    marker = Path(__file__).parent / "pwned-marker"
    try:
        assert export_main([str(path), "--out", str(tmp_path / "out")]) == 2
        assert not marker.exists()
    finally:
        marker.unlink(missing_ok=True)


@pytest.mark.parametrize("sim", [False, True])
def test_a_bad_route_file_is_named_and_exits_2(tmp_path, capsys, bus, sim):
    route = tmp_path / "route.txt"
    route.write_text("0 0\n1 nan\n")
    args = ["--sim", "--lockstep", "--route", str(route)] if sim else ["--config", str(_robot(tmp_path)), "--route", str(route)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "route.txt" in err and "Traceback" not in err


def test_check_config_of_a_simulator_file_without_sim_says_how_to_check_it(capsys):
    sim = ROOT / "config" / "sim.yaml"
    assert main(["check-config", str(sim)]) == 2  # the robot's rules: Vicon on every interface
    assert f"check-config --sim {sim}" in capsys.readouterr().err
    assert main(["check-config", "--sim", str(sim)]) == 0


def test_check_config_names_a_missing_onnxruntime_and_a_map_without_its_route_planner(tmp_path, monkeypatch):
    """What the robot install could leave out fails check-config at once, with a message (it used
    to pass, and to fail at the first route request, or to print an empty one)."""
    import sys

    port = tmp_path / "rplidar"
    port.write_bytes(b"")
    cfg = _robot(tmp_path, {"    host: 0.0.0.0 ": "    host: 127.0.0.1 ", "    port: /dev/rplidar": f"    port: {port}"})
    cfg.write_text(cfg.read_text().replace("control:\n", f"control:\n  map: {ROOT / 'config' / 'worlds' / 's_turn.yaml'}\n", 1))
    assert not [p for p in check_config(cfg, sim=False) if "actuator.bus" not in p]
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails with an empty-message ImportError's kin
    monkeypatch.setitem(sys.modules, "skimage.graph", None)
    problems = "\n".join(check_config(cfg, sim=False))
    assert "model.session: onnxruntime cannot be imported (ModuleNotFoundError: import of onnxruntime halted" in problems
    assert "control.planner: routes on control.map cannot be planned" in problems and "scikit-image" in problems
