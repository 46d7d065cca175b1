"""Diagnose an HLPS run from its saved evaluation latents: does the ant walk, does the latent
space keep the geometry, how far are the subgoals.

Reads ``runs/<run>/latents/step*_seed*.npz`` (or a ``latents.tgz`` that a GPU command brought
back) and prints one row per evaluation and seed; ``--out`` writes the rows as JSON. No JAX.

Per row, over the saved episodes (``[:E]`` on the fixed eval goal, ``[E:]`` random):

- ``walk_fixed`` / ``walk_random``: the largest distance of the torso x, y from where it
  stood after the first control step, in any episode (a low level that cannot walk stays
  below ≈ 1);
- ``closest_goal``: the closest approach to ``--goal`` in the fixed-goal episodes;
- ``z_span``: the extent of the online latents z along each axis;
- ``r2_x`` / ``r2_y``: R² of a linear fit of each latent axis on (x, y), 1 = the latent is
  an affine map of the position (no collapse);
- ``subgoal_gap``: the median ‖z − g‖ between the latent and the subgoal in force;
- ``subgoal_xy_ahead``: the same gap in x, y units: each subgoal mapped to x, y through the
  least-squares affine map from z to x, y on the same episodes, then the median ‖xy(g) − xy‖;
  with ``--goal``, ``subgoal_xy_goal``: the median ‖xy(g) − goal‖ over the fixed-goal
  episodes (where the high level asks the ant to go, against where it should). Meaningful
  where ``r2_x`` and ``r2_y`` are near 1; a subgoal beyond the visited region is an
  extrapolation. (On Push at 1.6 M the subgoals in force while the torso was at the goal's
  corridor lay at y 8.9–12.3, at or beyond the goal: thirty-seventh session; the block
  then most likely filled the corridor, thirty-eighth.)
- per segment of ``--k`` steps (50, the paper's k) after the first (step ``t`` of the arrays
  is the state after env step t, so segment j ≥ 1 starts from index jk − 1, where its
  subgoal was set, and ends at jk + k − 1; the first starts from the reset, which is not
  saved): ``subgoal_asked``, the median ‖g − z‖ at the segment's start (how far the high
  level asks the low level to go), ``segment_travel``, the median ‖z_end − z_start‖ (how far
  the latent moved in the segment's k steps), ``segment_walk``, the same for the torso x, y
  (how far the ant moved), and ``segment_progress``, the median of how much closer to g the
  segment ended (asked minus ‖g − z_end‖; ≤ 0: no progress). Subgoals out of reach show as
  ``subgoal_asked`` ≫ ``segment_travel``;
- with ``--goal``, the same over the fixed-goal segments that start within ``--near`` (3,
  twice the success radius) of the goal, where a policy that stalls short of it stands:
  ``segments_near_goal`` (how many), ``asked_near_goal``, ``progress_near_goal``,
  ``walk_near_goal`` (the torso's x, y travel) and ``subgoal_xy_goal_near_goal`` (the
  median x, y distance of their subgoals from the goal, through the affine map above),
  absent where there are none. (On Push at 1.61 M the high level there asked as far as
  anywhere, 21.0 against 20.2, its subgoals 4.0 from the goal and past the corridor's end
  wall, and the segments closed 0.15 of it, the torso walking 0.76, the noise floor's
  0.83; the U-maze's at 1.71 M asked 13.4 against 16.9, 2.0 from the goal:
  thirty-eighth session. 0b's block trace then showed the block in the goal's cell.)
- ``first_walk``: the median over episodes of ‖xy[k − 1] − xy[0]‖, how far the torso moved in
  the first segment (from the first saved state), the one segment of every episode that
  starts far from the goal. ``segment_walk`` pools every later segment, and once the ant has
  reached its goal or stalls at a wall those are the segments it stands in, so a median near
  the noise floor does not mean that it cannot walk: with ``xy_noise`` σ a standing ant's
  median walk over k steps is σ·√(2k·ln 2) (0.83 at σ 0.1, k 50), the median of a Rayleigh
  law of scale σ√k. In the 10 × 1 024 Push run with the cap (0f, docs/gpu-notes.md)
  ``segment_walk`` stayed at 0.8–1.2 while ``first_walk`` rose from 0.8 to 3.3 (means over
  seeds). ``first_walk_fixed`` and ``first_walk_random`` are the same median over the
  fixed-goal and the random-goal episodes alone. In a maze they can part: on the U-maze
  (0r) the fixed goal (0, 8) lies behind the wall of the start corridor, and at 301 k its
  first segment walked 1.8 where the random goals' walked 2.3 (means over seeds);
- with movable blocks (Push, Fall: the trainer saves ``block_xy`` ``[T, 2E, B, 2]``),
  ``block_dx_fixed`` and ``block_dy_fixed``: the medians over the fixed-goal episodes of
  how far the first block ended from where it stood after the first step, ``|Δx|`` and the
  signed ``Δy``. On Push (block at (0, 4), goal at (0, 8), cells of 4) the solution pushes
  it aside (``|Δx|`` ≈ 4); pushed +y (``Δy`` up to 4) it fills the goal's cell, the task's
  deceptive optimum: the torso then has no way past, and stays ≥ 2.25 from the goal unless
  it sinks into the 0.0002 kg block (0b, thirty-eighth session: 9 of 12 successes at
  201–502 k were that).
  With ``--goal``, ``block_dx_near_goal`` and ``block_dy_near_goal``: the same shift at the
  starts of the near-goal segments (above): where the block stood while the ant stalled;
  and ``successes_fixed``, the fixed-goal episodes whose closest approach is within the
  success radius 1.5 in x, y (on Push the logged ``success_eval_goal`` times E; Fall's
  success also tests the height, which the traces lack), with
  ``successes_in_block``, those where at that step the torso's centre lies inside the
  first block's x, y footprint (``--block-half``, 2: Push's and Fall's at scaling 4): a
  torso sunk into the 0.0002 kg block, not a solution (0b, thirty-eighth session: 9 of 12
  at 201–502 k). Also with ``--goal``, two counts of where the first block ended in the
  fixed-goal episodes: ``blocks_on_goal``, its centre within 0.5 of the goal in x and in y
  (on Push, from its home (0, 4): 3.5 < Δy < 4.5 and |Δx| < 0.5, pushed up into the goal's
  cell, the deceptive optimum); and, with or without ``--goal``, ``blocks_aside``, moved
  ``--block-half`` (2) or more sideways, the way a solution clears the corridor (0d′,
  fortieth session: 90 and 0 of 100 at 401 k).

``--plot latents.png`` also draws the latent-space figure of ``make figures`` (its
``plot_latents``) from these files: the lowest seed's first eval-goal episode at up to four
evaluations, z over time with the subgoals as stars and the x, y path as an inset.

Usage::

    python -m experiments.latent_stats results/.../latents.tgz --goal 0,8 --out stats.json \
        --plot results/.../latents.png --name "antpush · dense-n1024-upd1024"
"""

