# LADY — common commands. `make help` lists them.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: help install demo test test-all lint format benchmark clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  %-12s %s\n", $$1, $$2}'

$(PY):
	python3 -m venv $(VENV)
	$(PY) -m pip install --upgrade pip

# The editable install is redone only when pyproject.toml changes (the stamp file is newer otherwise).
STAMP := $(VENV)/.installed-dev

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -e ".[dev]"
	touch $@

install: $(STAMP)  ## install the project with its dev extras into .venv (again only if pyproject.toml changed)

demo: $(STAMP)  ## install, then train the default model on the synthetic world (CPU, minutes)
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-1} $(PY) -m lady.train

# One torch/OpenMP thread per test process: the tests use small tensors, where a second thread costs
# more in synchronisation than it gains (and oversubscribes a shared machine badly).
test: $(STAMP)  ## install, then run the default test suite (not slow, not gpu)
	OMP_NUM_THREADS=1 $(PY) -m pytest

test-all: $(STAMP)  ## every CPU test, slow ones included
	OMP_NUM_THREADS=1 $(PY) -m pytest -m "not gpu"

lint:  ## ruff lint + format check
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

format:  ## ruff autofix + format
	$(VENV)/bin/ruff check --fix . && $(VENV)/bin/ruff format .

benchmark: $(STAMP)  ## efficiency benchmark (latency / memory against history length)
	$(PY) -m lady.benchmark

clean:  ## remove outputs and caches
	rm -rf outputs multirun lightning_logs .pytest_cache .ruff_cache
