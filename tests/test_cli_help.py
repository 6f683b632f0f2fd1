import subprocess
import sys

import pytest

COMMANDS = [
    ["cfu", "--help"],
    ["cfu", "envs", "--help"],
    ["cfu", "supervise", "--help"],
    ["cfu", "dataset", "--help"],
    ["cfu", "train", "--help"],
    ["cfu", "calibrate", "--help"],
    ["cfu", "eval", "--help"],
    ["cfu-onboard", "--help"],
    ["cfu-onboard", "replay", "--help"],
    ["cfu-onboard", "log-to-jsonl", "--help"],
    ["export-model", "--help"],
    ["cfu-bench-latency", "--help"],
]
ENTRY = {
    "cfu": "from cfu.cli import main",
    "cfu-onboard": "from onboard.cli import main",
    "export-model": "from export.cli import main",
    "cfu-bench-latency": "from onboard.bench_latency import main",
}


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: " ".join(c))
def test_every_command_has_help(cmd):
    code = f"import sys; {ENTRY[cmd[0]]}; sys.exit(main({cmd[1:]!r}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout.lower()


def test_robot_path_does_not_import_torch():
    code = "import sys; import onboard.cli, onboard.runtime, onboard.planner, onboard.sim, onboard.bench_latency, drivers.can, drivers.rplidar, drivers.vicon, cfu.inference; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
