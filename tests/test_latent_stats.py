"""experiments.latent_stats on synthetic latents: known walks, an affine and a collapsed
latent, directory and tgz sources, bad input."""

import json
import tarfile

import numpy as np
import pytest

from experiments import latent_stats

T, E = 6, 2  # steps, episodes per kind (fixed goal, random)


def synthetic(collapsed=False):
    t = np.arange(T, dtype=np.float64)[:, None]
    xy = np.zeros((T, 2 * E, 2))
    xy[:, 0, 0] = 0.5 * t[:, 0]  # fixed-goal episode 0 walks 2.5 along x
    xy[:, 2, 1] = 2.0 * t[:, 0]  # random episode 0 walks 10 along y
    xy[:, 1] = [1.0, 1.0]  # the others stand still (episode 1 away from the origin)
    z = xy @ np.array([[2.0, 0.0], [1.0, -3.0]]) + np.array([0.5, 1.0])
    if collapsed:
        z = np.ones_like(z)
    g = z + np.array([3.0, 4.0])  # every subgoal 5 away
    return {"z": z, "subgoal": g, "xy": xy}


def test_stats_of_a_known_walk_and_an_affine_latent():
    row = latent_stats.stats(synthetic(), goal=np.array([3.0, 0.0]))
    assert row["walk_fixed"] == pytest.approx(2.5)
    assert row["walk_random"] == pytest.approx(10.0)
    assert row["r2_x"] == pytest.approx(1.0) and row["r2_y"] == pytest.approx(1.0)
    assert row["subgoal_gap"] == pytest.approx(5.0)
    # z = xy A + c, g = z + (3, 4): in x, y every subgoal lies (3, 4) A⁻¹ from the torso
    ahead = np.array([3.0, 4.0]) @ np.linalg.inv(np.array([[2.0, 0.0], [1.0, -3.0]]))
    assert row["subgoal_xy_ahead"] == pytest.approx(np.linalg.norm(ahead))
    fixed_xy = synthetic()["xy"][:, :E] + ahead  # the fixed-goal episodes' subgoals in x, y
    expected = np.median(np.linalg.norm(fixed_xy - [3.0, 0.0], axis=-1))
    assert row["subgoal_xy_goal"] == pytest.approx(expected)
    assert row["closest_goal"] == pytest.approx(0.5)  # episode 0 ends at (2.5, 0)
    # z0 = 2x + y + 0.5 runs from 0.5 to 10.5, z1 = 1 - 3y from -29 to 1
    assert row["z_span_0"] == pytest.approx(10.0)
    assert row["z_span_1"] == pytest.approx(30.0)


def test_block_shifts_tell_a_block_pushed_aside_from_one_pushed_into_the_goal():
    """Push's two outcomes on the fixed goal: the block pushed aside (|Δx| 4) or up into the
    goal's cell (Δy 4); medians over the fixed-goal episodes only, the first block only."""
    arrays = synthetic()
    blocks = np.zeros((T, 2 * E, 2, 2))
    blocks[:, :, 0] = [0.0, 4.0]  # the first block at its home (0, 4)
    blocks[-1, 0, 0] = [-4.0, 4.0]  # fixed episode 0: aside (x − 4)
    blocks[-1, 1, 0] = [0.0, 7.0]  # fixed episode 1: up (y + 3)
    blocks[-1, 2:, 0] = [9.0, 9.0]  # random episodes: ignored
    blocks[-1, :, 1] = [50.0, 50.0]  # a second block: ignored
    row = latent_stats.stats({**arrays, "block_xy": blocks}, goal=None)
    assert row["block_dx_fixed"] == pytest.approx(2.0)  # median of 4 and 0
    assert row["block_dy_fixed"] == pytest.approx(1.5)  # median of 0 and 3
    assert "block_dx_fixed" not in latent_stats.stats(arrays, goal=None)  # no blocks saved
    assert "block_dx_near_goal" not in row  # no goal, no near-goal segments
    with pytest.raises(ValueError, match=r"block_xy must be \[T, 2E, B, 2\]"):
        latent_stats.stats({**arrays, "block_xy": blocks[:, :1]}, goal=None)


