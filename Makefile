# Both targets do their own set-up on a fresh machine: they create .venv with
# the machine's python3 (3.10-3.13), install the CPU build of torch pinned in
# constraints.txt first (an unpinned torch pulls a multi-GB CUDA build), then
# the project under the same constraints (the library itself asks torch>=2.4).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: setup test demo offline-demo bags clean

$(BIN)/.installed: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt torch
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[test]"
	touch $@

setup: $(BIN)/.installed

test: setup
	$(BIN)/python -m pytest -q

# The live ROS demo: two learning agents (redistributed vs delayed reward), each with its node, on a private domain.
demo: setup
	$(BIN)/python -m hrudder_ros.demo

# The small scored offline evaluation (no ROS), printed as a table.
offline-demo: setup
	$(BIN)/python -m hrudder_core.evaluate demo

# The two sample recordings in bags/ (live demo runs: node, simulator, recorder).
bags: setup
	$(BIN)/python -m hrudder_ros.demo --policy random --episodes 120 --seed 1 --score-every 40 --record bags/pomdp-k1-p0-r0-train.mcap
	$(BIN)/python -m hrudder_ros.demo --policy random --episodes 60 --seed 2 --score-every 20 --record bags/pomdp-k1-p0-r0-test.mcap

clean:
	rm -rf $(VENV) build *.egg-info
