# Two commands do everything: `make demo` (set up, then run the main job) and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.pidcrl-installed
TESTED := $(VENV)/.pidcrl-test-installed
export MUJOCO_GL ?= egl

.PHONY: setup demo test bench clean

# The CPU build of torch is installed first and pinned, so that nothing pulls a CUDA build. Where
# pip finds no CPU wheel of torch 2.13.0 of its own (PyPI's Linux wheel is the CUDA build), name
# PyTorch's CPU index: make demo TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH_INDEX ?=
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install --quiet -e .
	touch $(STAMP)

# the test extra (pytest, pytest-xdist, hypothesis, and diffusers and ray for the two tests that check against them)
# only for the tests: `make demo` does without
$(TESTED): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(TESTED)

setup: $(STAMP)

demo: setup
	$(BIN)/python recipes/point_umaze.py pidcrl --steps 5000 --out runs/demo --overwrite \
		--set agent.hidden=256,256 --set agent.batch_size=256

# one pytest worker a core (pytest-xdist), each test file on one worker, so that a file's
# module-scoped fixtures are built once, the slowest files first (tests/conftest.py) so that the
# workers finish together; PYTEST_WORKERS=0 runs the suite in this process
PYTEST_WORKERS ?= auto
test: $(TESTED)
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) --dist loadfile --no-loadscope-reorder tests

bench: setup
	$(BIN)/python benchmarks/throughput.py

clean:
	rm -rf $(VENV) runs
