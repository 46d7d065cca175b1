"""Shared test settings. Tests run on the CPU in float32 (the library's dtype); references are
float64 NumPy/SciPy written in the tests, or independent libraries run under x64."""

import os
import shutil
import tempfile
import uuid
import zlib
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite compiles with LLVM at -O0 (XLA's CPU backend optimisation level 0): XLA's compile
# is most of the suite's time on 2 cores, and the level leaves the optimised HLO (which ops,
# fused how) as it is; only the machine code is less tuned. This process, its xdist workers
# and the subprocesses the tests start inherit it; benchmarks and training keep XLA's level 3.
# Programs that a test runs for many steps (the maze rollouts, the point trainer) ask
# for level 3 back with ``compiler_options=OPTIMISED``: their run time, not their compile,
# is what counts (the suite: 22:35 at level 3, 21:07 at 0 everywhere, on 2 cores).
if "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()
OPTIMISED = {"xla_backend_optimization_level": 3}  # XLA's default level, for one program


def _run_cache_dir(config) -> Path:
    """XLA's persistent compilation cache of this test run, shared by the xdist workers (one
    run id for all): a program that one test compiled — in either worker, or for another
    object with the same model — loads from disk in another test instead of compiling again.
    Fresh per run, so no result depends on an earlier run."""
    worker = getattr(config, "workerinput", None)
    run = worker["testrunuid"] if worker else getattr(config.option, "testrunuid", None)
    return Path(tempfile.gettempdir()) / f"hlps-jax-tests-xla-{run or os.getpid()}"


def pytest_configure(config):
    if not hasattr(config, "workerinput") and hasattr(config.option, "testrunuid"):
        # xdist's controller: fix the run id now, before its workers start, so that they
        # and this process name the same cache folder.
        config.option.testrunuid = config.option.testrunuid or uuid.uuid4().hex
    cache = str(_run_cache_dir(config))
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache  # this process, its workers, subprocesses
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        import jax  # a process that runs tests: in case jax was imported before this hook

        jax.config.update("jax_compilation_cache_dir", cache)


def pytest_sessionfinish(session):
    """The controller (or a run without workers) removes the run's cache at the end."""
    if not hasattr(session.config, "workerinput"):
        shutil.rmtree(_run_cache_dir(session.config), ignore_errors=True)


# Fixtures that build something expensive once (a compiled env program, a training run) and
# share it between tests. ``make test`` runs xdist with ``--dist loadgroup``: every test that
# uses one of them goes to the same worker, so each is built once per run instead of once per
# worker. Per-task fixtures are grouped per task (the test's ``name`` parameter).
SHARED_FIXTURES = ("rollout", "arm", "agent_rollout", "hlps_run", "point_run", "one_host", "hiro")


# Tests that share no grouped fixture but take 25 s or more (their time in the suite on this
# 2-core machine). xdist hands out groups of several tests first, then single tests in
# collection order; these go first among the single tests, longest first, so that neither
# worker is left with a long test when the other has finished (a measured run ended on
# `make train` end to end, 74 s after the other worker had stopped; BENCHMARKS.md).
LONG_SINGLE_TESTS = (
    "test_make_train_end_to_end_runs_hlps_on_ant_push",  # 89 s
    "test_rk4_unroll_changes_the_program_not_the_values",  # 51 s
    "test_readme_training_example_runs_and_learns",  # 25 s
    "test_brax_training_wrappers_run_the_env_unchanged",  # 25 s
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        shared = [f for f in SHARED_FIXTURES if f in getattr(item, "fixturenames", ())]
        if shared:
            params = getattr(getattr(item, "callspec", None), "params", {})
            task = params.get("name", "")
            item.add_marker(pytest.mark.xdist_group(f"{shared[0]}:{task}"))
    rank = {name: i for i, name in enumerate(LONG_SINGLE_TESTS)}
    later = len(rank)  # every other test, in collection order (the sort is stable)
    items.sort(key=lambda item: rank.get(getattr(item, "originalname", ""), later))


def leaves_equal(a, b) -> bool:
    """Whether two pytrees have the same number of leaves, each bit-identical."""
    import jax

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True)
    )


@pytest.fixture
def rng(request):
    """A NumPy generator seeded from the test's name: fresh inputs per test, reproducible."""
    seed = zlib.crc32(request.node.nodeid.encode())
    return np.random.default_rng(seed)


# A small RK4 model for MJX-level checks: a box landing on the floor, a swinging pendulum
# (which never touches anything, so it has no collision pairs: less to compile).
RK4_TOY = """
<mujoco><option integrator="RK4" timestep="0.01"/>
<worldbody><geom type="plane" size="5 5 .1"/>
  <body pos="0 0 .3"><freejoint/><geom type="box" size=".1 .1 .1"/></body>
  <body pos="1 0 1"><joint type="hinge" axis="0 1 0"/>
    <geom type="capsule" fromto="0 0 0 .5 0 0" size=".05" contype="0" conaffinity="0"/></body>
</worldbody></mujoco>
"""


