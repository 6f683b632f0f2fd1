# Quick start: `make sim` runs the simulated robot, `make test` runs the tests.
# Both create .venv and install what they need (torch 2.13.0 first: the CPU wheel on disk).
VENV ?= .venv
PY := $(VENV)/bin/python
SIM_STAMP := $(VENV)/.installed-sim
TEST_STAMP := $(VENV)/.installed-test
# The robot's install on the robot's Python (JetPack 6: 3.10), from a wheel, as docs/jetson.md does it.
ROBOT_VENV ?= .venv-robot
PY310 ?= $(firstword $(wildcard $(HOME)/.pyenv/versions/3.10*/bin/python3.10) $(shell command -v python3.10))

.PHONY: setup sim test test-robot lint bench clean-venv

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# The sim loads neither torch nor the training extras: onnxruntime (CPU) and matplotlib for its plot.
$(SIM_STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[cpu,viz]'
	touch $@

$(TEST_STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[train,dev,bench,live]'
	touch $@

setup: $(TEST_STAMP)

sim: $(SIM_STAMP)
	$(VENV)/bin/cfu-onboard --sim

test: $(TEST_STAMP)
	$(PY) -m pytest -q

# The documented robot install (docs/jetson.md section 2) in a fresh Python 3.10 venv, PyPI's
# onnxruntime standing in for NVIDIA's wheel; then what the robot runs, and its tests (what it does
# not install, torch, onnx, OR-Tools, matplotlib, is skipped).
test-robot:
	@test -n "$(PY310)" || { echo "test-robot: no Python 3.10 (set PY310=/path/to/python3.10)"; exit 2; }
	rm -rf $(ROBOT_VENV) build/robot-wheel
	$(PY310) -m venv $(ROBOT_VENV)
	$(ROBOT_VENV)/bin/pip install -q --upgrade pip
	$(ROBOT_VENV)/bin/pip wheel -q --no-deps -w build/robot-wheel .
	$(ROBOT_VENV)/bin/pip install -q "numpy<2" onnxruntime "$$(ls build/robot-wheel/cfu_onboard-*.whl)[dev]"
	# (the console script imports the installed wheel, not this checkout; the configuration's paths are the checkout's)
	$(ROBOT_VENV)/bin/cfu-onboard check-config --sim config/sim_route.yaml
	$(ROBOT_VENV)/bin/cfu-onboard --sim --lockstep --config config/sim_route.yaml --run-dir build/robot-sim
	$(ROBOT_VENV)/bin/python -m pytest -q -p no:cacheprovider

# The quality gate: ruff's rule set and mypy's type check (pyproject.toml says what each covers).
lint: $(TEST_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

clean-venv:
	rm -rf $(VENV)
