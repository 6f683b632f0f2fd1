"""The robot without its compiled path: a numba that does not import (or ``CFU_JIT=0``) runs the
numpy references, says so once, and drives the same simulated run to its goal."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_simulated_robot_arrives_on_the_numpy_path_and_the_log_says_it(tmp_path):
    env = {**os.environ, "CFU_JIT": "0", "PYTHONPATH": str(ROOT)}
    run = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "onboard", "--sim", "--lockstep", "--config", str(ROOT / "config" / "sim.yaml"),
                        "--run-dir", str(run)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    log = p.stdout + p.stderr
    assert log.count("compiled kernels off (CFU_JIT=0): the numpy path runs, the control cycle is slower") == 1
    summary = json.loads((run / "summary.json").read_text())
    assert summary["success"] and summary["runtime_outcome"] == "arrived", summary
