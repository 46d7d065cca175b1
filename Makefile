# hlps-jax. Every target installs first when .venv is missing or older than pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

TASK   ?= antmaze
AGENT  ?= sac
STEPS  ?= 10000
SEEDS  ?= 1
RUN    ?=
ARGS   ?=

.PHONY: install test bench bench-gp bench-env bench-train check-walls train lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

bench: bench-gp bench-env bench-train

bench-gp: $(STAMP)
	$(PY) -m experiments.bench_gp

bench-env: $(STAMP)
	$(PY) -m experiments.bench_env

bench-train: $(STAMP)
	$(PY) -m experiments.bench_train

check-walls: $(STAMP)
	$(PY) -m experiments.check_walls

# make train TASK=antmaze AGENT=sac STEPS=10000 SEEDS=1 RUN=name ARGS="--num-envs 64 ..."
train: $(STAMP)
	$(PY) -m hlps_jax.train --task $(TASK) --agent $(AGENT) --steps $(STEPS) --seeds $(SEEDS) \
	  $(if $(RUN),--run $(RUN)) $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check hlps_jax envs experiments tests
	$(PY) -m ruff format --check hlps_jax envs experiments tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
