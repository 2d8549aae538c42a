# `make demo` and `make test` each do the whole set-up on a fresh machine (as root):
# system libraries, a .venv, the package; then they run.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# torch 2.13.0: a CPU build lies on local disk on our CI machines; elsewhere pip fetches it.
TORCH ?= torch==2.13.0
EXTRAS ?= cpu,dev
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: demo test test-slow install sysdeps lint bench clean

sysdeps:
	@bash scripts/install-system-deps.sh

$(STAMP): pyproject.toml scripts/install-system-deps.sh
	@bash scripts/install-system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	@touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: $(STAMP) lint
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

demo: $(STAMP)
	@bash examples/demo.sh

bench: $(STAMP)
	$(PY) benchmarks/bench_tile.py

clean:
	rm -rf $(VENV) demo-workspace .pytest_cache .ruff_cache