# 2 calls of 75 steps, episodes of 50: 3 auto-resets per env, the calls' seam mid-episode.
ROLLOUT_ENVS, ROLLOUT_STEPS, ROLLOUT_CALLS, ROLLOUT_EPISODE = 16, 75, 2, 50
# The tasks whose rollout env also serves the C-engine checks run without torso noise (the
# C engine has none); the others keep the default 0.1, so walls are also tested under noise.
ROLLOUT_NOISE = {"antmaze": 0.0, "antpush": 0.0, "antfall": 0.0}


class Rollout:
    """A task's env (episode_length ``ROLLOUT_EPISODE``, so auto-resets happen; xy_noise
    ``ROLLOUT_NOISE``) with one compiled step program, ``step(state [N], action [N, A])`` =
    :class:`envs.VmapAutoReset` on ``ROLLOUT_ENVS`` envs, which every test of the task
    shares (rollouts, C-engine checks, scripted pushes): compiling a maze's physics is most of
    a test's time on the CPU, so each task compiles it once. ``run(state, key)`` =
    ``ROLLOUT_STEPS`` steps under uniform random actions, returning the final state and the
    per-step (torso xyz, goal, done, t, final_obs, prev_obs, obs-is-finite) as NumPy."""

    def __init__(self, name):
        import jax

        import envs

        self.env = envs.make(
            name, episode_length=ROLLOUT_EPISODE, xy_noise=ROLLOUT_NOISE.get(name, 0.1)
        )
        self.wrapped = envs.VmapAutoReset(self.env)
        # Run for ROLLOUT_CALLS x ROLLOUT_STEPS steps of ROLLOUT_ENVS envs: machine code at
        # XLA's level 3 (a 64-env U-maze step: 0.25 s against 2.3 s at level 0, for ≈ 15 s
        # more compile alone, ≈ 30 s in the suite).
        self._reset = jax.jit(self.wrapped.reset, compiler_options=OPTIMISED)
        self._step = jax.jit(self.wrapped.step, compiler_options=OPTIMISED)
        self._device = jax.devices()[0]
        self._cache = None

    def _committed(self, *args):
        """jit compiles one executable for arrays it returned (committed to the device) and
        another for arrays built eagerly (``mjx.put_data``, NumPy): commit every input."""
        import jax

        return jax.device_put(args, self._device)

    def reset(self, keys):
        return self._reset(*self._committed(keys))

    def step(self, state, action):
        return self._step(*self._committed(state, action))

    def programs(self) -> int:
        """Executables compiled so far for ``step`` (the tests keep this at 1)."""
        return self._step._cache_size()

    def run(self, state, key):
        import jax
        import numpy as np

        shape = (ROLLOUT_STEPS, ROLLOUT_ENVS, self.env.action_size)
        actions = np.asarray(jax.random.uniform(key, shape, minval=-1, maxval=1))
        records = []
        for action in actions:
            prev_obs = state.obs
            state = self.step(state, action)
            data = state.pipeline_state
            records.append(
                {
                    "xyz": data.qpos[:, :3],
                    "goal": state.info["goal"],
                    "done": state.done,
                    "t": state.info["t"],
                    "final_obs": state.info["final_obs"],
                    "prev_obs": prev_obs,
                    "obs": state.obs,
                    "qvel": data.qvel,
                }
            )
        rec = jax.tree.map(lambda *x: np.stack(x), *jax.device_get(records))
        rec["finite"] = np.isfinite(rec.pop("obs")).all(-1) & np.isfinite(rec.pop("qvel")).all(-1)
        return state, rec

    def trajectory(self):
        """``ROLLOUT_CALLS`` consecutive runs from seed 0, concatenated (cached)."""
        import jax
        import numpy as np

        if self._cache is None:
            state = self.reset(jax.random.split(jax.random.PRNGKey(0), ROLLOUT_ENVS))
            parts = []
            for c in range(ROLLOUT_CALLS):
                state, rec = self.run(state, jax.random.PRNGKey(100 + c))
                parts.append(rec)
            self._cache = (state, jax.tree.map(lambda *x: np.concatenate(x), *parts))
        return self._cache


_ROLLOUTS: dict = {}


@pytest.fixture(scope="session")
def rollout():
    """``rollout(name)`` → the session's shared :class:`Rollout` for that task."""

    def get(name):
        if name not in _ROLLOUTS:
            _ROLLOUTS[name] = Rollout(name)
        return _ROLLOUTS[name]

    return get
