"""``make bench-gp``: the GP layer and the Kalman filter against dense-solve baselines.

Cases (issue sizes by default):

- batch posterior (Eq. batch) for ``--windows`` windows of T = 3 states of the 29-d ant
  observation, 2 latent dimensions: :func:`hlps_jax.gp.batch_posterior` (one Cholesky) vs a
  dense ``jnp.linalg.solve`` of the same system. Timed as a ``lax.scan`` over
  ``--batches`` distinct batches inside one program (as in a training step), reported per
  batch.
- the same with its gradient (value and gradient of Σ mean² with respect to the encoder
  outputs and the three hyper-parameters, as the encoder and GP steps need it): the dense
  baseline, the Cholesky posterior through ``cho_factor`` (a LAPACK/cuSOLVER call) and the
  default unrolled 3 × 3 factorisation (:func:`hlps_jax.gp.cholesky_unrolled`).
- Kalman filter over ``--trajectories`` × ``--steps``: :func:`hlps_jax.kalman.filter`
  (``lax.scan``) and :func:`hlps_jax.kalman.filter_parallel` (``lax.associative_scan``) vs the
  dense GP, one ``jnp.linalg.solve`` of the T × T system per trajectory, which yields the same
  posterior at the last step (the filter yields it at every step).

Every row reports its speed-up over the baseline measured in this same run and the largest
absolute difference of its output from the baseline's.
"""

from __future__ import annotations

import argparse
import functools

import jax
import jax.numpy as jnp

from experiments import benchlib
from hlps_jax import gp, kalman

AMP, ELL, NOISE = 1.0, 5.0, 0.05


def dense_posterior(x, f, amplitude, lengthscale, noise):
    """Eq. batch by LU (``jnp.linalg.solve``): the baseline for the Cholesky posterior."""
    cov = gp.matern32(x, x, amplitude, lengthscale)
    system = cov + noise * jnp.eye(x.shape[-2], dtype=cov.dtype)
    d = f.shape[-1]
    solved = jnp.linalg.solve(system, jnp.concatenate([f, cov], axis=-1))
    mean = cov @ solved[..., :d]
    var = jnp.diagonal(cov, axis1=-2, axis2=-1) - jnp.sum(
        cov * jnp.swapaxes(solved[..., d:], -1, -2), -1
    )
    return mean, var


def scan_over_batches(posterior):
    def run(xs, fs):
        def body(carry, batch):
            mean, var = posterior(*batch, AMP, ELL, NOISE)
            return carry + jnp.sum(mean) + jnp.sum(var), (mean[:1], var[:1])

        return jax.lax.scan(body, 0.0, (xs, fs))

    return run


def scan_over_gradients(posterior):
    """Value and gradient of Σ mean² w.r.t. ``f`` and the log hyper-parameters, per batch."""

    def loss(f, log_hyper, x):
        mean, var = posterior(x, f, *jnp.exp(log_hyper))
        return jnp.sum(jnp.square(mean)) + jnp.sum(var)

    grad = jax.value_and_grad(loss, argnums=(0, 1))

    def run(xs, fs):
        log_hyper = jnp.log(jnp.array([AMP, ELL, NOISE]))

        def body(carry, batch):
            x, f = batch
            value, (g_f, g_h) = grad(f, log_hyper, x)
            return carry + value, (g_f[:1], g_h)

        return jax.lax.scan(body, 0.0, (xs, fs))

    return run


