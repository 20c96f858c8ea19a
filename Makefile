# Two commands: `make demo` (set up, then run the demo) and `make test` (set up, then run the tests: the host suite,
# then the board-side suite from the installed wheel in a board-like venv).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
BOARD_VENV := build/board-venv
BOARD_REC := build/board-env
# The suites run on one pytest-xdist worker per core, at most 4, each worker pinned to its share of the cores
# (tests/conftest.py): on 2 cores the host suite took 302 s instead of 492 s (docs/EMULATION.md). `make test
# PYTEST_WORKERS=` runs them in one process.
PYTEST_WORKERS ?= -n auto --maxprocesses 4

.PHONY: demo test host-test board-test setup clean

demo: $(STAMP)
	$(BIN)/superpoint-dpu demo

test: host-test board-test

host-test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python tools/import_graph.py
	$(BIN)/python -m pytest -q $(PYTEST_WORKERS)

# The board's environment (numpy 1.26, no torch/onnx/onnxruntime/amd-quark), the wheel installed without the host
# extras; the fake DPU replays what record.py recorded on the host; the board's recording is compared with the
# emulation by the host's CLI, as a board owner would do on a PC (tests/board_env/).
board-test: $(STAMP)
	rm -rf build/wheel $(BOARD_VENV) $(BOARD_REC)
	@echo "board-test: building the wheel and a board-like venv (numpy 1.26, no host extras)"
	$(BIN)/python -m pip wheel --quiet --no-deps --no-build-isolation -w build/wheel .
	$(PYTHON) -m venv $(BOARD_VENV)
	$(BOARD_VENV)/bin/python -m pip install --quiet -c tests/board_env/constraints.txt \
		"$$(ls build/wheel/superpoint_dpu-*.whl)[eval]" pytest pytest-xdist hypothesis nbclient nbformat ipykernel
	@echo "board-test: the host suite against the wheel without torch/onnx/onnxruntime/amd-quark (numpy-only tests run)"
	cd build && $(CURDIR)/$(BOARD_VENV)/bin/pytest -q $(PYTEST_WORKERS) -p no:cacheprovider --rootdir=$(CURDIR) $(CURDIR)/tests
	$(BIN)/python tests/board_env/record.py $(BOARD_REC)
	cd build && SUPERPOINT_DPU_BOARD_ENV=$(CURDIR)/$(BOARD_REC) SUPERPOINT_DPU_HOST_CLI=$(CURDIR)/$(BIN)/superpoint-dpu \
		$(CURDIR)/$(BOARD_VENV)/bin/pytest -q -p no:cacheprovider --rootdir=$(CURDIR) $(CURDIR)/tests/board_env

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	@echo "setting up $(VENV) (the first time takes a few minutes: PyTorch, onnxruntime, amd-quark)"
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --progress-bar on -c constraints.txt -e ".[host,eval,qat,fast,dev]"
	touch $(STAMP)

clean:
	rm -rf $(VENV) build out .pytest_cache
