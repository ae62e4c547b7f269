# The two commands: `make demo` and `make test`. Both create .venv and install what is missing.
PY ?= python3
VENV := .venv
PYTHON := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
PYTEST := $(PYTHON) -m pytest

.PHONY: install demo test test-quick test-all test-avx2 bench clean

$(PYTHON):
	$(PY) -m venv $(VENV)
	$(PYTHON) -m pip install -q --upgrade pip

$(STAMP): pyproject.toml scripts/install_system_deps.sh | $(PYTHON)
	bash scripts/install_system_deps.sh
	$(PYTHON) -m pip install -q torch==2.13.0
	$(PYTHON) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

## The main job: the scripted pouring demonstrator, writing a video (and a PNG of 8 of its frames,
## the still the README shows) and printing its success.
demo: $(STAMP)
	$(PYTHON) -m tasks.pour --demo --dof 3 --seed 0 --episodes 1 --out out/demo --still

## Everything but the tests marked slow (keeps under 15 minutes on a 2-vCPU machine).
test: $(STAMP)
	$(PYTEST) -m "not slow" -q

## The fastest subset, for development loops.
test-quick: $(STAMP)
	$(PYTEST) -m "not slow" -q -x --ignore=tests/test_tasks_pour.py

## The learner's tests as on an AVX2-only CPU (run by CI after `make test`): torch's kernels capped
## at AVX2, tfn's native kernels built without AVX-512 (so without the bf16 ones), precision auto = fp32.
test-avx2: $(STAMP)
	ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2 $(PYTEST) -m "not slow" -q tests/test_tfn_*.py

## All tests, slow ones included.
test-all: $(STAMP)
	$(PYTEST) -q

bench: $(STAMP)
	$(PYTHON) -m tools.bench all

clean:
	rm -rf out .pytest_cache
