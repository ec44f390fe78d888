# Both targets do their own set-up on a fresh machine: they create .venv with
# the machine's python3 (3.10-3.13), install the pinned CPU build of torch
# first (an unpinned torch pulls a multi-GB CUDA build), then the project.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: setup test demo offline-demo clean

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

clean:
	rm -rf $(VENV) build *.egg-info
