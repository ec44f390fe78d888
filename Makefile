# Both targets do their own set-up on a fresh machine: they create .venv with
# the machine's python3 (3.10-3.13), install the pinned CPU build of torch
# first (an unpinned torch pulls a multi-GB CUDA build), then the project.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: setup test demo offline-demo bags clean

$(BIN)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

setup: $(BIN)/.installed

test: setup
	$(BIN)/python -m pytest -q

# The live ROS demo: node and simulator as two processes on a private domain.
demo: setup
	$(BIN)/python -m hrudder_ros.demo

# The small scored offline evaluation (no ROS), printed as a table.
offline-demo: setup
	$(BIN)/python -m hrudder_core.evaluate demo

# The two sample recordings in bags/ (live demo runs: node, simulator, recorder).
bags: setup
	$(BIN)/python -m hrudder_ros.demo --episodes 120 --seed 1 --score-every 40 --record bags/pomdp-k1-p0-r0-train.mcap
	$(BIN)/python -m hrudder_ros.demo --episodes 60 --seed 2 --score-every 20 --record bags/pomdp-k1-p0-r0-test.mcap

clean:
	rm -rf $(VENV) build *.egg-info