def dense_last_step(deltas, f, chunk):
    """Posterior at the last state of each trajectory from the full T × T dense GP."""
    positions = jnp.cumsum(deltas.at[..., 0].set(0.0), axis=-1)

    def one(args):
        u, y = args
        cov = gp.matern32_from_distance(jnp.abs(u[:, None] - u[None, :]), AMP, ELL)
        system = cov + NOISE * jnp.eye(u.shape[0], dtype=cov.dtype)
        rhs = jnp.concatenate([y, cov[:, -1:]], axis=-1)
        solved = jnp.linalg.solve(system, rhs)
        mean = cov[-1] @ solved[:, :-1]
        var = cov[-1, -1] - cov[-1] @ solved[:, -1]
        return mean, var

    return jax.lax.map(one, (positions, f), batch_size=chunk)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--windows", type=int, default=1024)
    parser.add_argument("--batches", type=int, default=50)
    parser.add_argument("--trajectories", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--dense-chunk", type=int, default=256, help="trajectories per dense solve")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=None, help="output folder (default results/bench)")
    parser.add_argument("--tag", default="", help="suffix of the JSON file name")
    args = parser.parse_args(argv)
    benchlib.no_compilation_cache()
    for name in ("windows", "batches", "trajectories", "steps", "dense_chunk", "repeats"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be a positive integer")

    key_x, key_f, key_d, key_y = jax.random.split(jax.random.PRNGKey(0), 4)
    xs = jax.random.normal(key_x, (args.batches, args.windows, 3, 29)) * 2.0
    fs = jax.random.normal(key_f, (args.batches, args.windows, 3, 2))
    deltas = jax.random.uniform(key_d, (args.trajectories, args.steps), minval=0.5, maxval=8.0)
    ys = jax.random.normal(key_y, (args.trajectories, args.steps, 2))

    rows = []
    shape_b = f"{args.windows}x3x29 ->2, {args.batches} batches"
    lapack = functools.partial(gp.batch_posterior, unroll=False)
    cases = {
        "batch_posterior": (
            scan_over_batches,
            {
                "dense solve (baseline)": dense_posterior,
                "cholesky, unrolled (ours)": gp.batch_posterior,
            },
        ),
        "batch_posterior_grad": (
            scan_over_gradients,
            {
                "dense solve (baseline)": dense_posterior,
                "cholesky, cho_factor call": lapack,
                "cholesky, unrolled (ours)": gp.batch_posterior,
            },
        ),
    }
    for case, (wrap, impls) in cases.items():
        timed = {
            impl: benchlib.time_compiled(wrap(fn), xs, fs, repeats=args.repeats)
            for impl, fn in impls.items()
        }
        base = timed["dense solve (baseline)"]
        for impl, res in timed.items():
            diff = None
            if res is not base:
                pairs = zip(
                    jax.tree.leaves(res["output"][1]),
                    jax.tree.leaves(base["output"][1]),
                    strict=True,
                )
                diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in pairs)
            per_batch = res["median_s"] / args.batches
            rows.append(
                {
                    "case": case,
                    "impl": impl,
                    "shape": shape_b,
                    "compile_s": res["compile_s"],
                    "median_s": res["median_s"],
                    "min_s": res["min_s"],
                    "per_call_us": per_batch * 1e6,
                    "windows_per_s": args.windows / per_batch,
                    "speedup": base["median_s"] / res["median_s"],
                    "max_abs_diff": diff,
                }
            )

    shape_k = f"{args.trajectories}x{args.steps} ->2"
    base = benchlib.time_compiled(
        lambda d, y: dense_last_step(d, y, args.dense_chunk), deltas, ys, repeats=args.repeats
    )
    scan = benchlib.time_compiled(
        lambda d, y: kalman.filter(d, y, AMP, ELL, NOISE), deltas, ys, repeats=args.repeats
    )
    par = benchlib.time_compiled(
        lambda d, y: kalman.filter_parallel(d, y, AMP, ELL, NOISE), deltas, ys, repeats=args.repeats
    )
    for impl, res in (
        ("dense GP solve (baseline)", base),
        ("kalman.filter (scan)", scan),
        ("kalman.filter_parallel", par),
    ):
        diff = None
        if res is not base:
            mean, var = res["output"]
            diff = max(
                float(jnp.max(jnp.abs(mean[:, -1] - base["output"][0]))),
                float(jnp.max(jnp.abs(var[:, -1] - base["output"][1]))),
            )
        rows.append(
            {
                "case": "kalman_filter",
                "impl": impl,
                "shape": shape_k,
                "compile_s": res["compile_s"],
                "median_s": res["median_s"],
                "min_s": res["min_s"],
                "per_call_us": res["median_s"] * 1e6,
                "states_per_s": args.trajectories * args.steps / res["median_s"],
                "speedup": base["median_s"] / res["median_s"],
                "max_abs_diff": diff,
            }
        )

    env = benchlib.environment()
    print(
        f"\nbench-gp on {env['platform']} ({env['device_kind']}), jax {env['versions']['jax']}, "
        f"matmul precision {env['flags']['JAX_DEFAULT_MATMUL_PRECISION']}"
    )
    benchlib.print_table(
        rows,
        [
            ("case", "case", "s"),
            ("impl", "impl", "s"),
            ("shape", "shape", "s"),
            ("compile_s", "compile s", ".2f"),
            ("per_call_us", "time/call us", ".1f"),
            ("speedup", "x baseline", ".2f"),
            ("max_abs_diff", "max |diff|", ".1e"),
        ],
    )
    record = {
        "benchmark": "gp",
        "environment": env,
        "config": vars(args),
        "hyper_parameters": {"amplitude": AMP, "lengthscale": ELL, "noise": NOISE},
        "results": rows,
    }
    path = benchlib.write_json("gp", record, args.out, args.tag)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