def test_block_near_goal_is_where_the_block_stood_as_those_segments_started():
    """segments()'s fixed-goal episode starts segments at indices 1 and 3 (x, y (0.5, 0)
    and (4.5, 0)); the block is 3 aside at index 1, back home at 3, 9 up at the end."""
    arrays = segments()
    blocks = np.zeros((6, 2, 1, 2))
    blocks[1, 0, 0] = [-3.0, 0.0]
    blocks[-1, 0, 0] = [0.0, 9.0]
    blocks[:, 1, 0] = [7.0, 7.0]  # the random episode: ignored
    row = latent_stats.stats(
        {**arrays, "block_xy": blocks}, goal=np.array([0.5, 0.0]), k=2, near=1.0
    )
    assert (row["block_dx_near_goal"], row["block_dy_near_goal"]) == (3.0, 0.0)
    assert (row["block_dx_fixed"], row["block_dy_fixed"]) == (0.0, 9.0)  # the episode's end
    row = latent_stats.stats(
        {**arrays, "block_xy": blocks}, goal=np.array([0.5, 0.0]), k=2, near=5.0
    )
    assert row["block_dx_near_goal"] == pytest.approx(1.5)  # median of 3 and 0
    far = latent_stats.stats({**arrays, "block_xy": blocks}, goal=np.array([99.0, 0.0]), k=2)
    assert "block_dx_near_goal" not in far and far["segments_near_goal"] == 0


def test_successes_in_block_are_a_torso_inside_the_block_at_its_closest_approach():
    """Push's false success: four fixed-goal episodes, the goal (0, 8). Episode 0 reaches
    (0, 7.0) with the block in the goal's cell (0, 8): inside it; episode 1 reaches (0, 8)
    with the block aside at (2.5, 4): a solution; episode 2 stops at (0, 5.5), 2.5 short;
    episode 3 reaches (1.4, 7.5), 1.49 from the goal, 1.4 off the block's centre: inside."""
    steps, e = 4, 4
    xy = np.zeros((steps, 2 * e, 2))
    blocks = np.zeros((steps, 2 * e, 1, 2))
    blocks[:, :, 0] = [0.0, 8.0]
    blocks[1:, 1, 0] = [2.5, 4.0]  # episode 1's block pushed aside from its home (0, 4)
    blocks[0, :2, 0] = [0.0, 4.0]  # episode 0's pushed up from there, 4 in y: not aside
    blocks[:, e + 1, 0] = [5.0, 4.0]  # a random-goal episode's block, 5 aside: not counted
    blocks[0, e + 1, 0] = [0.0, 4.0]
    xy[-1, :e] = [[0.0, 7.0], [0.0, 8.0], [0.0, 5.5], [1.4, 7.5]]
    xy[-1, e:] = [0.0, 8.0]  # random-goal episodes: not counted
    arrays = {"z": xy, "subgoal": xy, "xy": xy, "block_xy": blocks}
    row = latent_stats.stats(arrays, goal=np.array([0.0, 8.0]))
    assert (row["successes_fixed"], row["successes_in_block"]) == (3, 2)
    # where the block ended: on the goal in episodes 0, 2 and 3, aside (x + 2.5) in 1
    assert (row["blocks_on_goal"], row["blocks_aside"]) == (3, 1)
    blocks[-1, 2, 0] = [0.0, 7.4]  # 0.6 short of the goal: no longer on it
    assert latent_stats.stats(arrays, goal=np.array([0.0, 8.0]))["blocks_on_goal"] == 2
    blocks[-1, 2, 0] = [0.0, 8.0]
    row = latent_stats.stats(arrays, goal=np.array([0.0, 8.0]), block_half=1.2)
    assert row["successes_in_block"] == 1  # episode 3's torso is now outside
    assert "successes_fixed" not in latent_stats.stats(arrays, goal=None)
    no_goal = latent_stats.stats(arrays, goal=None)
    assert "blocks_on_goal" not in no_goal and no_goal["blocks_aside"] == 1
    from envs.maze_env import SUCCESS_RADIUS

    assert latent_stats.SUCCESS_RADIUS == SUCCESS_RADIUS  # the module's JAX-free copy


