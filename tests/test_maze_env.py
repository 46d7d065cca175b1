"""envs.maze_env: MJX vs MuJoCo's C engine, walls, platforms, blocks, goals, view, rewards."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import RK4_TOY, ROLLOUT_ENVS
from mujoco import mjx

import envs
from envs import maze as maze_lib

MAZES = ["antmaze", "antmaze_large", "antpush", "antfall", "antfourrooms"]


def with_data(state, data):
    """The batched ``state`` [N] with every env's ``pipeline_state`` set to the unbatched
    ``data`` (an ``mjx.Data``)."""
    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (ROLLOUT_ENVS, *x.shape)), data)
    return state.replace(pipeline_state=batched)


def start_state(r, seed=0):
    return r.reset(jax.random.split(jax.random.PRNGKey(seed), ROLLOUT_ENVS))


def settled_c_state(env, xy, seed=0, steps=30):
    """A MuJoCo (C) state after ``steps`` random control steps from the rllab reset at ``xy``."""
    m = env.mj_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    d.qpos[:] = m.qpos0
    d.qpos[:15] += rng.uniform(-0.1, 0.1, 15)
    d.qpos[:2] = xy
    d.qvel[:14] = 0.1 * rng.normal(size=14)
    for _ in range(steps):
        d.ctrl[:] = rng.uniform(-16, 16, 8)
        for _ in range(env.physics.frame_skip):
            mujoco.mj_step(m, d)
    return d, rng


# Near the U's inner wall; against the Push block; on the Fall platform next to its block.
C_CASES = {"antmaze": (0.5, 1.3), "antpush": (-1.0, 2.9), "antfall": (0.0, 0.0)}
# Torso tolerance: 1 cm, except standing on Fall's platform boxes, where MJX's sphere-box
# contact lets the ant sit ≈ 2 cm lower than the C engine within one control step.
TORSO_ATOL = {"antmaze": 1e-2, "antpush": 1e-2, "antfall": 3e-2}


@pytest.mark.parametrize("name", list(C_CASES))
def test_one_control_step_agrees_with_the_c_engine(rollout, name):
    r = rollout(name)  # its env has no torso noise: ROLLOUT_NOISE
    env = r.env
    d, rng = settled_c_state(env, C_CASES[name])
    action = rng.uniform(-1, 1, 8)
    out = r.step(
        with_data(start_state(r), mjx.put_data(env.mj_model, d)), np.tile(action, (ROLLOUT_ENVS, 1))
    )
    d.ctrl[:] = 16 * action
    for _ in range(env.physics.frame_skip):
        mujoco.mj_step(env.mj_model, d)
    qpos, qvel = np.asarray(out.pipeline_state.qpos[0]), np.asarray(out.pipeline_state.qvel[0])
    # Stated tolerance (float32 MJX vs float64 C over 10 RK4 frames in contact with walls,
    # blocks and platforms): torso position within 1 cm, every joint/slide within 0.05,
    # velocities within 30 % of their largest magnitude. MJX resolves box contacts with other
    # contact points than the C engine (the gap is the same in float64 and at 50 solver
    # iterations), so velocities after contact impulses differ most; see BENCHMARKS.md.
    np.testing.assert_allclose(qpos[:3], d.qpos[:3], atol=TORSO_ATOL[name])
    np.testing.assert_allclose(qpos, d.qpos, atol=5e-2)
    np.testing.assert_allclose(qvel, d.qvel, atol=0.3 * np.abs(d.qvel).max())
    assert np.abs(qpos - d.qpos).max() > 0  # a real comparison, not the same numbers
    assert not out.done.any()  # one step of a fresh episode: no auto-reset replaced it
    assert r.programs() == 1  # the rollouts' program, not a second compile


@pytest.mark.parametrize("name", ["antfall"])  # groups it with the task's other tests
def test_fall_block_drops_into_the_chasm_when_pushed(rollout, name):
    r = rollout(name)
    m = r.env.mj_model
    iy, iz = (m.jnt_qposadr[m.joint(f"block0_{a}").id] for a in "yz")
    body = m.body("block0").id
    eval_start = r.env.reset_eval(jax.random.PRNGKey(0)).pipeline_state
    state = with_data(start_state(r), eval_start)
    zero = np.zeros((ROLLOUT_ENVS, 8))
    push = state.pipeline_state.xfrc_applied.at[:, body, 1].set(0.2)  # 0.2 N along +y
    state = state.replace(pipeline_state=state.pipeline_state.replace(xfrc_applied=push))
    for _ in range(10):  # scripted push, as the ant would with its torso
        state = r.step(state, zero)
    free = jnp.zeros_like(push)
    state = state.replace(pipeline_state=state.pipeline_state.replace(xfrc_applied=free))
    for _ in range(10):  # let it fall
        state = r.step(state, zero)
    qpos = np.asarray(state.pipeline_state.qpos)
    np.testing.assert_allclose(qpos[:, iy], 4.0, atol=0.05)  # over the chasm (slide limit)
    np.testing.assert_allclose(qpos[:, iz], -2.0, atol=0.05)  # dropped by 2: a bridge
    # Without the push the block rests on the platform.
    rest = with_data(start_state(r), eval_start)
    for _ in range(5):
        rest = r.step(rest, zero)
    assert np.abs(np.asarray(rest.pipeline_state.qpos[:, iz])).max() < 0.02
    assert r.programs() == 1


@pytest.mark.parametrize("name", MAZES)
def test_walls_hold_platforms_carry_and_nothing_is_nan(rollout, name):
    r = rollout(name)
    _, rec = r.trajectory()
    mz = r.env.maze
    xy, z = rec["xyz"][..., :2], rec["xyz"][..., 2]
    i_r, j_r = mz.robot_cell
    i = np.rint(xy[..., 1] / mz.scaling).astype(int) + i_r
    j = np.rint(xy[..., 0] / mz.scaling).astype(int) + j_r
    inside = (i >= 0) & (i < mz.shape[0]) & (j >= 0) & (j < mz.shape[1])
    assert inside.all(), "the torso left the maze"
    assert not mz.walls[i, j].any(), "the torso centre entered a wall cell"
    assert rec["finite"].all()
    assert z.min() > 0.1  # never through the floor
    if mz.elevated:  # over a platform cell, the torso stays above the platform top (z = 2)
        on_platform = ~mz.chasms[i, j]
        assert z[on_platform].min() > mz.height_offset
    moved = np.abs(np.diff(xy, axis=0)).max()
    assert moved > 0.05  # the ant really moves (noise and random torques)


@pytest.mark.parametrize("name", ["antmaze"])
def test_same_rng_same_trajectory(rollout, name):
    r = rollout(name)
    state0 = start_state(r)
    # The cached trajectory's first run was from the same state and key: a rerun repeats it.
    _, a = r.run(state0, jax.random.PRNGKey(100))
    np.testing.assert_array_equal(a["xyz"], r.trajectory()[1]["xyz"][: a["xyz"].shape[0]])
    _, c = r.run(state0, jax.random.PRNGKey(101))
    assert not np.array_equal(a["xyz"], c["xyz"])
    assert r.programs() == 1


@pytest.mark.parametrize("name", MAZES)
def test_goals_and_starts_never_in_a_wall_or_chasm(name):
    env = envs.make(name)
    mz = env.maze
    keys = jax.random.split(jax.random.PRNGKey(1), 10_000)
    goals = np.asarray(jax.jit(jax.vmap(env.sample_goal))(keys))
    starts = np.asarray(jax.jit(jax.vmap(env.sample_start))(keys))
    low, high = mz.goal_box
    for pts, allow_blocks in ((goals[:, :2], True), (starts, False)):
        assert (pts >= low - 1e-5).all() and (pts <= high + 1e-5).all()
        i = np.floor((pts[:, 1] + mz.scaling / 2) / mz.scaling).astype(int) + mz.robot_cell[0]
        j = np.floor((pts[:, 0] + mz.scaling / 2) / mz.scaling).astype(int) + mz.robot_cell[1]
        assert not mz.walls[i, j].any() and not mz.chasms[i, j].any()
        cells = {tuple(c) for c in mz.sample_cells(allow_blocks)}
        assert {(a, b) for a, b in zip(i, j, strict=True)} == cells  # every allowed cell is used
        if not allow_blocks:
            for b in mz.blocks:
                assert not ((i == b.cell[0]) & (j == b.cell[1])).any()
    if name == "antfall":
        np.testing.assert_allclose(goals[:, 2], 2.5)


EVAL_GOALS = {
    "antmaze": (0, 8),
    "antmaze_large": (0, 16),
    "antpush": (0, 8),
    "antfall": (0, 12, 2.5),
    "antfourrooms": (14, 14),
}


@pytest.mark.parametrize("name", MAZES)
def test_eval_goals_starts_and_episode_lengths(name):
    env = envs.make(name)
    np.testing.assert_allclose(env.eval_goal, EVAL_GOALS[name])
    state = env.reset_eval(jax.random.PRNGKey(3))
    np.testing.assert_allclose(state.info["goal"], EVAL_GOALS[name])
    assert np.abs(np.asarray(state.pipeline_state.qpos[:2])).max() <= 0.1
    assert env.episode_length == (1000 if name == "antfourrooms" else 500)
    assert env.dt == pytest.approx(0.2)
    assert state.obs.shape == (29 + len(EVAL_GOALS[name]),)
    np.testing.assert_allclose(state.obs[-len(EVAL_GOALS[name]) :], EVAL_GOALS[name])


def view_reference(walls_xy, chasm_xy, block_xy, torso_xy, s):
    """The rllab/HIRO splatting (row, col, fractions), written independently, with floor
    for the integer part where the official code's ``int()`` truncates toward zero (its
    fold-in of objects just outside the view, a bug not copied: see ``top_down_view``)."""
    view = np.zeros((5, 5, 3))
    for ch, objects in enumerate((walls_xy, chasm_xy, block_xy)):
        for ox, oy in objects:
            row = 2 + (oy - torso_xy[1] + s / 2) / s
            col = 2 + (ox - torso_xy[0] + s / 2) / s
            r, rf = int(np.floor(row)), row - np.floor(row)
            c, cf = int(np.floor(col)), col - np.floor(col)
            wr = {
                r: min(1, rf + 0.5) - max(0, rf - 0.5),
                r - 1: max(0, 0.5 - rf),
                r + 1: max(0, rf - 0.5),
            }
            wc = {
                c: min(1, cf + 0.5) - max(0, cf - 0.5),
                c - 1: max(0, 0.5 - cf),
                c + 1: max(0, cf - 0.5),
            }
            for rr, a in wr.items():
                for cc, b in wc.items():
                    if 0 <= rr < 5 and 0 <= cc < 5:
                        view[rr, cc, ch] += a * b
    return view


def test_top_down_view_matches_the_published_example_and_a_reference():
    env = envs.make("antmaze_large", image=True)  # HIRO's U-maze at scaling 8
    qpos = env._qpos0
    view = np.asarray(env.top_down_view(qpos))
    expected = [[0, 0, 0, 0, 0], [0, 1, 1, 1, 1], [0, 1, 0, 0, 0], [0, 1, 1, 1, 0], [0, 1, 0, 0, 0]]
    np.testing.assert_allclose(view[..., 0], expected, atol=1e-6)
    assert np.abs(view[..., 1:]).max() == 0
    # A hand-made layout with a chasm and a block, at fractional offsets.
    grid = [[1, 1, 1, 1], [1, "r", 0, 1], [1, -1, "XY", 1], [1, 1, 1, 1]]
    custom = envs.AntMazeEnv(
        envs.tasks.TaskSpec("custom", grid, 3.0, (3.0, 0.0)), image=True, xy_noise=0.0
    )
    mz = custom.maze
    walls = [mz.cell_center(i, j) for i, j in np.argwhere(mz.walls)]
    chasm = [mz.cell_center(i, j) for i, j in np.argwhere(mz.chasms)]
    for torso, block_shift in (
        ((0.0, 0.0), (0.0, 0.0)),
        ((0.7, -1.1), (0.4, 0.9)),
        ((2.2, 1.6), (-1.3, 0.0)),
    ):
        qpos = custom._qpos0.at[:2].set(jnp.asarray(torso))
        qpos = qpos.at[np.asarray(custom._block_xy_dofs[0])].set(jnp.asarray(block_shift))
        block = [mz.cell_center(2, 2) + np.asarray(block_shift)]
        want = view_reference(walls, chasm, block, torso, 3.0)
        np.testing.assert_allclose(custom.top_down_view(qpos), want, atol=1e-5)
    obs = custom._obs(qpos, jnp.zeros(custom.mj_model.nv), jnp.asarray([3.0, 0.0]))
    assert obs.shape == (29 + 75 + 2,) == (custom.observation_size,)
    assert float(jnp.abs(obs[:2]).max()) == 0.0  # x, y zeroed
    np.testing.assert_allclose(obs[29:104], np.asarray(custom.top_down_view(qpos)).reshape(-1))


def test_noise_is_reverted_when_it_would_enter_a_wall():
    env = envs.make("antmaze", xy_noise=3.0)  # huge noise: many draws land in walls
    qpos = env._qpos0.at[:2].set(jnp.array([0.0, 1.5]))  # 0.5 below the inner wall (y = 2)
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    out = np.asarray(jax.vmap(env.add_xy_noise, in_axes=(None, 0))(qpos, keys))
    in_wall = np.asarray(env.in_wall(jnp.asarray(out[:, :2])))
    assert not in_wall.any()
    reverted = np.all(out[:, :2] == np.array([0.0, 1.5]), axis=-1)
    assert 0.2 < reverted.mean() < 0.9  # many draws were reverted, many were kept
    np.testing.assert_array_equal(
        out[:, 2:], np.broadcast_to(np.asarray(qpos[2:]), out[:, 2:].shape)
    )
    assert bool(env.in_wall(jnp.array([2.0, 4.0]))) and not bool(env.in_wall(jnp.array([8.0, 4.0])))


def test_dense_and_sparse_rewards_and_success_radius():
    dense, sparse = envs.make("antmaze"), envs.make("antmaze", reward="sparse")
    d = jnp.array([0.0, 1.49, 1.51, 7.0])
    np.testing.assert_allclose(dense.reward_fn(d), -0.1 * d)
    np.testing.assert_allclose(sparse.reward_fn(d), [1, 1, 0, 0])
    state = sparse.reset_to(jax.random.PRNGKey(0), jnp.zeros(2), jnp.array([1.0, 0.5]))
    assert float(state.metrics["success"]) == 1.0
    assert float(state.metrics["distance"]) < 1.5


def test_fall_success_uses_height():
    env = envs.make("antfall")
    # Standing right below the goal in x, y but on the chasm floor (z ≈ 0.6): no success.
    state = env.reset_to(jax.random.PRNGKey(0), jnp.array([0.0, 12.0]), jnp.array([0.0, 12.0, 2.5]))
    assert float(state.metrics["success"]) == 1.0  # on the platform (z 2.75): within 1.5
    low = state.pipeline_state.qpos.at[2].set(0.6)
    assert float(env._distance(low, state.info["goal"])) > 1.5


def test_maze_grid_api_errors():
    with pytest.raises(ValueError, match="reward 'shaped'"):
        envs.make("antmaze", reward="shaped")
    with pytest.raises(ValueError, match="xy_noise must be a number >= 0"):
        envs.make("antmaze", xy_noise=-1.0)
    with pytest.raises(ValueError, match="episode_length must be an integer >= 1"):
        envs.make("antmaze", episode_length=0)
    with pytest.raises(ValueError, match="image must be True or False, got 'yes'"):
        envs.make("antmaze", image="yes")  # not coerced to True
    assert maze_lib.Maze.create(maze_lib.FALL, 4).elevated


def _dot_precisions(env, global_precision: str) -> set[str]:
    """The precisions of every ``dot_general`` in one lowered control step of ``env``, traced
    under the program-wide default ``global_precision``."""
    import re

    state = env.reset(jax.random.PRNGKey(0))
    with jax.default_matmul_precision(global_precision):
        text = jax.jit(env.step).lower(state, jnp.zeros(env.action_size)).as_text()
    dots = re.findall(r"stablehlo\.dot_general[^\n]*precision = \[(\w+), \w+\]", text)
    assert len(dots) > 50  # the RK4 frames' contact and constraint algebra
    return set(dots)


def test_physics_matmuls_keep_their_precision_whatever_the_global_default():
    """The Ant's physics runs at ``Physics.matmul_precision`` ("highest": exact float32 on
    accelerators, where XLA's default is TF32) even in a program whose default is lower, so
    the networks around it may run fast while the simulation stays faithful."""
    env = envs.make("antmaze")
    assert env.physics.matmul_precision == "highest"
    assert _dot_precisions(env, "default") == {"HIGHEST"}
    assert _dot_precisions(envs.make("antmaze", matmul_precision="default"), "highest") == {
        "DEFAULT"
    }
    with pytest.raises(ValueError, match=r"matmul_precision 'tf32': allowed \('default'"):
        envs.make("antmaze", matmul_precision="tf32")
    with pytest.raises(ValueError, match=r"matmul_precision 'x': allowed"):
        envs.make("reacher7dof", matmul_precision="x")


def test_rk4_unroll_changes_the_program_not_the_values():
    """envs.base.rk4_unroll: MJX's RK4 traced with its stage loop rolled (1, the default)
    gives bit-identical states to MJX's own unroll of 3 over 20 steps (a box landing on the
    floor, a swinging pendulum), compiles to a smaller program, and leaves MJX's module as
    it was; bad values name the allowed ones. The fused Cholesky (``linalg="fused"``)
    follows the same trajectory to float32 rounding."""
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import forward as mjx_forward

    from envs import base

    mj_model = mujoco.MjModel.from_xml_string(RK4_TOY)
    model = mjx.put_model(mj_model)
    data = mjx.make_data(model).replace(qvel=jnp.arange(7.0) * 0.1)
    runs, sizes = {}, {}
    for unroll, la in ((1, "library"), (3, "library"), (1, "fused")):
        f = jax.jit(lambda d, u=unroll, la=la: base.physics_frames(model, d, 20, "highest", u, la))
        compiled = f.lower(data).compile()
        sizes[unroll, la] = len(compiled.as_text())
        runs[unroll, la] = compiled(data)
    rolled, unrolled = runs[1, "library"], runs[3, "library"]
    for a, b in zip(jax.tree.leaves(rolled), jax.tree.leaves(unrolled), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # linalg="fused" (envs.linalg's Cholesky in MJX's mass matrix and Newton solver): the
    # same trajectory up to float32 rounding
    for key in ("qpos", "qvel", "qacc"):
        fused = getattr(runs[1, "fused"], key)
        np.testing.assert_allclose(fused, getattr(rolled, key), rtol=1e-5, atol=1e-5)
    assert float(rolled.qpos[2]) < 0.2  # the box fell and rests near z = 0.1
    assert sizes[1, "library"] < 0.75 * sizes[3, "library"]
    assert mjx_forward.jax is jax
    with pytest.raises(ValueError, match=r"rk4_unroll 4: allowed \(1, 2, 3\)"):
        envs.make("antmaze", rk4_unroll=4)


# A tilted box on the floor: its Newton solves end after 1, 2, 3 or 4 (opt.iterations)
# iterations (11, 44, 21 and 14 of the 90 below under MJX's while_loop)
BOX_ON_FLOOR = """
<mujoco><option timestep="0.01" iterations="4"/><worldbody><geom type="plane" size="5 5 .1"/>
  <body pos="0 0 .12" euler="5 8 0"><freejoint/><geom type="box" size=".1 .1 .1"/></body>
