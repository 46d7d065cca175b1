"""How large does the latent grow under Eq. objective? (docs/methods.md, "The latent's scale")

Eq. objective, ``Δf¹/Δfᵏ · softplus(Δz¹ − Δzᵏ)``, has no scale: the ratio ignores it and the
softplus keeps falling as the latent grows wherever k-step states lie farther apart than
neighbours. This experiment measures what that does to the encoder, and what
``--hlps.far-cap`` (the cap on Δzᵏ, not in the paper) changes:

1. random-action trajectories of an Ant maze (MJX, ``--envs`` × ``--length`` steps, the task's
   torso noise), stored as the trainer's low-level buffer stores them;
2. for each cap, the encoder alone trains on HLPS's triplets (s_i, s_{i+1}, s_{i+k}) with the
   agent's own :meth:`HLPSAgent.representation_loss` (Adam at the encoder's lr, batch as the
   agent's; the GP's hyper-parameters stay at their initial values), one compiled program
   per ``--report`` steps;
3. every ``--report`` steps, medians over 2 000 fresh triplets of the one-step and k-step latent
   distances ``‖z_i − z_{i+1}‖``, ``‖z_i − z_{i+k}‖`` and of ``‖z_i‖``, and the R² of z on the
   torso (x, y), and the drift: how far the latent of the same states moved since the
   previous row (a subgoal stored then is that far off the current frame; the case for
   ``--hlps.rebase-subgoals``), printed as a table and written as JSON (``--out``).

The trajectories are few and fixed, so the encoder sees the same states again and again; in
a training run the data keep changing. The trend, not the exact numbers, is the point.

Usage::

    python -m experiments.latent_scale --steps 40000 --caps 0,5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

import envs
from experiments import latent_stats
from hlps_jax import config, replay
from hlps_jax.agents.hlps import HLPSAgent, HLPSConfig


class Steps(NamedTuple):
    """The low-level buffer's fields that triplets read: ``[E, L, ...]``."""

    state: jax.Array
    next_state: jax.Array
    done: jax.Array


def random_trajectories(task: str, num_envs: int, length: int, seed: int = 0):
    """``(buffer, env)``: ``num_envs`` random-action episodes of ``length`` control steps
    (shorter than an episode, so none ends) in a full :class:`replay.ReplayState`."""
    env = envs.make(task)
    if length >= env.episode_length:
        raise ValueError(f"--length must be < the episode length {env.episode_length}")
    size = env.observation_size - env.goal_dim

    def rollout(key):
        k_reset, k_act = jax.random.split(key)
        first = env.reset(k_reset)

        def step(state, k):
            action = jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0)
            nxt = env.step(state, action)
            return nxt, (state.obs[:size], nxt.obs[:size])

        _, (obs, next_obs) = jax.lax.scan(step, first, jax.random.split(k_act, length))
        return obs, next_obs

    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    obs, next_obs = jax.jit(jax.vmap(rollout))(keys)
    data = Steps(obs, next_obs, jnp.zeros(obs.shape[:2], jnp.float32))
    full = jnp.asarray(length, jnp.int32)
    return replay.ReplayState(data=data, head=jnp.zeros((), jnp.int32), size=full), env


def latent_distances(agent: HLPSAgent, params, gp, batch) -> dict:
    """Medians of ``‖z_i − z_{i+1}‖``, ``‖z_i − z_{i+k}‖`` and ``‖z_i‖`` over a triplet batch,
    and ``z_i`` with its torso (x, y) = s_i[:2] for the R² of :func:`latent_stats.r2_on_xy`."""
    z, _, _, states = agent.triplet_latents(params, gp, batch)
    norm = lambda a: jnp.median(jnp.linalg.norm(a, axis=-1))  # noqa: E731
    return {
        "near": norm(z[0] - z[1]),
        "far": norm(z[0] - z[2]),
        "z": norm(z[0]),
        "points": (z[0], states[0][:, :2]),
    }


def _row(steps: int, dist: dict, loss: float, z_before=None) -> dict:
    """One table row: the medians; ``r2`` (the mean over the latent's axes of the R² of z on
    the torso x, y; 1: z is an affine map of the position, so a bounded scale kept the
    geometry); ``drift``, the median ‖z_now(s_i) − z_before(s_i)‖ over the probe states since
    the previous row (how far a subgoal stored one report earlier has moved off its frame;
    NaN in the first row). The row's ``z`` array comes back as ``points`` for the next one."""
    dist = jax.device_get(dist)
    z, xy = dist.pop("points")
    r2 = float(np.mean(latent_stats.r2_on_xy(z, xy)))
    drift = (
        float("nan")
        if z_before is None
        else float(np.median(np.linalg.norm(z - z_before, axis=-1)))
    )
    row = {"steps": steps, **{k: float(v) for k, v in dist.items()}, "r2": r2, "loss": loss}
    return {**row, "drift": drift}, z