def test_the_printed_table_has_every_rows_columns(tmp_path, capsys):
    """Snapshots without block_xy (an older command) before ones with it: the block columns
    are printed, with a dash where a row has none."""
    d = tmp_path / "latents"
    d.mkdir()
    np.savez(d / "step000000100_seed0.npz", **synthetic())
    blocks = np.zeros((T, 2 * E, 1, 2))
    np.savez(d / "step000000200_seed0.npz", **synthetic(), block_xy=blocks)
    assert latent_stats.main([str(d), "--k", "3"]) == 0
    header, first, second = capsys.readouterr().out.splitlines()[:3]
    assert header.split()[-3:] == ["block_dx_fixed", "block_dy_fixed", "blocks_aside"]
    assert first.split()[-3:] == ["–"] * 3 and second.split()[-3:] == ["0.00", "0.00", "0"]


def test_a_collapsed_latent_has_no_fit():
    row = latent_stats.stats(synthetic(collapsed=True), goal=None)
    assert row["z_span_0"] == 0.0 and row["r2_x"] == 0.0
    assert "closest_goal" not in row


def test_reads_a_directory_and_a_tgz_alike(tmp_path, capsys):
    d = tmp_path / "latents"
    d.mkdir()
    for step, seed in [(100, 0), (100, 1), (200, 0)]:
        np.savez(d / f"step{step:09d}_seed{seed}.npz", **synthetic())
    np.savez(d / "step000000300_seed0.tmp.npz", **synthetic())  # a killed run's leftover
    with tarfile.open(tmp_path / "latents.tgz", "w:gz") as tar:
        tar.add(d, arcname="latents")
    for source in (d, tmp_path / "latents.tgz"):
        out = tmp_path / f"{source.name}.json"
        assert latent_stats.main([str(source), "--goal", "3,0", "--out", str(out), "--k", "3"]) == 0
        rows = json.loads(out.read_text())["rows"]
        assert [(r["env_steps"], r["seed"]) for r in rows] == [(100, 0), (100, 1), (200, 0)]
        assert rows[2]["walk_random"] == pytest.approx(10.0)
    assert "walk_fixed" in capsys.readouterr().out


def test_bad_input_is_an_error(tmp_path, capsys):
    assert latent_stats.main([str(tmp_path / "missing")]) == 2
    for goal in ("1", "1,2,3", "nan,0"):
        assert latent_stats.main([str(tmp_path), "--goal", goal]) == 2
        assert "two numbers" in capsys.readouterr().err
    assert latent_stats.main([str(tmp_path), "--k", "0"]) == 2
    assert "--k 0 must be >= 1" in capsys.readouterr().err
    for flag in ("--near", "--block-half"):
        for value in ("0", "-1", "inf"):
            assert latent_stats.main([str(tmp_path), flag, value]) == 2
            assert f"{flag} {float(value)} must be a finite length > 0" in capsys.readouterr().err
    short = tmp_path.parent / f"{tmp_path.name}-short"  # not under tmp_path: rglob
    short.mkdir()
    np.savez(short / "step000000100_seed0.npz", **synthetic())  # T = 6
    assert latent_stats.main([str(short)]) == 2  # the default k = 50
    assert "--k 50 needs episodes of at least 100 steps" in capsys.readouterr().err
    assert latent_stats.main([str(short), "--k", "3"]) == 0
    (short / "file").write_text("")  # a file where a directory is needed
    for flag in ("--out", "--plot"):
        assert latent_stats.main([str(short), "--k", "3", flag, str(short / "file" / "x")]) == 2
        assert "cannot write the output" in capsys.readouterr().err
    assert latent_stats.main([str(tmp_path)]) == 2  # no npz
    assert "no step" in capsys.readouterr().err
    (tmp_path / "broken.tgz").write_bytes(b"not a tar archive")
    assert latent_stats.main([str(tmp_path / "broken.tgz")]) == 2
    assert "not readable latents" in capsys.readouterr().err
    flat = {k: v[..., :1] for k, v in synthetic().items()}  # a one-axis latent
    np.savez(tmp_path / "step000000100_seed0.npz", **flat)
    assert latent_stats.main([str(tmp_path)]) == 2
    assert "[T, 2E, 2]" in capsys.readouterr().err
    np.savez(tmp_path / "step000000001_seed0.npz", z=np.zeros((2, 2, 2)))  # no xy
    assert latent_stats.main([str(tmp_path)]) == 2
    assert "with z, subgoal and xy" in capsys.readouterr().err