</worldbody></mujoco>
"""


def test_solver_loop_scan_gives_mjx_while_loop_values_with_no_while_loop():
    """envs.base.solver_loop: MJX's Newton iterations traced as a scan of opt.iterations
    steps give the states of MJX's while_loop, bit for bit, under vmap (three boxes on the
    floor with different spins, whose solves end after 1 to 4 iterations);
    the scan's program has no ``while`` left (XLA knows every trip count), MJX's has;
    "auto" is the scan on GPU backends only; bad values name the allowed ones."""
    from mujoco.mjx._src import solver as mjx_solver

    from envs import base

    model = mjx.put_model(mujoco.MjModel.from_xml_string(BOX_ON_FLOOR))  # Euler: one solve
    one = mjx.make_data(model)
    spins = [[0, 0, 0, 0, 0, 0], [1, 0, -1, 3, -1, 2], [0, 0.5, 0, 0.5, 4, 0]]
    many = jax.vmap(lambda w: one.replace(qvel=w))(jnp.array(spins, jnp.float32))
    runs, programs = {}, {}
    for loop in ("while", "scan"):
        frames = jax.vmap(
            lambda d, lp=loop: base.physics_frames(model, d, 30, "highest", 1, "library", lp)
        )
        programs[loop] = str(jax.jit(frames).trace(many).jaxpr)
        runs[loop] = jax.jit(frames)(many)
    for a, b in zip(jax.tree.leaves(runs["while"]), jax.tree.leaves(runs["scan"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.asarray(runs["scan"].qpos[:, 2]) < 0.2)  # the boxes stay on the floor
    assert "while[" in programs["while"] and "while[" not in programs["scan"]
    assert mjx_solver.jax is jax  # MJX's module as it was
    # The stand-in itself: it stops applying the body once the condition fails (MJX's
    # converged solves happen to be fixed points of one more iteration, so the states above
    # alone would not show it), alone and per env under vmap.
    count_to = lambda limit: base._while_loop(lambda v: v < limit, lambda v: v + 1, 0)  # noqa: E731
    with base.solver_loop("scan", 5):
        assert int(count_to(3)) == 3 and int(count_to(9)) == 5  # the bound caps it
        np.testing.assert_array_equal(jax.vmap(count_to)(jnp.array([0, 2, 7])), [0, 2, 5])
    assert int(count_to(9)) == 9  # outside the context: MJX's own while_loop
    assert base.resolve_solver_loop("auto", "cuda") == "scan"
    assert base.resolve_solver_loop("auto", "cpu") == "while"
    assert base.resolve_solver_loop("while", "cuda") == "while"
    with pytest.raises(ValueError, match=r"solver_loop 'fori': allowed \('auto', 'while'"):
        envs.make("antmaze", solver_loop="fori")


EULER_TOY = """
<mujoco><option timestep="0.01"/><worldbody>
  <body pos="0 0 1"><joint type="hinge" axis="0 1 0"/>
    <geom type="capsule" fromto="0 0 0 .5 0 0" size=".05" contype="0" conaffinity="0"/></body>
  <body pos="2 0 1"><freejoint/><geom type="sphere" size=".1" contype="0" conaffinity="0"/></body>
