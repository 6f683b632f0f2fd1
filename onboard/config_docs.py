"""The robot configuration's reference (docs/config.md) and JSON Schema (config/robot.schema.json),
generated from :class:`onboard.config.RobotConfig` (:mod:`cfu.config_reference`).

    python -m onboard.config_docs            # write both
    python -m onboard.config_docs --check    # exit 1 if either is out of date (tests/test_config_reference.py)

An editor that knows JSON Schema for YAML (VS Code's YAML extension, for one) completes and checks
a configuration with the line ``# yaml-language-server: $schema=<path>/robot.schema.json``.
``cfu-onboard check-config --defaults`` prints every key at its default.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

from cfu.config_reference import json_schema, markdown_reference
from cfu.configuration import to_mapping

from .config import RobotConfig

__all__ = ["reference_markdown", "schema", "defaults_yaml", "main"]

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "config.md"
SCHEMA = ROOT / "config" / "robot.schema.json"

INTRO = """\
Every key of the robot's YAML (`config/robot.yaml`, `config/sim.yaml`), generated from the
dataclasses that validate it (`python -m onboard.config_docs`; `tests/test_config_reference.py`
keeps this page in step with the code). Units are SI and in every name. A key left out keeps its
default; an unknown key, a wrong type or a value outside its range is refused at load with the
key named (exit 2). Ranges are inclusive. Some limits depend on other keys (the deadman against
the ECU's timeout, the TensorRT profile against the budget, the VESC's minimum speed): those
cross-checks are in `onboard/config.py` and docs/safety.md. For editors: `config/robot.schema.json`
(JSON Schema 2020-12). All defaults at once: `cfu-onboard check-config --defaults`."""


def reference_markdown() -> str:
    return markdown_reference(RobotConfig, "Configuration reference", INTRO)


def schema() -> str:
    return json.dumps(json_schema(RobotConfig, "CFU-Onboard robot configuration"), indent=1) + "\n"


def defaults_yaml() -> str:
    """Every key at its default, as YAML a configuration can start from."""
    return yaml.safe_dump(to_mapping(RobotConfig()), sort_keys=False, width=120)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="only compare with the files; exit 1 if out of date")
    args = p.parse_args(argv)
    stale = []
    for path, text in ((DOC, reference_markdown()), (SCHEMA, schema())):
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(str(path.relative_to(ROOT)))
        else:
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)}")
    if stale:
        print(f"out of date: {', '.join(stale)} (run `python -m onboard.config_docs`)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