from __future__ import annotations

import argparse
import io
import json
import re
import sys
import tarfile
from pathlib import Path

import numpy as np

from experiments.paper import Run
from experiments.paper import episode_rows as rows_of

NAME = re.compile(r"step(\d+)_seed(\d+)\.npz$")
SUCCESS_RADIUS = 1.5  # envs.maze_env.SUCCESS_RADIUS (this module imports no JAX; tested equal)
NEAR_GOAL = 2 * SUCCESS_RADIUS  # the *_near_goal rows' radius
BLOCK_HALF = 2.0  # Push's and Fall's block half-size in x, y at scaling 4
BLOCK_ON_GOAL = 0.5  # blocks_on_goal: the block's centre this close to the goal in x and y


def load(source: Path) -> list[tuple[int, int, dict[str, np.ndarray]]]:
    """``(env_steps, seed, arrays)`` for every saved evaluation in a directory or a tgz."""
    out = []
    if source.is_dir():
        for path in sorted(source.rglob("step*_seed*.npz")):
            m = NAME.search(path.name)
            if not m:  # e.g. a step…_seed0.tmp.npz that a killed run left
                continue
            with np.load(path) as data:
                out.append((int(m[1]), int(m[2]), {k: data[k] for k in data.files}))
    else:
        with tarfile.open(source) as tar:
            for member in tar.getmembers():
                m = NAME.search(member.name)
                if m and member.isfile():
                    raw = io.BytesIO(tar.extractfile(member).read())
                    with np.load(raw) as data:
                        out.append((int(m[1]), int(m[2]), {k: data[k] for k in data.files}))
    return sorted(out, key=lambda r: (r[0], r[1]))