</worldbody></mujoco>
"""


def test_physics_is_traced_once_per_model_and_batch_size(monkeypatch, request):
    """envs.base.physics_frames is a nested, inlined jit: a second program stepping an equal
    model (built again) at the same batch size reuses the traced MJX physics (no
    ``mjx.step`` Python call), a new batch size reuses it too (only the batching is redone),
    and the compiled program's values equal MJX's physics traced in place, bit for bit."""
    import mujoco
    from mujoco import mjx

    from envs import base

    calls = []
    real_step = mjx.step
    monkeypatch.setattr(mjx, "step", lambda m, d: calls.append(1) or real_step(m, d))
    base._physics_program.cache_clear()  # a fresh nested jit: earlier tests' traces dropped
    request.addfinalizer(base._physics_program.cache_clear)  # and none traced under the patch kept

    def model():  # a pendulum and a falling ball, Euler, no contacts: cheap to compile
        return mjx.put_model(mujoco.MjModel.from_xml_string(EULER_TOY))

    m1, m2 = model(), model()  # equal models, separate objects (two env builds)
    data = mjx.make_data(m1)
    batch = jax.tree.map(lambda x: jnp.stack([x] * 3), data.replace(qvel=jnp.arange(7.0) * 0.1))
    batch = batch.replace(qvel=batch.qvel * jnp.arange(1.0, 4.0)[:, None])
    frames = jax.jit(jax.vmap(lambda d: base.physics_frames(m1, d, 3, "highest")))
    nested = frames(batch)
    assert len(calls) == 1
    # another program (a scan of two), the other model object: no new trace of the physics
    twice = jax.jit(
        lambda b: jax.lax.scan(
            lambda c, _: (jax.vmap(lambda d: base.physics_frames(m2, d, 3, "highest"))(c), None),
            b,
            None,
            length=2,
        )[0]
    )(batch)
    assert len(calls) == 1
    frames.lower(jax.tree.map(lambda x: x[:2], batch))  # batch size 2: no trace either
    assert len(calls) == 1
    with jax.default_matmul_precision("highest"):  # MJX's physics traced inline
        inline = jax.jit(
            jax.vmap(lambda d: jax.lax.fori_loop(0, 3, lambda _, d: real_step(m1, d), d))
        )(batch)
    for a, b in zip(jax.tree.leaves(nested), jax.tree.leaves(inline), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    again = frames(nested)  # 3 more frames from the nested result = the scan of two
    np.testing.assert_array_equal(np.asarray(twice.qpos), np.asarray(again.qpos))
    assert not np.array_equal(np.asarray(twice.qpos), np.asarray(nested.qpos))