def train_encoder(buffer, env, far_cap: float, steps: int, report: int, seed: int = 0, base=None):
    """Rows ``{steps, near, far, z, r2, loss, drift}`` every ``report`` encoder steps (and
    at 0); ``steps`` is a multiple of ``report``. ``base``: the task's :class:`HLPSConfig`
    (k, window, encoder settings; default the paper's), with ``far_cap`` replaced."""
    cfg = dataclasses.replace(base or HLPSConfig(), far_cap=far_cap)
    agent = HLPSAgent.for_env(cfg, env)
    state = agent.create(jax.random.PRNGKey(seed))
    params, gp = state.encoder_params, state.gp
    tx = optax.adam(cfg.encoder_lr)
    probe = agent.triplets(buffer, jax.random.PRNGKey(10_000 + seed), 2000)

    @jax.jit
    def chunk(params, opt, key):
        def body(carry, k):
            params, opt = carry
            batch = agent.triplets(buffer, k, cfg.encoder_batch)
            loss, grad = jax.value_and_grad(agent.representation_loss)(params, gp, batch)
            update, opt = tx.update(grad, opt, params)
            return (optax.apply_updates(params, update), opt), loss

        (params, opt), losses = jax.lax.scan(body, (params, opt), jax.random.split(key, report))
        return params, opt, jnp.mean(losses), latent_distances(agent, params, gp, probe)

    row, z = _row(0, latent_distances(agent, params, gp, probe), float("nan"))
    rows = [row]
    opt = tx.init(params)
    for i in range(steps // report):
        params, opt, loss, dist = chunk(params, opt, jax.random.PRNGKey(seed * 7919 + i))
        row, z = _row((i + 1) * report, dist, float(loss), z)
        rows.append(row)
    return rows


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="antmaze")
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--length", type=int, default=400, help="control steps per trajectory")
    p.add_argument("--steps", type=int, default=40_000, help="encoder steps per cap")
    p.add_argument("--report", type=int, default=5_000, help="encoder steps per row")
    p.add_argument("--caps", default="0,5", help="far_cap values, 0 = uncapped (the paper)")
    p.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    args = p.parse_args(argv)
    try:
        caps = [float(c) for c in args.caps.split(",")]
    except ValueError:
        caps = [-1.0]
    for name in ("envs", "length", "steps", "report"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.report > args.steps or args.steps % args.report:
        p.error(f"--steps {args.steps} must be a multiple of --report {args.report}")
    if not all(c >= 0 for c in caps):
        p.error(f"--caps must be comma-separated numbers >= 0 (0: uncapped), got {args.caps}")
    base = config.preset(args.task, "hlps").hlps  # the task's k, window, encoder settings
    if args.length < base.triplet_window:
        p.error(
            f"--length {args.length} is shorter than one triplet window "
            f"(window + k - 1 = {base.triplet_window} steps for {args.task})"
        )
    t0 = time.time()
    try:
        buffer, env = random_trajectories(args.task, args.envs, args.length)
    except ValueError as e:  # an unknown task (envs.make lists the valid ones), --length
        p.error(str(e))
    print(f"{args.task}: {args.envs} random-action trajectories of {args.length} steps")
    record = {
        "task": args.task,
        "envs": args.envs,
        "length": args.length,
        "steps": args.steps,
        "report": args.report,
        "caps": caps,
        "k": base.k,
        "window": base.window,
        "runs": {},
    }
    head = ("far_cap", "steps", "|z_i-z_i+1|", "|z_i-z_i+k|", "|z|", "R2 xy", "drift", "loss")
    print("{:>8} {:>7} {:>12} {:>12} {:>8} {:>6} {:>8} {:>9}".format(*head))
    for cap in caps:
        rows = train_encoder(buffer, env, cap, args.steps, args.report, base=base)
        record["runs"][str(cap)] = rows
        for r in rows:
            label = "none" if cap == 0 else f"{cap:g}"
            print(
                f"{label:>8} {r['steps']:>7} {r['near']:>12.3f} {r['far']:>12.3f} "
                f"{r['z']:>8.2f} {r['r2']:>6.2f} {r['drift']:>8.2f} {r['loss']:>9.2e}"
            )
    record["seconds"] = round(time.time() - t0, 1)
    record["device"] = jax.devices()[0].device_kind
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        # NaN (the first row's loss and drift) as null: strict JSON
        clean = json.loads(json.dumps(record), parse_constant=lambda _: None)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(json.dumps(clean, indent=1))
        tmp.replace(args.out)
    return record


if __name__ == "__main__":
    main()
