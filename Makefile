# hlps-jax. Every target installs first when .venv is missing or older than pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

TASK   ?= antmaze
AGENT  ?= hlps

.PHONY: install test bench bench-gp bench-env check-walls train lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: bench-gp bench-env

bench-gp: $(STAMP)
	$(PY) -m experiments.bench_gp

bench-env: $(STAMP)
	$(PY) -m experiments.bench_env

check-walls: $(STAMP)
	$(PY) -m experiments.check_walls

train: $(STAMP)
	@echo "make train TASK=$(TASK) AGENT=$(AGENT): the jitted trainer arrives with issue #4 (flat SAC)"
	@echo "and issue #5 (HLPS). Until then, try the pure core:  $(PY) -m experiments.demo_core"
	$(PY) -m experiments.demo_core

lint: $(STAMP)
	$(PY) -m ruff check hlps_jax envs experiments tests
	$(PY) -m ruff format --check hlps_jax envs experiments tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
