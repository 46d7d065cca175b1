"""envs.arm7dof: MJCF, MJX vs MuJoCo's C engine, end-effector FK, resets, final-step success,
rewards, auto-reset rollouts, determinism and option errors of reacher7dof / pusher7dof.

One compiled program per task steps everything (``VmapAutoReset.step`` on N envs), compiled
with ``CPU_COMPILER_OPTIONS`` (see envs/arm7dof.py: XLA's CPU fusion emitters are ~500× slower
on this 7-level body tree); resets compile separately and cheaply."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs.arm7dof import CPU_COMPILER_OPTIONS, PUSHER_GOAL, arm_xml, reacher_ee_fk

N, EPISODE, STEPS = 16, 50, 300  # 16 envs, 6 episodes each in the rollout
NAMES = ["reacher7dof", "pusher7dof"]
# Stated tolerances for one control step, float32 MJX vs float64 C from the same state
# (measured worst over these 16 cases: qpos 1.9e-7, qvel 7.3e-6 at |qvel| ≤ 10, positions
# 1.5e-7; over other random states up to qpos 1.4e-6, qvel 2.8e-5 at |qvel| ≈ 37).
QPOS_ATOL, QVEL_ATOL, POS_ATOL = 2e-5, 5e-4, 2e-5


class Arm:
    """A task's env (episode_length 50) with its jitted auto-reset ``reset`` and ``step``."""

    def __init__(self, name):
        self.env = envs.make(name, episode_length=EPISODE)
        self.wrapped = envs.VmapAutoReset(self.env)
        self.reset = jax.jit(self.wrapped.reset, compiler_options=CPU_COMPILER_OPTIONS)
        self.step = jax.jit(self.wrapped.step, compiler_options=CPU_COMPILER_OPTIONS)
        self._rollout = None

    def start(self, seed=0):
        return self.reset(jax.random.split(jax.random.PRNGKey(seed), N))

    def run(self, state, key, steps):
        """``steps`` uniform random actions; per-step records as NumPy arrays."""
        recs = []
        for k in jax.random.split(key, steps):
            action = jax.random.uniform(k, (N, self.env.action_size), minval=-1, maxval=1)
            state = self.step(state, action)
            recs.append(
                {
                    "obs": state.obs,
                    "final_obs": state.info["final_obs"],
                    "goal": state.info["goal"],
                    "qpos": state.pipeline_state.qpos,
                    "qvel": state.pipeline_state.qvel,
                    "done": state.done,
                    "t": state.info["t"],
                    "success": state.metrics["success"],
                    "distance": state.metrics["distance"],
                    "reward": state.reward,
                }
            )
        return state, jax.tree.map(lambda *x: np.stack(x), *jax.device_get(recs))

    def rollout(self):
        if self._rollout is None:
            self._rollout = self.run(self.start(0), jax.random.PRNGKey(100), STEPS)[1]
        return self._rollout


@pytest.fixture(scope="module")
def arm():
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = Arm(name)
        return cache[name]

    return get


