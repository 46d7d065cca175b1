"""``make eval RUN=…``: evaluate a run's latest checkpoint and write a rollout video.

    python -m hlps_jax.evaluate --run antpush_hlps [--runs-dir runs] [--seed-index 0]
        [--renderer auto|mujoco|topdown] [--out video.gif]

It rebuilds the run's programs from ``runs/<run>/config.json``, restores the latest
checkpoint, runs the same evaluation as training (per seed, ``eval_episodes`` deterministic
episodes on the eval goal and as many on random goals: 10 + 10 by default) and prints the
success rates; then it rolls out one eval-goal episode of one seed and writes
it as an animated GIF: MuJoCo's renderer for the Ant tasks when an OpenGL backend is
available (``MUJOCO_GL=egl`` or ``osmesa``), else a top-down drawing (walls, chasms, goal,
the path so far) for the maze and point tasks, which works everywhere (the 7-DOF arms need
OpenGL: their qpos are joint angles).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hlps_jax.checkpoint import Checkpointer, latest_step
from hlps_jax.config import read_config


def load(run_dir: Path):
    """``(config, programs, state, env_steps)`` of the latest checkpoint in ``run_dir``."""
    from hlps_jax.train import Programs

    if not (run_dir / "config.json").exists():
        raise ValueError(f"no run at {run_dir} (config.json missing)")
    config = read_config(run_dir / "config.json")
    step = latest_step(run_dir / "checkpoints")
    if step is None:
        raise ValueError(f"run {run_dir} has no checkpoint yet")
    programs = Programs(config)
    with Checkpointer(run_dir / "checkpoints", create=False) as ckpt:
        state, meta = ckpt.restore(jax.eval_shape(programs.init, jax.random.PRNGKey(0)), step)
    return config, programs, jax.device_put(state), int(meta["env_steps"])


def rollout(programs, agent_state, key):
    """One deterministic eval-goal episode of one seed: per-step positions ``[T+1, 2]``,
    physics states (``qpos [T+1, nq]`` for MJX tasks, else ``None``) and success ``[T]``."""
    env, agent = programs.env, programs.agent

    def run(agent_state, key):
        k_reset, k_act = jax.random.split(key)
        state = jax.tree.map(lambda x: x[None], env.reset_eval(k_reset))
        carry = agent.init_carry(agent_state, state)

        def body(c, k):
            state, carry = c
            action, carry = agent.act(
                agent_state, carry, state, k, jnp.int32(0), deterministic=True
            )
            nxt = jax.vmap(env.step)(state, action)
            carry, _, _ = agent.observe(agent_state, carry, state, action, nxt)
            return (nxt, carry), (nxt.pipeline_state, nxt.metrics["success"][0])

        _, (physics, success) = jax.lax.scan(
            body, (state, carry), jax.random.split(k_act, env.episode_length)
        )
        return state.pipeline_state, physics, success

    first, physics, success = jax.device_get(jax.jit(run)(agent_state, key))
    if hasattr(first, "qpos"):
        qpos = np.concatenate([first.qpos, physics.qpos[:, 0]])
        return qpos[:, :2], qpos, success
    xy = np.concatenate([first[:, :2], physics[:, 0, :2]])
    return xy, None, success


def topdown_frames(env, xy: np.ndarray, size: int = 320) -> list:
    """Top-down frames (PIL images): walls grey, chasms black, the goal green, the path blue."""
    from PIL import Image, ImageDraw

    maze = getattr(env, "maze", None)
    if maze is not None and maze.shape != (1, 1):
        s = maze.scaling
        centers = [
            (maze.cell_center(i, j), maze.grid[i][j])
            for i in range(maze.shape[0])
            for j in range(maze.shape[1])
        ]
        lo = np.min([c for c, _ in centers], 0) - s / 2
        hi = np.max([c for c, _ in centers], 0) + s / 2
    else:
        half = float(getattr(env, "size", 10.0))
        s, centers, lo, hi = None, [], np.array([-half, -half]), np.array([half, half])
    scale = size / float(np.max(hi - lo))

    def px(p):
        return (float((p[0] - lo[0]) * scale), float(size - (p[1] - lo[1]) * scale))

    goal = np.asarray(env.eval_goal)[:2]
    frames = []
    for t in range(len(xy)):
        img = Image.new("RGB", (size, size), "white")
        draw = ImageDraw.Draw(img)
        for c, code in centers:
            color = {1: (150, 150, 150), -1: (30, 30, 30)}.get(code)
            if color is not None:
                a, b = px(c - s / 2), px(c + s / 2)
                draw.rectangle([a[0], b[1], b[0], a[1]], fill=color)
        g = px(goal)
        r = 1.5 * scale
        draw.ellipse([g[0] - r, g[1] - r, g[0] + r, g[1] + r], outline=(0, 160, 0), width=2)
        if t:
            draw.line([px(p) for p in xy[: t + 1]], fill=(60, 90, 220), width=2)
        q = px(xy[t])
        draw.ellipse([q[0] - 4, q[1] - 4, q[0] + 4, q[1] + 4], fill=(220, 40, 40))
        frames.append(img)
    return frames


def write_gif(frames, path: Path, fps: int = 25) -> None:
    from PIL import Image

    frames = [f if isinstance(f, Image.Image) else Image.fromarray(f) for f in frames]
    tmp = path.with_suffix(".tmp.gif")
    frames[0].save(tmp, save_all=True, append_images=frames[1:], duration=1000 // fps, loop=0)
    tmp.replace(path)


def main(argv=None) -> int:
    from hlps_jax.train import import_envs

    import_envs()  # MJX's warp import lines to stderr: stdout holds the results alone
    parser = argparse.ArgumentParser(
        prog="python -m hlps_jax.evaluate", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--run", required=True, help="run name under --runs-dir, or a path")
    parser.add_argument("--runs-dir", default="runs")
    parser.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds")
    parser.add_argument("--renderer", choices=("auto", "mujoco", "topdown"), default="auto")
    parser.add_argument(
        "--out", default=None, help="GIF path (default runs/<run>/eval_<steps>.gif)"
    )
    args = parser.parse_args(argv)
    run_dir = Path(args.run) if "/" in args.run else Path(args.runs_dir) / args.run
    try:
        if args.out is not None:  # checked before the load and the compile, not after
            out = Path(args.out)
            if out.suffix.lower() != ".gif" or out.is_dir():
                raise ValueError(f"--out {out}: allowed a .gif file path")
            if not out.parent.is_dir():
                raise ValueError(f"--out {out}: its folder {out.parent} does not exist")
        config, programs, state, env_steps = load(run_dir)
        if not 0 <= args.seed_index < config.seeds:
            raise ValueError(f"--seed-index {args.seed_index}; allowed: 0 .. {config.seeds - 1}")
    except ValueError as err:
        sys.stderr.write(f"python -m hlps_jax.evaluate: error: {err}\n")
        return 2
    # Renderer checks before the compile. MuJoCo draws the tasks with a model (the Ant and arm
    # tasks); the top-down view draws x, y in a maze or on the point's plane (an arm's qpos
    # are angles).
    has_model = getattr(programs.env, "mj_model", None) is not None
    topdown_ok = not has_model or getattr(programs.env, "maze", None) is not None
    if args.renderer == "mujoco" and not has_model:
        sys.stderr.write(
            f"python -m hlps_jax.evaluate: error: --renderer mujoco: {config.task} has no "
            "MuJoCo model; allowed: auto or topdown\n"
        )
        return 2
    if args.renderer == "topdown" and not topdown_ok:
        sys.stderr.write(
            f"python -m hlps_jax.evaluate: error: --renderer topdown draws maze and point "
            f"tasks, not {config.task}; allowed: auto or mujoco\n"
        )
        return 2
    _, evaluate = programs.compiled(state, full=False)  # the evaluation program alone
    evals, _ = jax.device_get(evaluate(state.seeds.agent, programs.eval_key(env_steps)))
    print(f"{run_dir}: {config.agent} on {config.task}, checkpoint at {env_steps} env steps")
    for s in range(config.seeds):
        print(
            f"  seed {config.seed + s}: eval goal {evals['success_eval_goal'][s]:.2f}  "
            f"random goals {evals['success_random_goal'][s]:.2f}  "
            f"return {evals['return_eval_goal'][s]:.1f}"
        )
    agent_state = jax.tree.map(lambda x: x[args.seed_index], state.seeds.agent)
    xy, qpos, success = rollout(programs, agent_state, programs.eval_key(env_steps))
    frames = None
    if args.renderer in ("auto", "mujoco") and qpos is not None:
        import envs

        try:
            frames = list(envs.render(programs.env, _QposStates(qpos)))
        except RuntimeError as err:
            if args.renderer == "mujoco" or not topdown_ok:
                sys.stderr.write(f"python -m hlps_jax.evaluate: error: {err}\n")
                return 2
            print(f"no OpenGL backend ({err.__class__.__name__}); writing the top-down view")
    if frames is None:
        frames = topdown_frames(programs.env, xy)
    out = Path(args.out) if args.out else run_dir / f"eval_{env_steps}.gif"
    try:
        write_gif(frames, out)
    except OSError as err:
        sys.stderr.write(f"python -m hlps_jax.evaluate: error: writing {out}: {err}\n")
        return 2
    reached = "reached" if np.any(success) else "did not reach"
    print(f"wrote {out} ({len(frames)} frames; the eval-goal episode {reached} the goal)")
    return 0


class _QposStates:
    """The minimal state ``envs.render`` reads: ``pipeline_state.qpos [T, nq]``."""

    def __init__(self, qpos):
        self.pipeline_state = type("P", (), {"qpos": qpos})()


if __name__ == "__main__":
    sys.exit(main())
