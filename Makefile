# The two set-up commands of the README: `make demo` (the main job on the embedded default)
# and `make test`. Both create the virtual environment first if needed.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test test-edge test-arm64 test-hil lint typecheck

setup: $(VENV)/.installed

# torch is pinned (2.13.0, CPU) in pyproject.toml's `train` extra.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[train,dev]'
	touch $@

# stlstm-run on the synthetic drive with the shipped model; python-can's virtual bus stands in
# for SocketCAN (this machine has no CAN), and the MCAP log lands in logs/.
demo: setup
	$(BIN)/stlstm-run --can-interface virtual --can-channel demo --max-frames 400

test: setup
	$(BIN)/python -m pytest -q

# The edge install: a fresh venv with `pip install '.[test]'` (the runtime's dependencies, pytest
# and onnx for the fixture models; no train extra, so no torch), then the runtime's tests that do
# not need torch, against the installed package (not this checkout's sources).
EDGE_VENV ?= .venv-edge
test-edge:
	rm -rf $(EDGE_VENV)
	$(PYTHON) -m venv $(EDGE_VENV)
	$(EDGE_VENV)/bin/pip install -q --upgrade pip
	$(EDGE_VENV)/bin/pip install -q '.[test]'
	$(EDGE_VENV)/bin/python -c "import importlib.util as u, sys; \
	  sys.exit('torch is installed: not an edge install' if u.find_spec('torch') else 0)"
	$(EDGE_VENV)/bin/python -m pytest -q -m "not torch" tests/runtime tests/test_import_graph.py \
	  tests/test_launch.py

# The aarch64 lane (.ci/run calls it): an arm64 Debian root under qemu-user-static (cached in .arm64/), the edge
# install from aarch64 wheels, a subset of the edge tests, and x86-recorded logs replayed there
# through the fp32 and INT8 model. Correctness only: timings under emulation mean nothing.
test-arm64: setup
	bash tools/arm64_lane.sh

# Hardware-in-the-loop: natively where vcan0 exists, else inside the qemu VM (tools/vcan_vm.py).
# The bench test's model (a real ST-LSTM `tiny`) is exported here on the host first.
test-hil: setup
	$(BIN)/python tools/make_hil_model.py
	$(BIN)/python tools/vcan_vm.py -- $(BIN)/python -m pytest tests/hil -q

# ruff's rules and its formatter (pyproject.toml [tool.ruff]), then mypy over the whole tree
# ([tool.mypy]; tools/typecheck.py maps runtime/, export/ and models/ to their stlstm.* names for it).
lint: setup
	$(BIN)/ruff check models export runtime tests tools
	$(BIN)/ruff format --check models export runtime tests tools
	$(BIN)/python tools/typecheck.py

typecheck: setup
	$(BIN)/python tools/typecheck.py
