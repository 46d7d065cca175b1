"""hlps_jax.config: the generated command line (defaults → task preset → flags), derived
schedule properties, dict round-trips, ``changed_fields``, and one-line exit-2 errors for
every invalid value."""

import dataclasses
import json

import numpy as np
import pytest

from hlps_jax.config import PRESETS, TrainConfig, changed_fields, parse_args, with_overrides
from hlps_jax.sac import SACConfig
from hlps_jax.td3 import TD3Config

TASKS = ("antmaze", "antpush", "point", "pusher7dof")


def parse(flags=""):
    """The config for a command line given as one string."""
    return parse_args(flags.split(), TASKS)[0]


def test_no_flags_gives_defaults():
    config, args = parse_args([], TASKS)
    assert config == TrainConfig()
    assert config.sac == SACConfig() and config.td3 == TD3Config()
    assert args.quiet is False


def test_flags_set_nested_fields():
    config = parse(
        "--num-envs 64 --sac.actor-lr 3e-4 --sac.hidden 128,128 --env.xy-noise 0 "
        "--sac.target-entropy none --env.random-start false"
    )
    assert config.num_envs == 64
    assert config.sac.actor_lr == 3e-4
    assert config.sac.hidden == (128, 128)
    assert config.env.xy_noise == 0.0
    assert config.sac.target_entropy is None
    assert config.env.random_start is False
    # Everything else keeps its default.
    assert changed_fields(TrainConfig(), config) == [
        "num_envs",
        "env.xy_noise",
        "env.random_start",
        "sac.hidden",
        "sac.actor_lr",
    ]


@pytest.mark.parametrize(
    "text, want",
    [("true", True), ("YES", True), ("1", True), ("off", False), ("0", False), ("False", False)],
)
def test_bool_flag_spellings(text, want):
    assert parse(f"--env.image {text}").env.image is want


def test_optional_float_and_int_list_flags():
    assert parse("--sac.target-entropy -3.5").sac.target_entropy == -3.5
    config = parse("--td3.hidden 16 --agent td3")
    assert config.td3.hidden == (16,) and isinstance(config.td3.hidden, tuple)
    assert config.agent == "td3"
    # a pair of floats (it was parsed as integers, so its default's form was refused)
    config = parse("--agent hess --hlps.hess-stability 0.001,0.1")
    assert config.hlps.hess_stability == (0.001, 0.1)


def test_point_preset_applied_before_flags():
    preset = PRESETS["point"]
    config = parse("--task point")
    assert config.task == "point"
    for key in ("num_envs", "batch_size", "learning_starts", "eval_every", "steps"):
        assert getattr(config, key) == preset[key]
    assert config.sac.hidden == preset["sac"]["hidden"] == (64, 64)
    assert config.td3.hidden == preset["td3"]["hidden"]
    # The preset only replaces its own fields of the nested configs.
    assert config.sac.actor_lr == SACConfig().actor_lr


def test_flag_overrides_preset():
    config = parse("--task point --num-envs 8 --sac.hidden 32 --sac.actor-lr 1e-3")
    assert config.num_envs == 8
    assert config.sac.hidden == (32,)
    assert config.sac.actor_lr == 1e-3
    assert config.batch_size == PRESETS["point"]["batch_size"]  # untouched preset field
    assert config.td3.hidden == PRESETS["point"]["td3"]["hidden"]


def test_preset_not_applied_to_other_tasks():
    assert parse("--task antpush") == dataclasses.replace(TrainConfig(), task="antpush")


@pytest.mark.parametrize(
    "utd, num_envs, want", [(1.0, 16, 16), (0.25, 16, 4), (0.01, 16, 1), (0.3, 5, 2), (2.0, 3, 6)]
)
def test_updates_per_step(utd, num_envs, want):
    assert TrainConfig(utd=utd, num_envs=num_envs).updates_per_step == want


