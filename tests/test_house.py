"""House rules a maintainer relies on, checked over the source tree."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [f for d in ("cfu", "onboard", "drivers", "export", "scripts", "benchmarks") for f in (ROOT / d).rglob("*.py")]


def test_one_rule_names_the_sampler_graphs():
    """``sampler_T<steps>.onnx`` is spelled in one function (cfu.inference.sampler_file_name); every
    other module asks it, so the robot, the scripts and the benchmarks cannot disagree."""
    spelled = sorted(str(f.relative_to(ROOT)) for f in SOURCES if re.search(r"sampler_T\{|sampler_T\d|\"sampler_T\"", f.read_text()))
    assert spelled == ["cfu/inference.py"], spelled


def test_the_one_loader_lists_the_shipped_horizons_when_one_is_missing():
    import pytest

    from cfu.dynamics import BicycleParams
    from cfu.inference import load_sampler, shipped_sampler_steps

    assert shipped_sampler_steps() == [12, 20]
    with pytest.raises(FileNotFoundError, match=r"sampler_T12.onnx \(12 steps\), sampler_T20.onnx \(20 steps\)"):
        load_sampler(15, BicycleParams())
    sampler = load_sampler(12, BicycleParams())
    assert sampler.meta.sampler_steps == 12
