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


#: Import names of the robot's third-party packages -> their distributions (pyproject dependencies).
ROBOT_IMPORTS = {"numpy": "numpy", "scipy": "scipy", "skimage": "scikit-image", "serial": "pyserial", "can": "python-can",
                 "yaml": "pyyaml", "PIL": "pillow", "onnxruntime": None,  # onnxruntime: NVIDIA's wheel or the cpu extra
                 "mcap": "mcap", "mcap_ros2": "mcap-ros2-support",  # the run log (imported where it is written and read)
                 "numba": "numba"}  # the compiled kernels (cfu.jit imports it, in a try: a missing numba falls back)


def _module_level_imports(path: Path) -> tuple[set, list]:
    """What importing ``path`` needs: the top-level packages it imports at module level, and the
    project files those imports name (absolute ``cfu``/``drivers`` imports and relative ones)."""
    import ast

    packages, files = set(), []
    for node in ast.parse(path.read_text()).body:
        mods = []
        if isinstance(node, ast.Import):
            mods = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            mods = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = path.parent
            for _ in range(node.level - 1):
                base = base.parent
            stem = ".".join(base.relative_to(ROOT).parts)
            target = f"{stem}.{node.module}" if node.module else stem
            mods = [target] + [f"{target}.{a.name}" for a in node.names]
        for m in mods:
            packages.add(m.split(".")[0])
            for cand in (ROOT / (m.replace(".", "/") + ".py"), ROOT / m.replace(".", "/") / "__init__.py"):
                if cand.exists():
                    files.append(cand)
    return packages, files


def test_the_documented_robot_install_is_the_packages_runtime_dependencies():
    """docs/jetson.md installs NVIDIA's onnxruntime wheel with numpy < 2 and our wheel *with* its
    dependencies (no hand-kept list to drift: the one that left scikit-image out broke routes);
    pyproject's dependencies are exactly what the robot's modules need at import, and never
    onnxruntime (pip would pull PyPI's CPU wheel over NVIDIA's)."""
    import shlex
    import sys

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10 (the Jetson's)
        import pytest

        tomllib = pytest.importorskip("tomli")
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=!~; \[]", d, maxsplit=1)[0].lower() for d in deps}
    assert "onnxruntime" not in names and "onnxruntime-gpu" not in names

    # Everything onboard/ and drivers/ import at module level, and the cfu modules that pulls in.
    queue = [f for d in ("onboard", "drivers") for f in (ROOT / d).rglob("*.py")]
    seen, packages = set(), set()
    while queue:
        f = queue.pop()
        if f in seen:
            continue
        seen.add(f)
        pk, files = _module_level_imports(f)
        packages |= pk
        queue += files
    third_party = packages - {"cfu", "onboard", "drivers", "export", "__future__"} - set(sys.stdlib_module_names)
    assert third_party <= set(ROBOT_IMPORTS), f"the robot imports {sorted(third_party - set(ROBOT_IMPORTS))} at module level"
    # (The planner's scikit-image is imported where routes are planned: a dependency all the same.)
    wanted = {d for d in ROBOT_IMPORTS.values() if d is not None}
    assert names == wanted, f"pyproject dependencies {sorted(names)} != the robot's {sorted(wanted)}"

    doc = (ROOT / "docs" / "jetson.md").read_text()
    line = next(ln for ln in doc.splitlines() if "venv/bin/pip install" in ln and "cfu_onboard" in ln)
    args = shlex.split(line)
    assert "--no-deps" not in args
    assert "numpy<2" in args  # NVIDIA's wheels for JetPack 6 are built against numpy 1.x
    assert any(a.split("/")[-1].startswith("onnxruntime_gpu-") and a.endswith(".whl") for a in args)
    assert any(a.split("/")[-1].startswith("cfu_onboard-") and a.endswith(".whl") for a in args)
    assert '"numpy<2" onnxruntime' in (ROOT / "Makefile").read_text()  # make test-robot: the same, PyPI's onnxruntime standing in
