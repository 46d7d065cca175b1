"""Frozen training configuration, per-task presets, and a command line generated from them.

Every field of :class:`TrainConfig` (and of its nested ``env``, ``sac`` and ``td3`` configs)
is a flag: ``--num-envs 64``, ``--env.xy-noise 0``, ``--sac.actor-lr 3e-4``,
``--sac.hidden 256,256``. Values are applied in the order defaults → agent preset → task
preset → flags.

Why argparse rather than tyro: the flags are generated from the same dataclasses (so nothing
is listed twice), the task preset must be applied *between* the defaults and the flags, and
a bad value must end the program with exactly one line saying what is allowed — tyro prints a
multi-line panel. It also keeps the dependency list short.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import types
import typing

from hlps_jax.agents.hlps import METHODS, HLPSConfig
from hlps_jax.sac import SACConfig
from hlps_jax.td3 import TD3Config

# Hierarchical methods (HLPS, its ablations and the HRL baselines: one agent, see METHODS)
# and the flat learners.
HIERARCHICAL = tuple(METHODS)
AGENTS = (*HIERARCHICAL, "sac", "td3")


NO_IMAGE_TASKS = ("point", "pointmaze")  # point masses: no top-down view
# The 7-DOF arms (issue #7): no x, y noise, random starts or top-down view; sparse reward.
ARM_TASKS = ("reacher7dof", "pusher7dof")
DOF_PADDINGS = ("auto", "always", "none")  # envs.ant.DOF_PADDINGS (config imports no envs)
BLOCK_TASKS = ("antpush", "antfall")  # the Ant tasks with a movable block
WALL_CONTACTS = ("torso", "torso_feet", "block_legs", "all")  # envs.ant.WALL_CONTACTS
WALL_CONTACTS_DEFAULT = "block_legs"  # envs.ant.Physics.wall_contacts's default
# what Push and Fall runs saved before env.wall_contacts existed ran with
EARLIER_WALL_CONTACTS = "torso_feet"
BLOCK_IMPEDANCE = 0.995  # envs.ant.Physics.block_impedance's default (the original's)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Task options passed to :func:`envs.make` (see :class:`envs.AntMazeEnv`)."""

    reward: str = "dense"
    xy_noise: float = 0.1
    random_start: bool = True
    image: bool = False
    # 0: the task's own (Ant 500, FourRooms 1000, pointmaze and the arms 100, point 25)
    episode_length: int = 0
    # pusher7dof only: the cylinder's density; 0: PETS' 1e-5 (docs/arm7dof.md: barely moves)
    object_density: float = 0.0
    # Ant tasks only: envs.ant.Physics.dof_padding ("auto": one inert DOF on GPUs where nv
    # divides the warp, Push and Fall; "always" resumes such a GPU run on the CPU; "none")
    dof_padding: str = "auto"
    # Ant tasks only: envs.ant.Physics.wall_contacts, which ant geoms touch walls and blocks
    # ("torso_feet", the tips alone on the block, lets a pressing torso sink into Push's block
    # to within the goal's radius; README "Choices")
    wall_contacts: str = WALL_CONTACTS_DEFAULT
    # antpush and antfall only: envs.ant.Physics.block_impedance, the ant–block contacts'
    # solimp (0.995, the original's)
    block_impedance: float = BLOCK_IMPEDANCE

    def options(self, task: str) -> dict:
        if task in ARM_TASKS:
            opts = {"reward": self.reward}
            if self.episode_length:
                opts["episode_length"] = self.episode_length
            if self.object_density:
                opts["object_density"] = self.object_density
            return opts
        opts = {"reward": self.reward, "xy_noise": self.xy_noise, "random_start": self.random_start}
        if task not in NO_IMAGE_TASKS:
            opts["image"] = self.image
            if self.dof_padding != "auto":
                opts["dof_padding"] = self.dof_padding
            if self.wall_contacts != WALL_CONTACTS_DEFAULT:
                opts["wall_contacts"] = self.wall_contacts
        if task in BLOCK_TASKS and self.block_impedance != BLOCK_IMPEDANCE:
            opts["block_impedance"] = self.block_impedance
        if self.episode_length:
            opts["episode_length"] = self.episode_length
        return opts