def test_plot_draws_the_lowest_seeds_first_eval_goal_episode(tmp_path, monkeypatch):
    """--plot hands figures.plot_latents one row per step of episode 0 of every saved
    evaluation and seed (it picks the lowest seed itself) and writes the PNG."""
    from experiments import figures

    d = tmp_path / "latents"
    d.mkdir()

    def tagged(step, seed):  # each file's arrays its own
        return {k: v + 10 * seed + step / 100 for k, v in synthetic().items()}

    for step, seed in [(100, 1), (100, 0), (200, 0)]:
        np.savez(d / f"step{step:09d}_seed{seed}.npz", **tagged(step, seed))
    seen = {}
    real = figures.plot_latents

    def spy(rows, path):
        seen["rows"], seen["fig"] = rows, real(rows, path)
        return seen["fig"]

    monkeypatch.setattr(figures, "plot_latents", spy)
    png = tmp_path / "fig" / "latents.png"
    assert latent_stats.main([str(d), "--k", "3", "--plot", str(png), "--name", "antpush"]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = seen["rows"]
    assert len(rows) == 3 * T and {r["task"] for r in rows} == {"antpush"}
    for step, seed in [(100, 1), (100, 0), (200, 0)]:
        mine = [r for r in rows if (r["env_steps"], r["seed"]) == (step, seed)]
        ref = tagged(step, seed)
        assert [r["t"] for r in mine] == list(range(T))
        assert [r["x"] for r in mine] == pytest.approx(ref["xy"][:, 0, 0])
        assert [r["z1"] for r in mine] == pytest.approx(ref["z"][:, 0, 1])
        assert [r["g0"] for r in mine] == pytest.approx(ref["subgoal"][:, 0, 0])
    assert "seed 0" in seen["fig"]._suptitle.get_text()


def segments():
    """T = 6, k = 2, one episode of each kind. Episode 0's latent runs (t², 0) (index t: after
    step t), episode 1's (0, −t); x, y is half the latent. Segment j ≥ 1 (steps 2j..2j+1)
    holds g = z[2j − 1] + (3, 4) in episode 0 and z[2j − 1] + (0, 10) in episode 1; segment 0
    holds (100, 100), which no whole segment after the first may read."""
    t = np.arange(6.0)
    z = np.zeros((6, 2, 2))
    z[:, 0, 0] = t**2
    z[:, 1, 1] = -t
    g = np.full((6, 2, 2), 100.0)
    for j in (1, 2):
        g[2 * j : 2 * j + 2, 0] = z[2 * j - 1, 0] + [3.0, 4.0]
        g[2 * j : 2 * j + 2, 1] = z[2 * j - 1, 1] + [0.0, 10.0]
    return {"z": z, "subgoal": g, "xy": 0.5 * z}


def test_segments_compare_the_asked_subgoal_with_the_latents_travel():
    """Segments 1 and 2 start at indices 1, 3 and end at 3, 5. Episode 0 is asked 5 and its
    latent moves 8 then 16 along x, ending 1.40 and 8.60 farther from g; episode 1 is asked 10
    and moves 2 twice, ending 2 farther each time."""
    row = latent_stats.stats(segments(), goal=None, k=2)
    assert row["subgoal_asked"] == pytest.approx(7.5)  # median of 5, 5, 10, 10
    assert row["segment_travel"] == pytest.approx(5.0)  # of 8, 16, 2, 2
    assert row["segment_walk"] == pytest.approx(2.5)  # half of it
    assert row["segment_progress"] == pytest.approx(-2.0)  # of 5 - √41, 5 - √185, -2, -2
    only_first = {name: a[:, :1].repeat(2, axis=1) for name, a in segments().items()}
    row = latent_stats.stats(only_first, goal=None, k=2)
    assert row["segment_progress"] == pytest.approx(0.5 * ((5 - 41**0.5) + (5 - 185**0.5)))
    assert "subgoal_asked" not in latent_stats.stats(segments(), goal=None)
    with pytest.raises(ValueError, match="needs at least 8 steps"):
        latent_stats.stats(segments(), goal=None, k=4)


def test_near_goal_rows_take_the_fixed_goal_segments_that_start_near_it():
    """Fixed-goal episode 0's segments start at x, y (0.5, 0) and (4.5, 0); the random one's
    at (0, −0.5) and (0, −1.5), near the goal too but never counted."""
    goal = np.array([0.5, 0.0])
    row = latent_stats.stats(segments(), goal=goal, k=2, near=1.0)  # segment 1 only
    assert row["segments_near_goal"] == 1
    assert row["asked_near_goal"] == pytest.approx(5.0)
    assert row["progress_near_goal"] == pytest.approx(5 - 41**0.5)
    # x, y is half the latent, so the subgoal z[1] + (3, 4) lies at (0.5, 0) + (1.5, 2)
    assert row["subgoal_xy_goal_near_goal"] == pytest.approx(2.5)
    assert row["walk_near_goal"] == pytest.approx(4.0)  # x 0.5 → 4.5
    row = latent_stats.stats(segments(), goal=goal, k=2, near=5.0)  # both fixed segments
    assert row["segments_near_goal"] == 2
    assert row["progress_near_goal"] == pytest.approx(0.5 * ((5 - 41**0.5) + (5 - 185**0.5)))
    row = latent_stats.stats(segments(), goal=np.array([100.0, 100.0]), k=2)
    assert row["segments_near_goal"] == 0 and "progress_near_goal" not in row
    assert "segments_near_goal" not in latent_stats.stats(segments(), goal=None, k=2)


def test_first_walk_sees_the_walk_that_standing_segments_hide():
    """An ant that walks 0.8 a step for the first k − 1 steps and then stands: every later
    segment walks 0, the first one 0.8 (k − 1). A standing ant under x, y noise σ walks the
    Rayleigh median σ·√(2k·ln 2) per segment (the floor the docstring names)."""
    k, steps = 5, 20
    walk = 0.8 * np.minimum(np.arange(steps), k - 1)
    xy = np.zeros((steps, 4, 2))
    xy[:, :, 0] = walk[:, None]
    row = latent_stats.stats({"z": xy, "subgoal": xy, "xy": xy}, goal=None, k=k)
    assert row["segment_walk"] == 0.0
    assert row["first_walk"] == pytest.approx(0.8 * (k - 1))
    # the fixed-goal half (episodes [:E]) stands, the random half walks: each half its own
    xy[:, :2] = 0.0
    row = latent_stats.stats({"z": xy, "subgoal": xy, "xy": xy}, goal=None, k=k)
    assert (row["first_walk_fixed"], row["first_walk_random"]) == (0.0, pytest.approx(3.2))
    xy[:, 1, 0] = 0.1 * walk  # one fixed-goal episode walks a little: the fixed median moves
    row = latent_stats.stats({"z": xy, "subgoal": xy, "xy": xy}, goal=None, k=k)
    assert row["first_walk_fixed"] == pytest.approx(0.16)
    assert row["first_walk_random"] == pytest.approx(3.2)
    for episodes in (1, 3):  # no fixed / random halves to split: refused, not mis-split
        odd = xy[:, :episodes]
        with pytest.raises(ValueError, match="even number of episodes >= 2"):
            latent_stats.stats({"z": odd, "subgoal": odd, "xy": odd}, goal=None, k=k)
    sigma, rng = 0.1, np.random.default_rng(0)
    noise = np.cumsum(sigma * rng.standard_normal((steps, 2000, 2)), axis=0)
    row = latent_stats.stats({"z": noise, "subgoal": noise, "xy": noise}, goal=None, k=k)
    floor = sigma * np.sqrt(2 * k * np.log(2))
    assert row["segment_walk"] == pytest.approx(floor, rel=0.03)
    # the first segment has k - 1 noisy steps after xy[0]
    assert row["first_walk"] == pytest.approx(sigma * np.sqrt(2 * (k - 1) * np.log(2)), rel=0.05)