def many_resets(a, n=2000):
    """``n`` training resets through the one compiled N-env reset program (n/N calls)."""
    keys = jax.random.split(jax.random.PRNGKey(7), n).reshape(n // N, N, -1)
    states = [a.reset(k) for k in keys]
    return jax.tree.map(lambda *x: np.concatenate(x), *jax.device_get(states))


def with_arm_state(state, qpos, qvel, goal=None, t=None):
    """``state`` [N] with qpos/qvel (and goal, t) replaced, keeping every dtype."""
    data = state.pipeline_state
    data = data.replace(
        qpos=jnp.asarray(qpos, data.qpos.dtype), qvel=jnp.asarray(qvel, data.qvel.dtype)
    )
    info = dict(state.info)
    if goal is not None:
        info["goal"] = jnp.asarray(goal, info["goal"].dtype)
        if data.mocap_pos.shape[1]:
            data = data.replace(mocap_pos=info["goal"][:, None])
    if t is not None:
        info["t"] = jnp.asarray(t, info["t"].dtype)
    return state.replace(pipeline_state=data, info=info)


def test_mjcf_loads_and_matches_the_pets_model():
    reacher = mujoco.MjModel.from_xml_string(arm_xml("reacher"))
    pusher = mujoco.MjModel.from_xml_string(arm_xml("pusher"))
    assert (reacher.nq, reacher.nv, reacher.nu, reacher.nmocap) == (7, 7, 7, 1)
    assert (pusher.nq, pusher.nv, pusher.nu) == (9, 9, 7)
    # PETS' total masses (reacher 46.366, pusher arm + object + goal 13.673, from their XMLs).
    assert reacher.body_mass.sum() == pytest.approx(46.36648, abs=1e-4)
    assert pusher.body_mass.sum() == pytest.approx(13.67300, abs=1e-4)
    assert not reacher.geom_contype.any() and not reacher.geom_conaffinity.any()
    assert np.all(reacher.opt.gravity == 0) and np.all(pusher.opt.gravity == 0)
    assert reacher.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert pusher.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert reacher.opt.timestep == pusher.opt.timestep == 0.01
    np.testing.assert_allclose(reacher.actuator_ctrlrange, [[-20, 20]] * 7)
    np.testing.assert_allclose(pusher.actuator_ctrlrange, [[-2, 2]] * 7)
    obj = pusher.body("object").id
    assert pusher.dof_damping[pusher.body_dofadr[obj] :].tolist() == [0.5, 0.5]
    e = envs.make("reacher7dof")
    assert (e.observation_size, e.action_size, e.goal_dim, e.episode_length) == (20, 7, 3, 100)
    assert e.dt == pytest.approx(0.02) and e.reward_type == "sparse" and e.backend == "mjx"
    p = envs.make("pusher7dof", integrator="rk4", frame_skip=2)
    assert (p.observation_size, p.dt, p.mj_model.opt.integrator) == (23, pytest.approx(0.02), 1)
    assert envs.make("pusher7dof").dt == pytest.approx(0.04)


def test_analytic_ee_fk_matches_the_site(rng):
    env = envs.make("reacher7dof")
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    qs = np.where(m.jnt_limited, rng.uniform(lo, hi, (200, 7)), rng.uniform(-4, 4, (200, 7)))
    sites = []
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        sites.append(d.site_xpos[m.site("ee").id].copy())
    np.testing.assert_allclose(reacher_ee_fk(jnp.asarray(qs)), np.array(sites), atol=1e-5)
    np.testing.assert_allclose(reacher_ee_fk(jnp.zeros(7)), [0.98928, -0.188, 0], atol=1e-6)
    assert np.ptp(np.array(sites), axis=0).min() > 0.5  # the configurations really differ


def c_cases(env, rng):
    """N (qpos, qvel, action) cases: random joints within range, large velocities; for the
    pusher, also the fork pressed against the cylinder and the cylinder near the goal."""
    m = env.mj_model
    lo, hi = m.jnt_range[:7, 0], m.jnt_range[:7, 1]
    lim = m.jnt_limited[:7].astype(bool)
    qpos = np.zeros((N, m.nq))
    qpos[:, :7] = np.where(lim, rng.uniform(lo, hi, (N, 7)), rng.uniform(-np.pi, np.pi, (N, 7)))
    qvel = rng.normal(0, 2.0, (N, m.nv))
    if env.task == "pusher":
        qpos[:, 7:9] = rng.normal([-0.25, 0.15], 0.1, (N, 2))
        qvel[:, 7:9] *= 0.1
        # Cases 0-3: hand level at the object's height (lift 0.3913, wrist flex −0.3913), the
        # cylinder 5 mm into the fork's cross bar, arm at rest, so only the contact moves it.
        qpos[:4, :7] = [0, 0.3913, 0, 0, 0, -0.3913, 0]
        qpos[:4, 7:9] = [-0.55, 0.7665 + 0.065 - 0.45]
        qvel[:4] = 0
    return qpos.astype(np.float32), qvel.astype(np.float32), rng.uniform(-1, 1, (N, 7))


@pytest.mark.parametrize("name", NAMES)
def test_one_control_step_agrees_with_the_c_engine(arm, name, rng):
    a = arm(name)
    env, m = a.env, a.env.mj_model
    qpos, qvel, action = c_cases(env, rng)
    goals = np.asarray(a.start(1).info["goal"])
    out = a.step(with_arm_state(a.start(1), qpos, qvel), jnp.asarray(action, jnp.float32))
    assert not np.asarray(out.done).any()
    want_q, want_v, want_pos = [], [], []
    for i in range(N):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        if m.nmocap:
            d.mocap_pos[0] = goals[i]
        d.ctrl[:] = action[i] * m.actuator_ctrlrange[:, 1]
        for _ in range(env.frame_skip):
            mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        want_q.append(d.qpos.copy())
        want_v.append(d.qvel.copy())
        if env.task == "reacher":
            want_pos.append(d.site_xpos[m.site("ee").id].copy())
        else:
            tips, obj = d.site_xpos[m.site("tips_arm").id], d.xpos[m.body("object").id]
            want_pos.append(np.concatenate([tips, obj]))
    want_q, want_v, want_pos = np.array(want_q), np.array(want_v), np.array(want_pos)
    got_q, got_v = np.asarray(out.pipeline_state.qpos), np.asarray(out.pipeline_state.qvel)
    np.testing.assert_allclose(got_q, want_q, atol=QPOS_ATOL)
    np.testing.assert_allclose(got_v, want_v, atol=QVEL_ATOL)
    obs = np.asarray(out.obs)
    np.testing.assert_allclose(obs[:, 14:-3], want_pos, atol=POS_ATOL)  # positions of the new q
    np.testing.assert_allclose(obs[:, :7], got_q[:, :7])
    np.testing.assert_allclose(obs[:, 7:14], got_v[:, :7])
    np.testing.assert_allclose(obs[:, -3:], goals)
    assert np.abs(want_q - qpos).max() > 1e-2  # the step really moved the arm
    if env.task == "pusher":  # the contact pushes the cylinder out of the fork (+x) in both,
        # though only at ~1e-6 m/s: see docs/arm7dof.md on the 1.3e-8 kg PETS cylinder.
        assert (want_v[:4, 8] > 1e-7).all() and (got_v[:4, 8] > 1e-7).all()
        np.testing.assert_allclose(got_v[:4, 8], want_v[:4, 8], atol=1e-5)


@pytest.mark.parametrize("name", ["reacher7dof"])  # groups it with the task's other tests
def test_reacher_resets_sample_the_goal_and_start_at_rest(arm, name):
    a = arm(name)
    s = many_resets(a)
    goal, obs = np.asarray(s.info["goal"]), np.asarray(s.obs)
    np.testing.assert_allclose(goal.mean(0), [0, 0.25, 0], atol=4 * 0.1 / np.sqrt(2000))
    np.testing.assert_allclose(goal.std(0), 0.1, atol=4 * 0.1 / np.sqrt(4000))
    assert np.abs(np.corrcoef(goal.T) - np.eye(3)).max() < 0.1  # independent coordinates
    assert np.abs(obs[:, :14]).max() == 0  # arm exactly at rest at q = 0 (PETS)
    np.testing.assert_allclose(obs[:, 14:17], np.tile([0.98928, -0.188, 0], (2000, 1)), atol=1e-5)
    np.testing.assert_array_equal(obs[:, -3:], goal)
    np.testing.assert_allclose(s.pipeline_state.mocap_pos[:, 0], goal)
    dist = np.linalg.norm(obs[:, 14:17] - goal, axis=-1)
    np.testing.assert_allclose(s.metrics["distance"], dist, atol=1e-5)
    assert not np.asarray(s.metrics["success"]).any() and not np.asarray(s.info["t"]).any()
    ev = jax.jit(jax.vmap(a.env.reset_eval))(jax.random.split(jax.random.PRNGKey(0), 4))
    np.testing.assert_allclose(ev.info["goal"], np.tile([0, 0.25, 0], (4, 1)))
    np.testing.assert_allclose(a.env.eval_goal, [0, 0.25, 0])
    assert np.abs(np.asarray(ev.obs[:, :14])).max() == 0


@pytest.mark.parametrize("name", ["pusher7dof"])
def test_pusher_resets_randomise_object_and_arm_velocity(arm, name):
    a = arm(name)
    s = many_resets(a)
    obs = np.asarray(s.obs)
    obj, qv = obs[:, 17:20], obs[:, 7:14]
    np.testing.assert_allclose(obj[:, :2].mean(0), [0.60, -0.30], atol=4 * 0.025 / np.sqrt(2000))
    np.testing.assert_allclose(obj[:, :2].std(0), 0.025, atol=4 * 0.025 / np.sqrt(4000))
    np.testing.assert_allclose(obj[:, 2], -0.275, atol=1e-6)
    assert np.abs(qv).max() <= 0.005 and np.abs(qv).max() > 0.0049
    np.testing.assert_allclose(qv.std(), 0.005 / np.sqrt(3), rtol=0.05)  # U(±0.005)
    assert np.abs(qv.mean()) < 1e-4
    assert np.abs(obs[:, :7]).max() == 0 and np.abs(s.pipeline_state.qvel[:, 7:]).max() == 0
    np.testing.assert_allclose(obs[:, 14:17], np.tile([0.821, -0.6, 0], (2000, 1)), atol=1e-5)
    np.testing.assert_allclose(obs[:, -3:], np.tile(PUSHER_GOAL, (2000, 1)))  # fixed goal
    dist = np.asarray(s.metrics["distance"])
    assert 0.25 < dist.mean() < 0.34  # HIGL's ≈ 0.295 start distance, z gap 0.048 included
    ev = jax.jit(jax.vmap(a.env.reset_eval))(jax.random.split(jax.random.PRNGKey(0), 4))
    np.testing.assert_allclose(ev.info["goal"], np.tile(PUSHER_GOAL, (4, 1)))
    np.testing.assert_allclose(a.env.eval_goal, PUSHER_GOAL)
    assert np.ptp(np.asarray(ev.obs[:, 17])) > 0  # objects still randomised in evaluation


@pytest.mark.parametrize("name", NAMES)
def test_success_only_at_the_final_step_and_sparse_rewards(arm, name):
    a = arm(name)
    s = a.start(2)
    nq, nv = a.env.mj_model.nq, a.env.mj_model.nv
    qpos, qvel = np.zeros((N, nq)), np.zeros((N, nv))  # arm at rest: zero action keeps it
    # (offset from the goal, t before the step): on target / inside / outside 0.25, last or not.
    cases = [(0.0, EPISODE - 1), (0.0, EPISODE - 2), (0.2, EPISODE - 1), (0.3, EPISODE - 1)]
    if a.env.task == "reacher":
        ee = np.asarray(s.obs[:, 14:17])
        goal = ee.copy()
        for i, (off, _) in enumerate(cases):
            goal[i] = ee[i] + [0, off, 0]
    else:
        goal = None
        z_gap = PUSHER_GOAL[2] - (-0.275)
        for i, (off, _) in enumerate(cases):  # the object `off` away from the goal (3-D)
            qpos[i, 7] = np.sqrt(max(off**2 - z_gap**2, 0.0))  # slide y from the goal spot
    t = np.zeros(N, np.int32)
    t[: len(cases)] = [c[1] for c in cases]
    s = with_arm_state(s, qpos, qvel, goal, t)
    out = a.step(s, jnp.zeros((N, 7)))
    dist = np.asarray(out.metrics["distance"])
    want = [max(c[0], 0.048 if a.env.task == "pusher" else 0.0) for c in cases]
    np.testing.assert_allclose(dist[:4], want, atol=1e-4)
    np.testing.assert_array_equal(out.metrics["success"][:4], [1, 0, 1, 0])
    np.testing.assert_array_equal(out.done[:4], [1, 0, 1, 1])
    np.testing.assert_array_equal(out.reward[:4], [1, 1, 1, 0])  # sparse: every step within
    assert not np.asarray(out.metrics["success"][4:]).any()  # t = 1: never success
    np.testing.assert_array_equal(out.info["t"][:4], [0, EPISODE - 1, 0, 0])  # reset on done
    np.testing.assert_allclose(out.info["final_obs"][:4, -3:], s.info["goal"][:4])
    dense = envs.make(name, reward="dense")
    d = jnp.array([0.0, 0.25, 0.26, 1.0])
    np.testing.assert_allclose(dense.reward_fn(d), -0.1 * d)
    np.testing.assert_allclose(a.env.reward_fn(d), [1, 1, 0, 0])


@pytest.mark.parametrize("name", NAMES)
def test_random_rollout_is_finite_and_resamples_at_episode_ends(arm, name):
    a = arm(name)
    r = a.rollout()
    assert np.isfinite(r["obs"]).all() and np.isfinite(r["qvel"]).all()
    done = r["done"].astype(bool)
    want_done = np.arange(1, STEPS + 1) % EPISODE == 0  # every env ends 6 episodes together
    np.testing.assert_array_equal(done, np.broadcast_to(want_done[:, None], done.shape))
    assert (r["t"][done] == 0).all() and (r["t"][~done] > 0).all()
    np.testing.assert_array_equal(r["final_obs"][~done], r["obs"][~done])
    assert (r["success"][~done] == 0).all()  # success only ever on a final step
    np.testing.assert_allclose(r["reward"], (r["distance"] <= 0.25).astype(np.float32))
    ach = r["obs"][..., 14:17] if a.env.task == "reacher" else r["obs"][..., 17:20]
    np.testing.assert_allclose(
        r["distance"][~done], np.linalg.norm(ach - r["goal"], axis=-1)[~done], atol=1e-5
    )
    assert np.abs(np.diff(r["qpos"][:, :, :7], axis=0)).max() > 0.01  # the arm really moves
    ends = np.nonzero(done[:, 0])[0]
    if a.env.task == "reacher":  # a new goal for every new episode
        before, after = r["goal"][ends - 1], r["goal"][ends]
        assert (np.abs(before - after).max(-1) > 1e-3).all()
    else:  # a new object position for every new episode, the goal stays fixed
        before, after = r["final_obs"][ends, :, 17:19], r["obs"][ends, :, 17:19]
        np.testing.assert_allclose(r["goal"], np.broadcast_to(PUSHER_GOAL, r["goal"].shape))
        assert (np.abs(before - after).max(-1) > 1e-4).all()


@pytest.mark.parametrize("name", NAMES)
def test_same_rng_same_trajectory(arm, name):
    a = arm(name)
    s0 = a.start(0)
    _, x = a.run(s0, jax.random.PRNGKey(100), 20)
    _, y = a.run(s0, jax.random.PRNGKey(100), 20)
    _, z = a.run(s0, jax.random.PRNGKey(101), 20)
    np.testing.assert_array_equal(x["obs"], y["obs"])
    np.testing.assert_array_equal(x["obs"], a.rollout()["obs"][:20])
    assert not np.array_equal(x["obs"], z["obs"])
    assert a.step._cache_size() == 1  # every test above reused the one compiled program


def test_unknown_and_bad_options_raise_naming_the_valid_ones():
    assert envs.names()[-2:] == ["reacher7dof", "pusher7dof"]
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['xy_noise'\].*reward, episode"):
        envs.make("reacher7dof", xy_noise=0.1)
    with pytest.raises(ValueError, match="valid: reward, episode_length, integrator, timestep"):
        envs.make("pusher7dof", image=True)
    with pytest.raises(ValueError, match="reward 'shaped'.*dense"):
        envs.make("pusher7dof", reward="shaped")
    with pytest.raises(ValueError, match="integrator 'rk5'.*rk4"):
        envs.make("reacher7dof", integrator="rk5")
    with pytest.raises(ValueError, match="frame_skip must be an integer >= 1"):
        envs.make("reacher7dof", frame_skip=0)
    with pytest.raises(ValueError, match="frame_skip must be an integer >= 1, got 2.9"):
        envs.make("reacher7dof", frame_skip=2.9)  # not truncated to 2
    with pytest.raises(ValueError, match="episode_length must be an integer >= 1"):
        envs.make("reacher7dof", episode_length=0)


def test_object_density_option_makes_the_pusher_cylinder_pushable():
    """C engine, 1 s with the fork pressed 5 mm into the cylinder, arm at rest: PETS' density
    (1e-5) leaves it in place under MuJoCo 3, a 0.07 kg cylinder (density 50) is pushed away."""
    moved = {}
    for rho in (None, 50.0):
        m = mujoco.MjModel.from_xml_string(arm_xml("pusher", object_density=rho))
        d = mujoco.MjData(m)
        d.qpos[:7] = [0, 0.3913, 0, 0, 0, -0.3913, 0]
        d.qpos[7:9] = [-0.55, 0.7665 + 0.065 - 0.45]
        mujoco.mj_forward(m, d)
        start = d.qpos[7:9].copy()
        for _ in range(100):
            mujoco.mj_step(m, d)
        moved[rho] = float(np.linalg.norm(d.qpos[7:9] - start))
    assert moved[None] < 1e-3 and moved[50.0] > 2e-2, moved
    m = envs.make("pusher7dof", object_density=50.0).mj_model
    assert m.body_mass[m.body("object").id] > 0.01
    with pytest.raises(ValueError, match="only the pusher"):
        envs.make("reacher7dof", object_density=50.0)