@pytest.mark.parametrize("steps, num_envs, want", [(10, 4, 3), (8, 4, 2), (1, 16, 1), (17, 16, 2)])
def test_train_steps_rounds_up(steps, num_envs, want):
    assert TrainConfig(steps=steps, num_envs=num_envs).train_steps == want


@pytest.mark.parametrize(
    "eval_every, num_envs, want", [(2000, 16, 125), (25_000, 16, 1562), (5, 16, 1), (10, 4, 2)]
)
def test_interval_steps(eval_every, num_envs, want):
    assert TrainConfig(eval_every=eval_every, num_envs=num_envs).interval_steps == want


@pytest.mark.parametrize("buffer, num_envs, want", [(1_000_000, 16, 62_500), (100, 3, 33)])
def test_capacity_per_env(buffer, num_envs, want):
    assert TrainConfig(buffer_size=buffer, num_envs=num_envs).capacity_per_env == want


def test_run_name_defaults_to_task_and_agent():
    assert TrainConfig(task="point", agent="td3").run_name == "point_td3"
    assert TrainConfig(run="mine").run_name == "mine"


def test_dict_round_trip_preserves_tuples_and_none():
    config = with_overrides(
        TrainConfig(),
        {
            "task": "point",
            "sac": {"hidden": (7, 9), "target_entropy": None},
            "td3": {"hidden": (5,)},
            "env": {"random_start": False},
        },
    )
    assert TrainConfig.from_dict(config.to_dict()) == config
    through_json = TrainConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert through_json == config
    assert type(through_json.sac.hidden) is tuple and through_json.sac.hidden == (7, 9)
    assert type(through_json.td3.hidden) is tuple
    assert through_json.sac.target_entropy is None


def test_from_dict_missing_keys_keep_defaults():
    assert TrainConfig.from_dict({"seeds": 3, "sac": {"gamma": 0.9}}) == with_overrides(
        TrainConfig(), {"seeds": 3, "sac": {"gamma": 0.9}}
    )


def test_changed_fields_lists_dotted_names_in_field_order():
    base = TrainConfig()
    other = with_overrides(
        base, {"seeds": 2, "td3": {"tau": 0.1}, "env": {"xy_noise": 0.0}, "sac": {"hidden": (1,)}}
    )
    assert changed_fields(base, other) == ["seeds", "env.xy_noise", "sac.hidden", "td3.tau"]
    assert changed_fields(other, base) == ["seeds", "env.xy_noise", "sac.hidden", "td3.tau"]
    assert changed_fields(base, TrainConfig()) == []