def mesh_shape(seeds: int, num_envs: int, devices: int) -> tuple[int, int]:
    """``(seed_devices, env_devices)`` of the ``("seeds", "envs")`` mesh over ``devices``:
    the seed axis takes ``gcd(seeds, devices)`` devices (seeds never communicate), the env
    axis the rest, which must divide ``num_envs`` (one seed over 8 GPUs: 1 × 8, its envs
    split 8 ways; 10 seeds over 4: 2 × 2). ``ValueError`` when the envs do not split."""
    seed_devices = math.gcd(seeds, devices)
    env_devices = devices // seed_devices
    if num_envs % env_devices:
        raise ValueError(
            f"{seeds} seeds x {num_envs} envs do not split over {devices} devices: the seed "
            f"axis takes gcd(seeds, devices) = {seed_devices}, leaving {env_devices} for the "
            f"envs; allowed: num_envs a multiple of {env_devices}, or devices dividing seeds"
        )
    return seed_devices, env_devices


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. Step counts are env steps *per seed* (summed over its envs).

    ``utd``: gradient updates per collected env transition. The paper updates the low level
    once per env step of its single env, so the default is 1.0, i.e.
    ``updates_per_step = round(utd · num_envs)`` updates per vectorised training step.
    ``learning_starts``: env steps of uniform random actions before the first update.
    ``eval_every``: env steps between evaluations (the paper: 25 000); a run also evaluates at
    its end. ``checkpoint_every``: evaluation intervals between checkpoints (and at the end).
    ``run``: the run's name under ``runs_dir`` (default ``<task>_<agent>``); restarting with the
    same name resumes it. ``init_from``: an HLPS run (a name under ``runs_dir``, or a path)
    whose latest checkpoint initialises this run's encoder, GP layer and low-level learner
    (the paper's transfer, e.g. Ant Fall → Ant Push); everything else starts fresh.
    ``time_limit``: wall seconds for one call of the trainer, compile included (0: none). The
    run stops at the last evaluation-interval boundary whose next interval would overrun it
    (forecast from the one before: its seconds per training step times the next one's steps,
    plus its evaluation and checkpoint time), with a checkpoint, so the same command resumes
    it. The first interval of a call always runs (nothing to forecast from yet), so compile
    plus one interval should fit. Several processes stop together (process 0 decides). For
    time-boxed jobs (a 9-minute GPU command, a cluster slot) instead of a kill that loses
    the interval in flight. Not part of a run's identity: a run resumes under any
    ``time_limit``.
    ``devices``: ``"1"`` (default), ``"all"`` or a count: the run is sharded over that many
    devices (``jax.sharding``) on a ``("seeds", "envs")`` mesh: the seeds over
    ``gcd(seeds, devices)`` of them, each seed's envs (env states, per-env carries, replay
    rows) over the rest (:func:`mesh_shape`; ``num_envs`` must split). Per-seed
    results are those of a one-device run up to float tolerance; not part of a run's
    identity either (a run resumes on any number of devices).
    ``stagger_resets``: set each env's step counter to a uniform random phase of its time
    limit before training (:func:`envs.stagger_episodes`; multiples of k for the
    hierarchical agents, so k must divide the episode length), so the first episodes end at
    spread-out steps. Without it the N envs of a seed reach every time limit together (at N
    1 024 and 500-step episodes the first is 512 k env steps per seed away) and stay in
    lockstep for the whole run; with it they fall out of step over the first episode. Only
    the first episode of each env is shorter, and those shortened episodes count in
    ``train_return``/``train_success`` (and HESS's success rate). Off by default, as in the
    runs so far. Part of a run's identity.
    ``eval_group``: evaluate this many intervals' policies in one batched evaluation program
    (default 1: each interval's right after it). An evaluation's 2 × ``eval_episodes``
    episodes per seed step one env step at a time, so on a GPU it is latency-bound (≈ 20 s of
    an 87 s interval at 10 × 1 024 on an H100) and G snapshots cost little more than one
    (on the 2-core CPU four cost 1.9 × one: BENCHMARKS.md, "Grouped evaluation").
    With G > 1 each interval ends with a copy of the agents; the first interval is
    evaluated alone (it measures the cost for ``time_limit``'s forecast; the G program runs
    it padded with copies of itself, as it does a group cut short), later ones in
    groups that end at intervals G + 1, 2G + 1, …, and a group is cut short before every
    checkpoint, a ``time_limit`` stop, a divergence error and the run's end. Checkpoints and
    ``metrics.csv`` are those of G = 1, bit for bit on the CPU (tested; each row's
    evaluation uses its interval's agents and key; ``wall_s`` is then the interval's end,
    not its evaluation's). The rows of a group are written when it is evaluated, and
    ``stop_when`` sees them then, so a stop comes at the group's end, up to G - 1 intervals
    later than with G = 1. Not part of a run's identity. On an H100 (10 seeds, HLPS on
    ``antmaze``, ``experiments/gpu/run_eval.sh``) 8 snapshots cost 1.43 × one, and a
    9-minute command at 10 × 1 024 reached 602 k env steps per seed with G = 8 against
    401 k with G = 1 (BENCHMARKS.md). Tested on one device and on the
    2 × 2 CPU mesh (4 forced devices: G = 2's rows equal G = 1's bit for bit); the copies
    keep the agents' shardings.
    ``distributed``: start JAX's distributed runtime first (``jax.distributed.initialize``;
    coordinator ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or a
    cluster JAX detects, e.g. SLURM), so that ``devices="all"`` spans every host; process 0
    logs and writes, every process checkpoints its slices.
    """

    task: str = "antmaze"
    agent: str = "sac"
    steps: int = 10_000
    seeds: int = 1
    seed: int = 0
    num_envs: int = 16
    batch_size: int = 256
    buffer_size: int = 1_000_000
    utd: float = 1.0
    learning_starts: int = 5_000
    eval_every: int = 25_000
    eval_episodes: int = 10
    checkpoint_every: int = 1
    eval_group: int = 1
    run: str = ""
    runs_dir: str = "runs"
    init_from: str = ""
    time_limit: float = 0.0
    devices: str = "1"
    distributed: bool = False
    stagger_resets: bool = False
    env: EnvConfig = EnvConfig()
    sac: SACConfig = SACConfig()
    td3: TD3Config = TD3Config()
    hlps: HLPSConfig = HLPSConfig()

    # --- derived schedule -------------------------------------------------------------
    @property
    def run_name(self) -> str:
        return self.run or f"{self.task}_{self.agent}"

    @property
    def updates_per_step(self) -> int:
        return max(1, round(self.utd * self.num_envs))

    @property
    def train_steps(self) -> int:
        """Vectorised training steps: ``steps`` rounded up to whole steps of ``num_envs``."""
        return math.ceil(self.steps / self.num_envs)

    @property
    def interval_steps(self) -> int:
        """Training steps per evaluation interval (``eval_every`` rounded, at least 1)."""
        return max(1, round(self.eval_every / self.num_envs))

    @property
    def capacity_per_env(self) -> int:
        return self.buffer_size // self.num_envs

    def validate(self, task_names=None) -> None:
        """Raise ``ValueError`` with one line naming the bad value and what is allowed."""
        _require_finite(self)
        if task_names is not None and self.task not in task_names:
            raise ValueError(f"unknown task {self.task!r}; allowed: {', '.join(task_names)}")
        if self.agent not in AGENTS:
            raise ValueError(f"unknown agent {self.agent!r}; allowed: {', '.join(AGENTS)}")
        for name in ("steps", "seeds", "num_envs", "batch_size", "eval_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        # The compiled loop counts env steps (step × num_envs) in int32.
        if (self.train_steps + self.interval_steps) * self.num_envs >= 2**31:
            raise ValueError(
                f"steps {self.steps} (with eval_every {self.eval_every}) overflows the int32 "
                "env-step counter; allowed: steps + eval_every below 2**31 (about 2.1e9) "
                "env steps per seed"
            )
        if self.devices != "all" and not (self.devices.isdigit() and int(self.devices) >= 1):
            raise ValueError(f"devices {self.devices!r}; allowed: 'all' or an integer >= 1")
        if self.devices.isdigit():
            mesh_shape(self.seeds, self.num_envs, int(self.devices))
        if self.time_limit < 0:
            raise ValueError(f"time_limit must be >= 0 seconds (0: none), got {self.time_limit}")
        if self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.eval_group < 1:
            raise ValueError(
                f"eval_group must be >= 1 (intervals evaluated together), got {self.eval_group}"
            )
        if self.learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {self.learning_starts}")
        if not self.utd > 0:
            raise ValueError(f"utd must be > 0 (updates per env transition), got {self.utd}")
        if self.capacity_per_env < 2:
            raise ValueError(
                f"buffer_size {self.buffer_size} gives {self.capacity_per_env} steps per env for "
                f"{self.num_envs} envs; allowed: buffer_size >= 2 * num_envs"
            )
        if self.batch_size > self.buffer_size:
            raise ValueError(
                f"batch_size {self.batch_size} is larger than buffer_size {self.buffer_size}; "
                "allowed: batch_size <= buffer_size"
            )
        if self.task in (*NO_IMAGE_TASKS, *ARM_TASKS) and self.env.image:
            raise ValueError(
                f"env.image: the {self.task} task has no top-down view; allowed: false"
            )
        defaults = EnvConfig()
        if self.task in ARM_TASKS and (
            self.env.xy_noise != defaults.xy_noise or self.env.random_start != defaults.random_start
        ):
            raise ValueError(
                f"env.xy_noise/env.random_start do not apply to {self.task} (its randomisation "
                "is the task's own); allowed: leave them at their defaults"
            )
        if self.env.object_density < 0 or (self.env.object_density and self.task != "pusher7dof"):
            raise ValueError(
                f"env.object_density {self.env.object_density} for {self.task}: only "
                "pusher7dof has an object; allowed: 0 (the task's own) or > 0 for pusher7dof"
            )
        if self.env.dof_padding not in DOF_PADDINGS:
            raise ValueError(
                f"env.dof_padding {self.env.dof_padding!r}; allowed: {', '.join(DOF_PADDINGS)}"
            )
        if self.task in (*NO_IMAGE_TASKS, *ARM_TASKS) and self.env.dof_padding != "auto":
            raise ValueError(
                f"env.dof_padding applies to the Ant tasks, not {self.task}; allowed: auto"
            )
        if self.env.wall_contacts not in WALL_CONTACTS:
            raise ValueError(
                f"env.wall_contacts {self.env.wall_contacts!r}; allowed: {', '.join(WALL_CONTACTS)}"
            )
        if self.task in (*NO_IMAGE_TASKS, *ARM_TASKS) and (
            self.env.wall_contacts != WALL_CONTACTS_DEFAULT
        ):
            raise ValueError(
                f"env.wall_contacts applies to the Ant tasks, not {self.task}; "
                f"allowed: {WALL_CONTACTS_DEFAULT}"
            )
        if not 1e-4 <= self.env.block_impedance <= 0.9999:
            raise ValueError(
                f"env.block_impedance must be in [0.0001, 0.9999] (MuJoCo's solimp range), "
                f"got {self.env.block_impedance}"
            )
        if self.task not in BLOCK_TASKS and self.env.block_impedance != BLOCK_IMPEDANCE:
            raise ValueError(
                f"env.block_impedance applies to the tasks with a movable block "
                f"({', '.join(BLOCK_TASKS)}), not {self.task}; allowed: {BLOCK_IMPEDANCE}"
            )
        if self.env.reward not in ("dense", "sparse"):
            raise ValueError(f"env.reward {self.env.reward!r}; allowed: dense, sparse")
        if not self.env.xy_noise >= 0:
            raise ValueError(f"env.xy_noise must be >= 0, got {self.env.xy_noise}")
        if self.env.episode_length < 0:
            raise ValueError(f"env.episode_length must be >= 0, got {self.env.episode_length}")
        if "/" in self.run_name or self.run_name in (".", ".."):
            raise ValueError(f"run {self.run_name!r}: allowed a plain directory name")
        self.learner_config.validate()
        if self.agent in HIERARCHICAL:
            self._validate_hlps()
        elif self.init_from:
            raise ValueError(
                f"init_from is for the hierarchical agents ({', '.join(HIERARCHICAL)}), "
                f"not {self.agent!r}"
            )

    def _validate_hlps(self) -> None:
        h, n = self.hlps, self.num_envs
        span = h.triplet_window + 1
        if self.capacity_per_env < span:
            raise ValueError(
                f"buffer_size {self.buffer_size} keeps {self.capacity_per_env} steps per env; "
                f"HLPS samples windows of {span} steps (hlps.k + hlps.window); allowed: "
                f"buffer_size >= {span * n}"
            )
        if self.learning_starts < span * n:
            raise ValueError(
                f"learning_starts {self.learning_starts} is shorter than one HLPS triplet "
                f"window ({span} steps x {n} envs); allowed: learning_starts >= {span * n}"
            )
        if h.high_buffer_size < n:
            raise ValueError(
                f"hlps.high_buffer_size {h.high_buffer_size} < num_envs {n}; allowed: >= {n}"
            )

    @property
    def learner_config(self):
        if self.agent in HIERARCHICAL:
            return self.hlps
        return {"sac": self.sac, "td3": self.td3}[self.agent]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        return _from_dict(cls, d)


def _require_finite(config, prefix=""):
    """Every float field of ``config`` (recursively) must be finite."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            _require_finite(value, f"{prefix}{f.name}.")
        elif isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{prefix}{f.name} must be a finite number, got {value}")


def _from_dict(cls, d):
    kwargs = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        value, hint = d[f.name], hints[f.name]
        if dataclasses.is_dataclass(hint):
            value = _from_dict(hint, value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


# Per-task presets, applied after the defaults and before the flags.
PRESETS: dict[str, dict] = {
    # The point mass learns in seconds: small networks, short intervals.
    "point": {
        "num_envs": 4,
        "batch_size": 128,
        "learning_starts": 500,
        "eval_every": 2_000,
        "steps": 4_000,
        "sac": {"hidden": (64, 64)},
        "td3": {"hidden": (64, 64)},
    },
    # The point mass in the U-maze (100-step episodes, 24 steps on the shortest eval path):
    # the cheap learning check of HLPS (`make check-learning`). Segments of k = 10 steps,
    # a GP step every 20, smaller networks, a kernel lengthscale for 2-d positions, and a
    # high level that stays exploratory: its SAC scales the (already −0.1·distance) reward
    # by another 0.1 and learns α. Measured on this CPU (results/learning/): with the plain
    # env reward the high level heads straight for the goal and stays at the U's wall
    # (best eval-goal success 0.30 with the fixed α = 0.2, 0.00 with a learned α, in
    # 250k steps); with the 0.1 and a learned α it finds the detour (0.95).
    "pointmaze": {
        "num_envs": 8,
        "learning_starts": 2_000,
        "eval_every": 10_000,
        "steps": 250_000,
        "sac": {"hidden": (128, 128)},
        "td3": {"hidden": (128, 128)},
        "hlps": {
            "k": 10,
            "gp_every": 20,
            "high_random_steps": 10_000,
            "high_action_range": 5.0,
            "gp_lengthscale": 2.0,
            "low": {"hidden": (128, 128)},
            "high": {"hidden": (128, 128), "learn_alpha": True, "reward_scale": 0.1},
        },
    },
    # FourRooms: 1000-step episodes come from the task itself (envs.tasks). The official
    # code counts warm-ups in episodes (φ/GP updates from episode 11, uniform high-level
    # actions for 300 episodes), so they double here.
    "antfourrooms": {"learning_starts": 10_000, "hlps": {"high_random_steps": 300_000}},
}
# The 500-step Ant tasks keep the HLPS defaults, all from the official code where the paper
# is silent: warm-up 5 000 env steps (φ/GP updates from episode 11), uniform high-level
# actions for 150 000 (300 episodes), batches 128 (both levels) and 100 (encoder), buffers
# 10⁶ low-level transitions and 10⁵ segments, one low-level and one encoder update per env
# step (the paper's Algorithm 1; the official DDPG low level did 0.4).
for _task in ("antmaze", "antmaze_large", "antpush", "antfall"):
    PRESETS.setdefault(_task, {})
# The 7-DOF arms (paper Table 2): sparse reward, 100-step episodes, the HLPS defaults
# otherwise (k = 50 < 100; the same for HESS and LESSON, which share the agent), 5 M steps.
for _task in ARM_TASKS:
    PRESETS[_task] = {"steps": 5_000_000, "env": {"reward": "sparse"}}


# Per-agent presets, applied after the defaults and before the task preset.
AGENT_PRESETS: dict[str, dict] = {
    # The official code's low-level (and SAC) batch is 128; the paper is silent. Every
    # hierarchical method shares it and sets its own subgoal space/objective (METHODS).
    name: {"batch_size": 128, "hlps": dict(overrides)}
    for name, overrides in METHODS.items()
}


def preset(task: str, agent: str) -> TrainConfig:
    """Defaults → agent preset → task preset (→ the ``hlps`` part of the task preset)."""
    config = with_overrides(TrainConfig(task=task, agent=agent), AGENT_PRESETS.get(agent, {}))
    return with_overrides(config, PRESETS.get(task, {}))


def set_overrides(items: list[str]) -> dict:
    """``["hlps.k=5", "num_envs=64"]`` (``--set FIELD=VALUE`` of the experiment scripts) →
    nested overrides for :func:`with_overrides`; values are Python literals, else strings.
    ``ValueError`` for an item without ``=``."""
    import ast

    tree: dict = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        node = tree
        *parents, leaf = name.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return tree


def with_overrides(config, overrides: dict):
    """``dataclasses.replace`` that recurses into nested config dataclasses."""
    changes = {}
    for key, value in overrides.items():
        current = getattr(config, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            value = with_overrides(current, value)
        changes[key] = value
    return dataclasses.replace(config, **changes)


def changed_fields(a, b, prefix="") -> list[str]:
    """Dotted names of the fields where two configs differ."""
    out = []
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x):
            out += changed_fields(x, y, f"{prefix}{f.name}.")
        elif x != y:
            out.append(f"{prefix}{f.name}")
    return out


def read_config(path) -> TrainConfig:
    """A run's saved ``config.json``; ``ValueError`` naming the file if it is unreadable."""
    try:
        with open(path) as f:
            saved = json.load(f)
        env = saved.get("env")
        if saved.get("task") in BLOCK_TASKS and isinstance(env, dict):
            # saved before env.wall_contacts existed: such a run had the tips alone touch the
            # block, so resuming it asks for --env.wall-contacts torso_feet
            env.setdefault("wall_contacts", EARLIER_WALL_CONTACTS)
        return TrainConfig.from_dict(saved)
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as err:
        raise ValueError(
            f"{path} is not a readable run configuration ({err}); allowed: the config.json "
            "a run wrote (restore it, or start a new --run)"
        ) from None


# --- command line ----------------------------------------------------------------------
class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2, nothing written
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _parse_bool(text: str) -> bool:
    low = text.lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _parse_ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(",") if t)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None


def _parse_floats(length: int):
    """A parser of ``length`` comma-separated finite floats (a ``tuple[float, float]`` field)."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(t) for t in text.split(","))
        except ValueError:
            values = ()
        if len(values) != length or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(
                f"expected {length} comma-separated finite numbers, got {text!r}"
            )
        return values

    return parse


def _parse_optional_float(text: str) -> float | None:
    if text.lower() == "none":
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or none, got {text!r}") from None


def _converter(hint):
    if hint is bool:
        return _parse_bool, "BOOL"
    if hint is int:
        return int, "INT"
    if hint is float:
        return float, "FLOAT"
    if hint is str:
        return str, "STR"
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        if args and all(a is float for a in args):  # tuple[float, float]: a fixed length
            return _parse_floats(len(args)), ",".join(["FLOAT"] * len(args))
        return _parse_ints, "INTS"
    if origin in (typing.Union, types.UnionType) and float in typing.get_args(hint):
        return _parse_optional_float, "FLOAT|none"
    raise TypeError(f"no command-line converter for {hint}")


def _add_flags(parser, defaults, prefix=""):
    """One flag per leaf field of the config instance ``defaults``, its help naming the
    value there (a nested learner's default is its enclosing config's, e.g. the HLPS high
    level's fixed α, not the bare ``SACConfig``'s)."""
    cls = type(defaults)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(hint):
            _add_flags(parser, value, f"{prefix}{f.name}.")
            continue
        conv, metavar = _converter(hint)
        flag = "--" + (prefix + f.name).replace("_", "-")
        parser.add_argument(
            flag,
            dest=prefix + f.name,
            type=conv,
            default=None,
            metavar=metavar,
            help=f"default {value!r}",
        )


def make_parser(prog: str = "python -m hlps_jax.train") -> argparse.ArgumentParser:
    # allow_abbrev=False: a misspelt or shortened option is an error, not another option
    parser = _OneLineParser(
        prog=prog,
        description="Train an agent on an MJX task.",
        epilog="The defaults shown are TrainConfig's own. The agent's preset and then the "
        "task's (hlps_jax.config.AGENT_PRESETS, PRESETS: e.g. batch 128 for the hierarchical "
        "agents, 5 M steps for the arms) apply on top, then these flags; --show-config "
        "prints the result.",
        allow_abbrev=False,
    )
    _add_flags(parser, TrainConfig())
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--show-config",
        action="store_true",
        help="print the resolved configuration (defaults, presets, flags) as JSON and exit",
    )
    return parser


def parse_args(argv, task_names) -> tuple[TrainConfig, argparse.Namespace]:
    """Flags → validated :class:`TrainConfig` (defaults → agent preset → task preset →
    flags). A bad value exits with status 2 and one line on stderr."""
    parser = make_parser()
    args = parser.parse_args(argv)
    flat = {
        k: v for k, v in vars(args).items() if v is not None and k not in ("quiet", "show_config")
    }
    nested: dict = {}
    for key, value in flat.items():
        node = nested
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    task = nested.get("task", TrainConfig.task)
    agent = nested.get("agent", TrainConfig.agent)
    # A learner section the agent does not read would be accepted and silently do nothing.
    used = "hlps" if agent in HIERARCHICAL else agent
    for section in ("sac", "td3", "hlps"):
        if section != used and section in nested and agent in AGENTS:
            given = sorted(k for k in flat if k.startswith(section + "."))
            owner = "the hierarchical agents" if section == "hlps" else f"agent {section}"
            parser.error(
                f"{', '.join('--' + k.replace('_', '-') for k in given)}: --{section}.* "
                f"configures {owner}, not agent {agent}; allowed for {agent}: --{used}.*"
            )
    config = preset(task, agent)
    try:
        config = with_overrides(config, nested)
        config.validate(task_names)
    except (ValueError, TypeError) as err:
        parser.error(str(err))
    return config, args
