"""Extension by installing a package: a critic, a sampler and a controller declared as entry points
by a throwaway package that pip installs, then named in the robot's YAML (docs/api.md's recipe)."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cfu import plugins

PYPROJECT = """
[build-system]
requires = ["setuptools"]
build-backend = "setuptools.build_meta"

[project]
name = "cfu-plugin-example"
version = "0.1.0"

[project.entry-points."cfu.critics"]
prefer_slow = "cfu_plugin_example:PreferSlow"
broken = "cfu_plugin_example:NoSuchThing"

[project.entry-points."cfu.samplers"]
arcs = "cfu_plugin_example:ConstantArcs"

[project.entry-points."cfu.controllers"]
arcs-mppi = "cfu_plugin_example:ARCS_MPPI"
"""

MODULE = '''
"""A third party's critic, sampler and controller."""
from dataclasses import dataclass, field

import numpy as np

from cfu.controllers import ControllerSpec
from cfu.critics import CriticBase, CriticScore
from cfu.dynamics import rollout
from cfu.samplers import Rollouts


class PreferSlow(CriticBase):
    """Speeds above ``limit_mps`` cost their excess, every step."""

    name = "prefer_slow"

    @dataclass(frozen=True)
    class Params:
        limit_mps: float = field(default=0.8, metadata={"range": (0.0, None)})

    def score(self, states, context):
        return CriticScore(per_state=np.maximum(states[..., 3] - self.params.limit_mps, 0.0).astype(np.float32))


class ConstantArcs:
    """K constant-curvature arcs over the steering range."""

    name = "arcs"

    def __init__(self, vehicle):
        self.vehicle = vehicle

    def sample(self, request, k, rng):
        steer = np.linspace(-self.vehicle.max_steer_rad, self.vehicle.max_steer_rad, k, dtype=np.float32)
        controls = np.zeros((k, request.steps, 2), np.float32)
        controls[..., 1] = steer[:, None]
        states = rollout(np.array([0.0, 0.0, 0.0, request.speed_mps], np.float32), controls, request.dt_s, self.vehicle)
        return Rollouts(controls, states)


ARCS_MPPI = ControllerSpec("arcs", "gaussian")
'''


def _entry_points_txt() -> str:
    """The [project.entry-points] tables of PYPROJECT in the entry_points.txt format."""
    out, group = [], None
    for line in PYPROJECT.splitlines():
        if line.startswith('[project.entry-points."'):
            group = line.split('"')[1]
            out.append(f"[{group}]")
        elif line.startswith("["):
            group = None
        elif group and "=" in line:
            name, value = (part.strip().strip('"') for part in line.split("=", 1))
            out.append(f"{name} = {value}")
    return "\n".join(out) + "\n"


def _wheel(folder):
    """The throwaway package as a wheel (a zip of the module and its .dist-info with the entry
    points), written here so that no build backend is needed: the robot's Python 3.10 venv has a
    setuptools without bdist_wheel, and a test may not download one."""
    import base64
    import hashlib
    import zipfile

    name, version = "cfu_plugin_example", "0.1.0"
    info = f"{name}-{version}.dist-info"
    files = {f"{name}.py": textwrap.dedent(MODULE),
             f"{info}/METADATA": f"Metadata-Version: 2.1\nName: cfu-plugin-example\nVersion: {version}\n",
             f"{info}/WHEEL": "Wheel-Version: 1.0\nGenerator: tests/test_plugins.py\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
             f"{info}/entry_points.txt": _entry_points_txt()}
    record = []
    for path, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{path},sha256={digest},{len(text.encode())}")
    record.append(f"{info}/RECORD,,")
    files[f"{info}/RECORD"] = "\n".join(record) + "\n"
    wheel = folder / f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        for path, text in files.items():
            z.writestr(path, text)
    return wheel


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """The package's wheel installed by pip (no index, no build) into a folder."""
    wheel = _wheel(tmp_path_factory.mktemp("dist"))
    site = tmp_path_factory.mktemp("site")
    out = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(site), str(wheel)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert (site / "cfu_plugin_example-0.1.0.dist-info" / "entry_points.txt").exists()
    return site


@pytest.fixture
def with_plugin(installed, monkeypatch):
    monkeypatch.syspath_prepend(str(installed))
    plugins.refresh()
    yield
    monkeypatch.undo()
    sys.modules.pop("cfu_plugin_example", None)
    plugins.refresh()


def _robot_config(plugin_critic=True, **control):
    from onboard.config import config_from_dict

    critics = [{"name": "goal_distance", "weight": 1.0}, {"name": "obstacle", "weight": 100.0, "params": {"threshold": 0.35, "penalty": 2000.0}},
               {"name": "terminal", "weight": 5.0}] + ([{"name": "prefer_slow", "weight": 20.0, "params": {"limit_mps": 0.8}}] if plugin_critic else [])
    return config_from_dict({"control": {"mpc": {"budget": 256, "cost": {"critics": critics}}, **control}})


def test_a_critic_sampler_and_controller_from_an_installed_package_drive_the_robots_controller(with_plugin):
    from cfu.perception import LocalMapSpec, build_local_map
    from onboard.planner import build_controller

    cfg = _robot_config(controller="arcs-mppi")  # the YAML names them like built-ins
    controller, session = build_controller(cfg)
    assert session is None
    result = controller.command(1.5, np.array([3.0, 0.0], np.float32), build_local_map(np.zeros((121, 121), bool), LocalMapSpec()))
    assert "prefer_slow" in result.critics["chosen"]  # the plugin critic scored the executed plan
    assert result.init_rollouts is not None and len(result.init_rollouts) == 128  # the plugin sampler proposed half the budget


def test_without_the_package_its_names_are_refused_with_the_key_named():
    from onboard.config import ConfigError

    plugins.refresh()
    with pytest.raises(ConfigError, match=r"control.controller.*unknown controller 'arcs-mppi'"):
        _robot_config(plugin_critic=False, controller="arcs-mppi")
    with pytest.raises(ConfigError, match=r"unknown critic 'prefer_slow'"):
        _robot_config()


def test_a_plugin_that_does_not_load_is_named_with_its_error(with_plugin):
    from cfu.configuration import ConfigError
    from cfu.critics import CriticConfig, build_critic

    with pytest.raises(ConfigError, match=r"plugin 'broken' \(cfu_plugin_example:NoSuchThing\) does not load"):
        build_critic(CriticConfig("broken"))