def affine_fit(source: np.ndarray, target: np.ndarray):
    """The least-squares affine map from ``source [..., p]`` to ``target [..., q]``, fitted in
    float64 over the flattened points: a function ``x [..., p] → [..., q]``."""

    def with_ones(x):
        flat = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
        return np.c_[flat, np.ones(len(flat))]

    flat_target = np.asarray(target, np.float64).reshape(-1, target.shape[-1])
    coef, *_ = np.linalg.lstsq(with_ones(source), flat_target, rcond=None)
    return lambda x: (with_ones(x) @ coef).reshape(*x.shape[:-1], coef.shape[1])


def r2_on_xy(z: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """R² ``[d]`` of a linear fit of each latent axis of ``z [..., d]`` on ``xy [..., 2]``
    (1: that axis is an affine map of the position; a constant axis, a collapse, gets 0)."""
    flat_z = np.asarray(z, np.float64).reshape(-1, z.shape[-1])
    fit = affine_fit(xy, z)(xy).reshape(flat_z.shape)
    resid = ((flat_z - fit) ** 2).sum(0)
    total = ((flat_z - flat_z.mean(0)) ** 2).sum(0)
    return np.where(total > 1e-12, 1.0 - resid / np.maximum(total, 1e-12), 0.0)


class EpisodesTooShort(ValueError):
    """The episodes hold no whole segment after the first for this ``k``."""

    def __init__(self, k: int, steps: int):
        super().__init__(f"k = {k} needs at least {2 * k} steps, got {steps}")
        self.steps = steps


def stats(
    arrays: dict[str, np.ndarray],
    goal: np.ndarray | None,
    k: int | None = None,
    near: float = NEAR_GOAL,
    block_half: float = BLOCK_HALF,
) -> dict[str, float]:
    """Diagnostics of one evaluation: ``z``, ``subgoal``, ``xy`` are ``[T, 2E, 2]``; ``k``
    the segment length for the per-segment rows (T ≥ 2k: one whole segment after the first;
    None: no segment rows); ``near`` the radius around ``goal`` of the ``*_near_goal`` rows;
    ``block_half`` the movable block's half-size in x, y (``successes_in_block``, and the
    sideways shift that counts as ``blocks_aside``)."""
    z, g, xy = arrays["z"], arrays["subgoal"], arrays["xy"]
    if z.ndim != 3 or z.shape[-1] != 2 or g.shape != z.shape or xy.shape != z.shape:
        raise ValueError(
            f"z, subgoal, xy must all be [T, 2E, 2]; got {z.shape}, {g.shape}, {xy.shape}"
        )
    if xy.shape[1] < 2 or xy.shape[1] % 2:
        raise ValueError(
            f"z, subgoal, xy need an even number of episodes >= 2 (E fixed-goal, then E "
            f"random-goal ones); got {xy.shape[1]}"
        )
    e = xy.shape[1] // 2
    walk = np.linalg.norm(xy - xy[:1], axis=-1)  # [T, 2E]
    flat_z = z.reshape(-1, z.shape[-1])
    r2 = r2_on_xy(z, xy)
    row = {
        "walk_fixed": float(walk[:, :e].max()),
        "walk_random": float(walk[:, e:].max()),
        "z_span_0": float(np.ptp(flat_z[:, 0])),
        "z_span_1": float(np.ptp(flat_z[:, 1])),
        "r2_x": float(r2[0]),
        "r2_y": float(r2[1]),
        "subgoal_gap": float(np.median(np.linalg.norm(z - g, axis=-1))),
    }
    g_xy = subgoals_in_xy(z, g, xy)
    goal_dist = None if goal is None else np.linalg.norm(xy[:, :e] - goal, axis=-1)  # [T, E]
    row["subgoal_xy_ahead"] = float(np.median(np.linalg.norm(g_xy - xy, axis=-1)))
    near_goal = None  # [S, E]: the fixed-goal segments that start near the goal
    if k is not None:
        ends = np.arange(2 * k - 1, z.shape[0], k)  # jk + k - 1 for whole segments j >= 1
        if not len(ends):
            raise EpisodesTooShort(k, z.shape[0])
        starts = ends - k  # jk - 1: the state where segment j's subgoal g[jk] was set
        z0, z1, g0 = z[starts], z[ends], g[starts + 1]  # [S, 2E, 2]
        asked = np.linalg.norm(g0 - z0, axis=-1)  # [S, 2E]
        walked = np.linalg.norm(xy[ends] - xy[starts], axis=-1)
        progress = asked - np.linalg.norm(g0 - z1, axis=-1)
        row["subgoal_asked"] = float(np.median(asked))
        row["segment_travel"] = float(np.median(np.linalg.norm(z1 - z0, axis=-1)))
        row["segment_walk"] = float(np.median(walked))
        row["segment_progress"] = float(np.median(progress))
        first = np.linalg.norm(xy[k - 1] - xy[0], axis=-1)  # [2E]
        row["first_walk"] = float(np.median(first))
        row["first_walk_fixed"] = float(np.median(first[:e]))
        row["first_walk_random"] = float(np.median(first[e:]))
        if goal is not None:  # the fixed-goal segments that start near the goal
            near_goal = goal_dist[starts] <= near  # [S, E]
            row["segments_near_goal"] = int(near_goal.sum())
            if near_goal.any():
                row["asked_near_goal"] = float(np.median(asked[:, :e][near_goal]))
                row["progress_near_goal"] = float(np.median(progress[:, :e][near_goal]))
                row["walk_near_goal"] = float(np.median(walked[:, :e][near_goal]))
                off_goal = np.linalg.norm(g_xy[starts + 1, :e] - goal, axis=-1)  # [S, E]
                row["subgoal_xy_goal_near_goal"] = float(np.median(off_goal[near_goal]))
    if "block_xy" in arrays:
        blocks = arrays["block_xy"]
        if blocks.ndim != 4 or blocks.shape[:2] != xy.shape[:2] or blocks.shape[-1] != 2:
            raise ValueError(
                f"block_xy must be [T, 2E, B, 2] with xy's T, 2E = {xy.shape[:2]}; "
                f"got {blocks.shape}"
            )
        if blocks.shape[2]:
            shift = blocks[-1, :e, 0] - blocks[0, :e, 0]  # [E, 2]: the first block
            row["block_dx_fixed"] = float(np.median(np.abs(shift[:, 0])))
            row["block_dy_fixed"] = float(np.median(shift[:, 1]))
            row["blocks_aside"] = int((np.abs(shift[:, 0]) >= block_half).sum())
            if goal is not None:  # successes with the torso's centre inside the block
                closest = np.argmin(goal_dist, axis=0)  # [E]
                won = goal_dist[closest, np.arange(e)] < SUCCESS_RADIUS
                gap = np.abs(xy[closest, np.arange(e)] - blocks[closest, np.arange(e), 0])
                inside = np.all(gap < block_half, axis=-1)  # [E]
                row["successes_fixed"] = int(won.sum())
                row["successes_in_block"] = int((won & inside).sum())
                end = blocks[-1, :e, 0]  # [E, 2]: where the first block ended
                on_goal = np.all(np.abs(end - goal) < BLOCK_ON_GOAL, axis=-1)
                row["blocks_on_goal"] = int(on_goal.sum())
            if near_goal is not None and near_goal.any():  # where it was as they started
                shift = blocks[starts, :e, 0] - blocks[0, :e, 0]  # [S, E, 2]
                row["block_dx_near_goal"] = float(np.median(np.abs(shift[..., 0][near_goal])))
                row["block_dy_near_goal"] = float(np.median(shift[..., 1][near_goal]))
    if goal is not None:
        row["closest_goal"] = float(goal_dist.min())
        row["subgoal_xy_goal"] = float(np.median(np.linalg.norm(g_xy[:, :e] - goal, axis=-1)))
    return row


def subgoals_in_xy(z: np.ndarray, g: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Subgoals ``g [..., d]`` in x, y ``[..., 2]``: the least-squares affine map from the
    latents ``z [..., d]`` to the positions ``xy [..., 2]`` of the same states, applied to g."""
    return affine_fit(z, xy)(g)


def episode_rows(loaded, name: str) -> list[dict]:
    """``figures.plot_latents``'s rows (``latents.csv`` columns) from :func:`load`'s output:
    per evaluation and seed, the first eval-goal episode, one row per step."""
    run = Run("latents", name, "eval goal", "hlps", {})
    return [
        row
        for steps, seed, a in loaded
        for row in rows_of(run, steps, seed, a["z"], a["subgoal"], a["xy"])
    ]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, help="a latents directory or a latents.tgz")
    parser.add_argument("--goal", default=None, help="the fixed eval goal x,y, e.g. 0,8")
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    parser.add_argument("--k", type=int, default=50, help="segment length (the paper's k)")
    parser.add_argument(
        "--near", type=float, default=NEAR_GOAL, help="radius of the *_near_goal rows"
    )
    parser.add_argument(
        "--block-half", type=float, default=BLOCK_HALF, help="the block's half-size in x, y"
    )
    parser.add_argument("--plot", type=Path, default=None, help="write the latent figure here")
    parser.add_argument("--name", default=None, help="the figure's run name (default: source)")
    args = parser.parse_args(argv)
    if not args.source.exists():
        print(f"error: {args.source} does not exist (a latents directory or .tgz)", file=sys.stderr)
        return 2
    if args.k < 1:
        print(f"error: --k {args.k} must be >= 1 (the segment length)", file=sys.stderr)
        return 2
    for flag, value in (("--near", args.near), ("--block-half", args.block_half)):
        if not np.isfinite(value) or value <= 0:
            print(f"error: {flag} {value} must be a finite length > 0", file=sys.stderr)
            return 2
    goal = None
    if args.goal is not None:
        try:
            goal = np.array([float(v) for v in args.goal.split(",")])
            if goal.shape != (2,) or not np.all(np.isfinite(goal)):
                raise ValueError(args.goal)
        except ValueError:
            print(f"error: --goal {args.goal!r} must be two numbers x,y", file=sys.stderr)
            return 2
    try:
        loaded = load(args.source)
        rows = [
            {
                "env_steps": steps,
                "seed": seed,
                **stats(arrays, goal, args.k, args.near, args.block_half),
            }
            for steps, seed, arrays in loaded
        ]
    except EpisodesTooShort as err:
        print(
            f"error: --k {args.k} needs episodes of at least {2 * args.k} steps (one whole "
            f"segment after the first); {args.source} has {err.steps}",
            file=sys.stderr,
        )
        return 2
    except (OSError, EOFError, tarfile.TarError, KeyError, ValueError) as err:
        print(
            f"error: {args.source}: not readable latents ({err}); allowed: a latents directory "
            "or .tgz of step*_seed*.npz files with z, subgoal and xy arrays",
            file=sys.stderr,
        )
        return 2
    if not rows:
        print(f"error: no step*_seed*.npz in {args.source}", file=sys.stderr)
        return 2
    keys = list(dict.fromkeys(k for row in rows for k in row))  # e.g. block_* in some rows
    print("  ".join(f"{k:>12}" for k in keys))
    for row in rows:
        cells = (
            f"{'–':>12}"
            if k not in row
            else f"{row[k]:>12}"
            if isinstance(row[k], int)
            else f"{row[k]:>12.2f}"
            for k in keys
        )
        print("  ".join(cells))
    try:
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(
                json.dumps({"source": str(args.source), "goal": args.goal, "rows": rows}, indent=1)
            )
        if args.plot is not None:
            from experiments.figures import plot_latents

            args.plot.parent.mkdir(parents=True, exist_ok=True)
            plot_latents(episode_rows(loaded, args.name or args.source.name), args.plot)
    except OSError as err:
        print(
            f"error: cannot write the output ({err}); allowed: a writable --out/--plot path",
            file=sys.stderr,
        )
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
