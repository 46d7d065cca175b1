# hlps-jax. Every target installs first when .venv is missing or older than pyproject.toml.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

TASK   ?= antmaze
AGENT  ?= hlps
STEPS  ?= 10000
SEEDS  ?= 1
RUN    ?=
NOISE  ?=
REWARD ?=
IMAGE  ?=
EVAL   ?=
EXP    ?= ablation
ARGS   ?=
# XLA's persistent compilation cache for the commands that train or evaluate (not for the
# benchmarks, which time compilation, nor the tests): a rerun of the same program skips XLA's
# compile (CPU, antmaze HLPS: 60.9 s -> 21.9 s, make bench-compile, BENCHMARKS.md). JAX_CACHE= turns it off.
JAX_CACHE ?= $(CURDIR)/.cache/jax
CACHE_ENV := $(if $(JAX_CACHE),JAX_COMPILATION_CACHE_DIR=$(JAX_CACHE))

.PHONY: install test bench bench-gp bench-env bench-train bench-devices bench-hlps bench-compile bench-eval check-walls \
	check-learning \
	train eval paper figures lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadgroup --durations=15 tests

bench: bench-gp bench-env bench-train bench-devices bench-hlps bench-compile bench-eval

bench-gp: $(STAMP)
	$(PY) -m experiments.bench_gp

bench-env: $(STAMP)
	$(PY) -m experiments.bench_env

bench-train: $(STAMP)
	$(PY) -m experiments.bench_train

# Throughput against the device count (issue #9); on the CPU two forced host devices.
bench-devices: $(STAMP)
	XLA_FLAGS=--xla_force_host_platform_device_count=2 $(PY) -m experiments.bench_devices

bench-hlps: $(STAMP)
	$(PY) -m experiments.bench_hlps

# the trainer's compile time, cold vs warm XLA compilation cache, same run
bench-compile: $(STAMP)
	$(PY) -m experiments.bench_compile

# the evaluation's cost against the snapshots it evaluates at once (eval_group), same run
bench-eval: $(STAMP)
	$(PY) -m experiments.bench_eval --task antmaze --seeds 1 --episodes 2 --repeats 1

# HLPS on the point-mass U-maze: prints its curve, exit 0 at >= 0.8 eval success.
check-learning: $(STAMP)
	$(CACHE_ENV) $(PY) -m experiments.check_learning $(ARGS)

# make eval RUN=antpush_hlps: success rates of the latest checkpoint and a rollout GIF
eval: $(STAMP)
	$(CACHE_ENV) $(PY) -m hlps_jax.evaluate --run $(RUN) $(ARGS)

check-walls: $(STAMP)
	$(PY) -m experiments.check_walls $(ARGS)

# make train TASK=antpush AGENT=hlps STEPS=10000 SEEDS=1 RUN=name NOISE=0.1 REWARD=sparse
#            IMAGE=true EVAL=5000 ARGS="--num-envs 64 ..."
train: $(STAMP)
	$(CACHE_ENV) $(PY) -m hlps_jax.train --task $(TASK) --agent $(AGENT) --steps $(STEPS) --seeds $(SEEDS) \
	  $(if $(RUN),--run $(RUN)) $(if $(NOISE),--env.xy-noise $(NOISE)) \
	  $(if $(REWARD),--env.reward $(REWARD)) $(if $(IMAGE),--env.image $(IMAGE)) \
	  $(if $(EVAL),--eval-every $(EVAL)) $(ARGS)

# make paper EXP=table3 ARGS="--steps 5000000 --seeds 10" (the paper's protocol; see
# experiments/paper.py for table1 table3 noise window ablation transfer latents), then
# make figures: every PNG and table from results/*/runs.csv, no training.
paper: $(STAMP)
	$(CACHE_ENV) $(PY) -m experiments.paper $(EXP) $(ARGS)

figures: $(STAMP)
	$(PY) -m experiments.figures

lint: $(STAMP)
	$(PY) -m ruff check hlps_jax envs experiments tests
	$(PY) -m ruff format --check hlps_jax envs experiments tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
