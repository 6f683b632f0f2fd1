"""Safety checks cannot be configured away silently (docs/safety.md, "Operator, configuration,
model and storage"): the robot's configuration refuses a value past a safety limit
(onboard.limits) with the key named and exit 2, at `check-config` and at a start, unless the key
is listed in `unsafe_overrides:` with a reason, which both print. A stale override is refused."""

import dataclasses
import logging
import subprocess
import sys
from pathlib import Path

import can
import pytest
import yaml

from onboard.cli import _load, main
from onboard.config import RobotConfig, load_config
from onboard.limits import LIMITS, as_yaml, check_limits, limits_table_markdown, value_at

ROOT = Path(__file__).resolve().parents[1]
CHANNEL = "cfu-overrides-test"
# Cross-checks of their own stand in front of some limits: the deadman must fire before the VESC's
# timeout, so a deadman past its limit needs a longer (overridden) VESC timeout to reach the limit.
COMPANIONS = {"safety.deadman_timeout_s": {"actuator.actuator.vesc.timeout_s": 0.6, "sim.ecu_timeout_s": 0.6}}
COMPANION_OVERRIDES = {"actuator.actuator.vesc.timeout_s"}
# The attacks of issue 28, each accepted by check-config before.
ISSUE_CASES = [("lidar.min_valid_fraction", 0.0), ("lidar.frozen_after_scans", 100), ("pose.jump_margin_m", 10.0),
               ("actuator.actuator.vesc.timeout_s", 10.0), ("actuator.actuator.vesc.timeout_brake_current_a", 0.0)]


def _field(key: str) -> dataclasses.Field:
    *parents, name = key.split(".")
    owner = value_at(RobotConfig(), ".".join(parents)) if parents else RobotConfig()
    return next(f for f in dataclasses.fields(owner) if f.name == name)


def weakened(limit) -> object:
    """A value that breaks ``limit`` and is otherwise valid (inside the key's own range)."""
    rule = limit.rule
    if rule in ("true", "false"):
        return rule != "true"
    if rule == "non-empty":
        return []
    op, bound = rule.split(" ")
    bound = float(bound)
    lo, hi = _field(limit.key).metadata.get("range", (None, None))
    is_int = isinstance(value_at(RobotConfig(), limit.key), int)
    if op in ("<=", "<"):
        candidates = [bound * 2.0, bound + 1.0, hi]
    else:
        candidates = [bound / 2.0, lo, 0.0]
    for v in candidates:
        if v is None:
            continue
        v = int(v) if is_int else float(v)
        if not limit.holds(v) and (lo is None or v >= lo) and (hi is None or v <= hi):
            return v
    raise AssertionError(f"no valid value breaks {limit}")


def _robot_yaml(tmp_path: Path, values: dict, overrides: dict | None = None) -> Path:
    """config/robot.yaml with ``values`` (dotted keys) set, the machine's things made local."""
    data = yaml.safe_load((ROOT / "config" / "robot.yaml").read_text())
    values = {"actuator.bus.interface": "virtual", "actuator.bus.channel": CHANNEL, "pose.vicon.host": "127.0.0.1",
              "log.run_dir": str(tmp_path / "run"), "model.session.trt_engine_cache_dir": str(tmp_path / "trt"), **values}
    for key, value in values.items():
        node = data
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    if overrides:
        data["unsafe_overrides"] = overrides
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture()
def bus():
    b = can.Bus(interface="virtual", channel=CHANNEL)
    yield b
    assert b.recv(timeout=0.2) is None  # no frame was ever sent
    b.shutdown()


def test_the_shipped_robot_configuration_keeps_every_limit():
    assert check_limits(load_config(ROOT / "config" / "robot.yaml")) == []


def test_every_limit_names_a_real_key_and_a_rule_that_parses():
    cfg = RobotConfig()
    assert len({limit.key for limit in LIMITS}) == len(LIMITS)
    for limit in LIMITS:
        limit.holds(value_at(cfg, limit.key))  # raises on an unknown key or rule
        assert limit.why


@pytest.mark.parametrize("key, value", ISSUE_CASES + [(lim.key, None) for lim in LIMITS if lim.key not in dict(ISSUE_CASES)
                                                      and not lim.key.startswith("actuator.actuator.generic.")],
                         ids=lambda v: v if isinstance(v, str) else None)
def test_a_weakened_value_is_refused_with_its_key_named(tmp_path, capsys, key, value):
    limit = next(lim for lim in LIMITS if lim.key == key)
    value = weakened(limit) if value is None else value
    companions = COMPANIONS.get(key, {})
    path = _robot_yaml(tmp_path, {key: value, **companions}, {k: "companion of the case" for k in companions if k in COMPANION_OVERRIDES} or None)
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{key}: {as_yaml(value)} breaks the safety limit {limit.rule}" in err and "unsafe_overrides" in err, err