@pytest.mark.parametrize(
    "argv, allowed",
    [
        ("--task nope", "allowed: antmaze, antpush, point"),
        (
            "--agent ppo",
            "allowed: hlps, hlps_a, hlps_b, lesson, hess, oracle, hiro, hrac, sac, td3",
        ),
        ("--steps 0", ">= 1"),
        ("--steps=-5", ">= 1"),
        ("--seeds 0", ">= 1"),
        ("--seeds=-1", ">= 1"),
        ("--num-envs 1 --buffer-size 300 --batch-size 512", "allowed: batch_size <= buffer_size"),
        ("--num-envs 16 --buffer-size 20 --batch-size 8", "allowed: buffer_size >= 2 * num_envs"),
        ("--env.xy-noise=-0.5", ">= 0"),
        ("--task point --env.image true", "allowed: false"),
        ("--env.dof-padding on", "env.dof_padding 'on'; allowed: auto, always, none"),
        ("--task point --env.dof-padding always", "applies to the Ant tasks, not point"),
        ("--task antmaze --env.block-impedance 0.9", "movable block (antpush, antfall)"),
        ("--env.wall-contacts legs", "env.wall_contacts 'legs'; allowed: torso, torso_feet"),
        ("--task point --env.wall-contacts all", "applies to the Ant tasks, not point"),
        ("--task antpush --env.block-impedance 1", "must be in [0.0001, 0.9999]"),
        ("--env.object-density 50", "only pusher7dof has an object"),
        ("--task pusher7dof --env.object-density=-1", "only pusher7dof has an object"),
        ("--env.random-start maybe", "expected true or false"),
        ("--sac.hidden 64,x", "expected comma-separated integers"),
        ("--utd 0", "> 0"),
        ("--time-limit=-60", "time_limit must be >= 0 seconds (0: none)"),
        ("--env.reward shaped", "allowed: dense, sparse"),
        ("--sac.gamma 1.0", "[0, 1)"),
        ("--sac.hidden 0,64", "positive layer widths"),
        ("--sac.actor-against old", "one of ('updated', 'current')"),
        ("--agent td3 --td3.policy-delay 0", ">= 1"),
        ("--run a/b", "allowed a plain directory name"),
        ("--num-envs many", "invalid int value"),
        ("--hlps.hess-stability 0.1", "expected 2 comma-separated finite numbers, got '0.1'"),
        ("--hlps.hess-stability nan,1", "expected 2 comma-separated finite numbers"),
        ("--agent hess --hlps.hess-explore-start=-5", "hlps.hess_explore_start must be >= 0"),
        ("--sac.target-entropy abc", "expected a number or none, got 'abc'"),
        ("--step 10", "unrecognized arguments: --step 10"),  # no prefix matching of --steps
        ("--steps 100000000000", "overflows the int32 env-step counter"),
    ],
)
def test_invalid_values_exit_2_with_one_line(argv, allowed, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(argv.split(), TASKS)
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and err.endswith("\n"), err
    assert "error" in lines[0] and allowed in lines[0], lines[0]


@pytest.mark.parametrize(
    "flag", ["--utd", "--sac.actor-lr", "--sac.init-alpha", "--env.xy-noise", "--td3.critic-lr"]
)
def test_infinite_values_are_rejected(flag, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(f"--agent td3 {flag} inf".split() if "td3" in flag else [flag, "inf"], TASKS)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and len(err.strip().splitlines()) == 1 and "finite" in err


def test_batch_size_equal_to_buffer_is_allowed():
    config = parse("--num-envs 2 --buffer-size 64 --batch-size 64")
    assert config.capacity_per_env == 32


def test_buffer_of_exactly_two_steps_per_env_is_allowed():
    assert parse("--num-envs 16 --buffer-size 32 --batch-size 8").capacity_per_env == 2


def test_arm_tasks_take_only_their_own_env_options():
    from hlps_jax.config import preset, with_overrides

    cfg = preset("reacher7dof", "hlps")
    assert cfg.env.reward == "sparse" and cfg.steps == 5_000_000
    assert cfg.env.options("reacher7dof") == {"reward": "sparse"}
    for bad in ({"image": True}, {"xy_noise": 0.0}, {"dof_padding": "none"}):
        with pytest.raises(ValueError, match="reacher7dof"):
            with_overrides(cfg, {"env": bad}).validate()
    # The pusher's cylinder density reaches the env (0 keeps PETS' value).
    pusher = parse("--task pusher7dof --env.object-density 50")
    assert pusher.env.options("pusher7dof") == {"reward": "sparse", "object_density": 50.0}
    assert "object_density" not in preset("pusher7dof", "hlps").env.options("pusher7dof")
    import envs

    env = envs.make("pusher7dof", **pusher.env.options("pusher7dof"))
    cyl = env.mj_model.body("object").id
    pets = envs.make("pusher7dof").mj_model.body_mass[cyl]
    np.testing.assert_allclose(env.mj_model.body_mass[cyl] / pets, 50.0 / 1e-5, rtol=1e-6)


def test_env_dof_padding_reaches_the_ant_tasks():
    """``--env.dof-padding`` (envs.ant.Physics.dof_padding) is passed to the Ant tasks only
    when it is not the default, and config's allowed values are the env's."""
    import envs
    from envs import ant
    from hlps_jax import config

    assert config.DOF_PADDINGS == ant.DOF_PADDINGS
    assert "dof_padding" not in parse("--task antpush").env.options("antpush")
    cfg = parse("--task antpush --env.dof-padding always")
    assert cfg.env.options("antpush")["dof_padding"] == "always"
    assert envs.make("antpush", **cfg.env.options("antpush")).mj_model.nv == 17


def test_env_contact_options_reach_the_ant_tasks_and_old_runs_keep_theirs(tmp_path):
    """``--env.wall-contacts`` and ``--env.block-impedance`` (envs.ant.Physics) reach the env
    only off their defaults, which are the env's (other tasks refuse them: the exit-2 cases
    below); a Push config saved before ``env.wall_contacts`` existed reads back with the
    "torso_feet" it ran with, so a resume at the new default is refused (check_resumable)
    instead of changing its physics; a U-maze config, whose physics the option leaves alone,
    reads back at the default."""
    import envs
    from envs import ant
    from hlps_jax import config

    assert config.WALL_CONTACTS == ant.WALL_CONTACTS
    assert config.WALL_CONTACTS_DEFAULT == ant.Physics().wall_contacts
    assert config.BLOCK_IMPEDANCE == ant.Physics().block_impedance
    opts = parse("--task antpush").env.options("antpush")
    assert "block_impedance" not in opts and "wall_contacts" not in opts
    old = parse("--task antpush --env.wall-contacts torso_feet --env.block-impedance 0.9995")
    assert old.env.options("antpush")["wall_contacts"] == "torso_feet"
    assert old.env.options("antpush")["block_impedance"] == 0.9995
    m = envs.make("antpush", **old.env.options("antpush")).mj_model
    np.testing.assert_allclose(m.geom("block0_geom").solimp[:2], 0.9995)
    assert m.geom("block0_geom").priority == 1 and m.geom("tip_1_geom").contype & 4
    for task, expected in (("antpush", "torso_feet"), ("antmaze", "block_legs")):
        saved = dataclasses.asdict(parse(f"--task {task}"))
        del saved["env"]["wall_contacts"]
        path = tmp_path / f"{task}.json"
        path.write_text(json.dumps(saved))
        assert config.read_config(path).env.wall_contacts == expected
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a readable run configuration"):
        config.read_config(path)


@pytest.mark.parametrize(
    "argv, msg",
    [
        ("--agent hlps --sac.init-alpha 0.5 --sac.learn-alpha false",
         "--sac.init-alpha, --sac.learn-alpha: --sac.* configures agent sac, not agent hlps; "
         "allowed for hlps: --hlps.*"),
        ("--agent td3 --hlps.k 5", "--hlps.* configures the hierarchical agents, not agent td3"),
        ("--td3.hidden 16", "--td3.* configures agent td3, not agent sac; allowed for sac"),
    ],
)  # fmt: skip
def test_flags_of_a_learner_the_agent_does_not_use_are_refused(argv, msg, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(argv.split(), TASKS)
    assert exc.value.code == 2 and msg in capsys.readouterr().err


def test_help_names_a_nested_learners_own_default_and_show_config_resolves_presets(capsys):
    """--help gives each learner's default as its enclosing config sets it (the HLPS high
    level's α is fixed at 0.2, its low level's reward scale is 0.1); --show-config prints
    the configuration after the presets and flags, as JSON alone on stdout."""
    from hlps_jax import train
    from hlps_jax.config import make_parser

    help_text = " ".join(make_parser().format_help().split())
    assert "--hlps.high.learn-alpha BOOL default False" in help_text
    assert "--hlps.high.init-alpha FLOAT default 0.2" in help_text
    assert "--hlps.low.reward-scale FLOAT default 0.1" in help_text
    assert "--show-config prints the result" in help_text
    assert (
        train.main(["--agent", "hlps", "--task", "antpush", "--hlps.k", "7", "--show-config"]) == 0
    )
    shown = json.loads(capsys.readouterr().out)
    assert shown["batch_size"] == 128  # the hierarchical agents' preset, not TrainConfig's 256
    assert shown["hlps"]["k"] == 7 and shown["hlps"]["high"]["learn_alpha"] is False
