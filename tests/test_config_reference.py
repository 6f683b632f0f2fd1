"""The configuration reference (docs/config.md), the JSON Schema (config/robot.schema.json) and
``check-config --defaults`` come from the dataclasses, and stay in step with them."""

import json
from pathlib import Path

import pytest
import yaml

from onboard.config_docs import DOC, SCHEMA, defaults_yaml, main, reference_markdown, schema

ROOT = Path(__file__).resolve().parents[1]


def test_the_reference_and_the_schema_are_up_to_date():
    assert DOC.read_text() == reference_markdown(), "run `python -m onboard.config_docs`"
    assert SCHEMA.read_text() == schema(), "run `python -m onboard.config_docs`"
    assert main(["--check"]) == 0


def test_every_key_of_the_reference_has_a_type_and_the_ranges_are_the_validators():
    from cfu.config_reference import reference_rows
    from onboard.config import RobotConfig

    rows = {r.key: r for r in reference_rows(RobotConfig)}
    assert rows["control.rate_hz"].range == "[1.0, 200.0]" and rows["control.rate_hz"].default == "10.0"
    assert rows["safety.deadman_timeout_s"].type == "number" and rows["safety.deadman_timeout_s"].meaning
    assert rows["lidar"].type == "section"
    assert all(r.type for r in rows.values())


@pytest.mark.parametrize("name", ["robot.yaml", "sim.yaml", "sim_route.yaml"])
def test_the_shipped_configurations_satisfy_the_schema(name):
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(yaml.safe_load((ROOT / "config" / name).read_text()), json.loads(schema()))


def test_the_schema_refuses_what_the_loader_refuses():
    jsonschema = pytest.importorskip("jsonschema")
    s = json.loads(schema())
    for bad in ({"control": {"rate_hz": 0}}, {"control": {"rat_hz": 10}}, {"safety": {"auto_rearm": "yes"}},
                {"control": {"mpc": {"moving_in_map": "some"}}}, {"sim": {"start_pose": [1.0, 2.0]}}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, s)


def test_check_config_defaults_prints_a_configuration_that_loads_to_the_defaults(tmp_path, capsys):
    from onboard.cli import main as cli
    from onboard.config import RobotConfig, load_config

    assert cli(["check-config", "--defaults"]) == 0
    out = capsys.readouterr().out
    assert out == defaults_yaml()
    path = tmp_path / "defaults.yaml"
    path.write_text(out)
    assert load_config(path) == RobotConfig()