@pytest.mark.parametrize("key", [lim.key for lim in LIMITS if not lim.key.startswith("actuator.actuator.generic.")])
def test_an_explicit_override_lets_the_key_through_and_is_printed(tmp_path, capsys, key):
    limit = next(lim for lim in LIMITS if lim.key == key)
    value = weakened(limit)
    companions = COMPANIONS.get(key, {})
    overrides = {key: "bench test, 2026-12-24, J. Doe", **{k: "companion" for k in companions if k in COMPANION_OVERRIDES}}
    path = _robot_yaml(tmp_path, {key: value, **companions}, overrides)
    problems_rc = main(["check-config", str(path)])
    err = capsys.readouterr().err
    assert f"UNSAFE OVERRIDE {key}: {as_yaml(value)} breaks the limit {limit.rule}" in err and "bench test, 2026-12-24, J. Doe" in err, err
    assert "breaks the safety limit" not in err  # accepted: nothing but the override is said about it
    assert problems_rc == 0, err


def test_a_start_with_an_override_prints_it_and_a_start_past_a_limit_is_refused(tmp_path, capsys, caplog, bus):
    path = _robot_yaml(tmp_path, {"lidar.min_valid_fraction": 0.0}, {"lidar.min_valid_fraction": "covered rig"})
    with caplog.at_level(logging.WARNING, logger="onboard"):
        config, _ = _load(path, sim=False)
    assert any("UNSAFE OVERRIDE lidar.min_valid_fraction: 0.0" in r.getMessage() and "covered rig" in r.getMessage() for r in caplog.records)
    # ... and the run log's config record lists it
    from onboard.runlog import RunLog

    log = RunLog(tmp_path / "log" / "run.mcap")
    log.header(config, None)
    log.close()
    from onboard.replay import read_log

    (header,) = [r for r in read_log(tmp_path / "log" / "run.mcap") if r["type"] == "config"]
    assert header["unsafe_overrides"] == [{"key": "lidar.min_valid_fraction", "value": 0.0, "limit": ">= 0.02", "reason": "covered rig"}]
    weak = _robot_yaml(tmp_path, {"pose.jump_margin_m": 10.0})
    assert main(["--config", str(weak)]) == 2  # the start refuses before the bus is opened
    assert "pose.jump_margin_m: 10.0 breaks the safety limit" in capsys.readouterr().err


@pytest.mark.parametrize("values, overrides, key", [
    ({}, {"control.rate_hz": "not a limit"}, "unsafe_overrides.control.rate_hz: not a key with a safety limit"),
    ({}, {"lidar.min_valid_fraction": "left over"}, "unsafe_overrides.lidar.min_valid_fraction: the value 0.05 keeps to its limits"),
    ({"lidar.min_valid_fraction": 0.0}, {"lidar.min_valid_fraction": " "}, "unsafe_overrides.lidar.min_valid_fraction: needs a reason"),
    ({"lidar.min_valid_fraction": 0.0}, {"lidar.min_valid_fraction": 1}, "unsafe_overrides.lidar.min_valid_fraction: expected a string"),
], ids=["unknown key", "stale", "no reason", "not text"])
def test_a_stale_or_empty_override_is_refused(tmp_path, capsys, values, overrides, key):
    path = _robot_yaml(tmp_path, values, overrides)
    assert main(["check-config", str(path)]) == 2
    assert key in capsys.readouterr().err


def test_the_simulator_is_not_held_to_the_robots_limits(tmp_path):
    text = (ROOT / "config" / "sim.yaml").read_text() + "\nunsafe_overrides: {}\n"
    path = tmp_path / "sim.yaml"
    path.write_text(text)
    data = yaml.safe_load(text)
    data.setdefault("lidar", {})["min_valid_fraction"] = 0.0
    path.write_text(yaml.safe_dump(data))
    config, _ = _load(path, sim=True)
    assert config.lidar.min_valid_fraction == 0.0


def test_the_command_line_names_the_key_and_exits_2(tmp_path):
    """The installed entry point's code path, in a process of its own."""
    path = _robot_yaml(tmp_path, {"lidar.frozen_after_scans": 100})
    out = subprocess.run([sys.executable, "-m", "onboard", "check-config", str(path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "lidar.frozen_after_scans: 100 breaks the safety limit <= 3" in out.stderr, out.stderr


def test_docs_list_the_limits_table():
    text = (ROOT / "docs" / "safety.md").read_text()
    start, end = "<!-- limits: onboard.limits.limits_table_markdown() -->\n", "\n<!-- end limits -->"
    assert start in text and end in text, "docs/safety.md lacks the generated limits table"
    table = text[text.index(start) + len(start):text.index(end)]
    assert table == limits_table_markdown(), ("docs/safety.md's limits table is out of date: paste "
                                              "`python -c 'from onboard.limits import limits_table_markdown as t; print(t())'`")
