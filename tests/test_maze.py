"""envs.maze and envs.ant: layouts, geometry, fused walls, and MJCF that MuJoCo's C engine loads."""

import jax
import mujoco
import numpy as np
import pytest

import envs
from envs import ant, maze
from envs.tasks import TASKS
from experiments import check_block_contacts


@pytest.mark.parametrize("name", list(TASKS))
def test_every_generated_mjcf_loads_in_the_c_engine(name):
    env_xml = ant.model_xml(maze.Maze.create(TASKS[name].grid, TASKS[name].scaling), ant.Physics())
    m = mujoco.MjModel.from_xml_string(env_xml)
    assert m.nu == 8 and m.opt.timestep == pytest.approx(0.02)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    assert [m.joint(m.actuator_trnid[a, 0]).name for a in range(8)] == list(ant.ACTUATOR_ORDER)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-16, 16]] * 8)
    ant_mass = sum(
        m.body_mass[b]
        for b in range(m.nbody)
        if not m.body(b).name.startswith(("block", "dof_pad"))
    )
    assert ant_mass == pytest.approx(0.9109, abs=2e-4)  # rllab ant, density 5
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))


def test_ant_kinematics_and_start_height():
    m = envs.make("antmaze").mj_model
    assert (m.nq, m.nv) == (15, 14)
    assert m.body("torso").pos[2] == pytest.approx(0.75)
    assert envs.make("antfall").mj_model.body("torso").pos[2] == pytest.approx(2.75)
    np.testing.assert_allclose(np.degrees(m.jnt_range[m.joint("ankle_1").id]), [30, 70])
    np.testing.assert_allclose(np.degrees(m.jnt_range[m.joint("ankle_2").id]), [-70, -30])
    assert m.geom("torso_geom").size[0] == pytest.approx(0.25)


def test_solimp_rule_for_movable_blocks():
    soft = envs.make("antmaze").mj_model
    stiff = envs.make("antpush").mj_model
    np.testing.assert_allclose(soft.geom("torso_geom").solimp[:3], [0.8, 0.8, 0.01])
    np.testing.assert_allclose(stiff.geom("torso_geom").solimp[:3], [0.995, 0.995, 0.01])


def test_cell_geometry_puts_the_robot_at_the_origin():
    mz = maze.Maze.create(maze.U_MAZE, 4.0)
    np.testing.assert_allclose(mz.cell_center(*mz.robot_cell), [0, 0])
    np.testing.assert_allclose(mz.cell_center(3, 1), [0, 8])  # the 'g' cell
    low, high = mz.goal_box
    np.testing.assert_allclose(low, [-2, -2])
    np.testing.assert_allclose(high, [10, 10])
    push = maze.Maze.create(maze.PUSH, 4.0)
    np.testing.assert_allclose(push.goal_box[0], [-6, -2])
    np.testing.assert_allclose(push.goal_box[1], [6, 10])
    np.testing.assert_allclose(push.cell_center(*push.blocks[0].cell), [0, 4])
    fall = maze.Maze.create(maze.FALL, 4.0)
    np.testing.assert_allclose(fall.goal_box[0], [-2, -2])
    np.testing.assert_allclose(fall.goal_box[1], [6, 14])
    assert fall.height_offset == 2.0 and fall.blocks[0].mass == pytest.approx(0.001)
    rooms = maze.Maze.create(maze.FOUR_ROOMS, 2.0)
    np.testing.assert_allclose(rooms.goal_box[0], [-3, -3])
    np.testing.assert_allclose(rooms.goal_box[1], [15, 15])


def test_fused_rectangles_cover_exactly_the_walls():
    rng = np.random.default_rng(0)
    for mask in [maze.Maze.create(maze.FOUR_ROOMS, 2).walls, rng.random((7, 9)) < 0.5]:
        cover = np.zeros(mask.shape, int)
        for i0, j0, i1, j1 in maze.fuse_rectangles(mask):
            cover[i0 : i1 + 1, j0 : j1 + 1] += 1
        np.testing.assert_array_equal(cover, mask.astype(int))  # exact, disjoint
    assert len(maze.fuse_rectangles(maze.Maze.create(maze.U_MAZE, 4).walls)) == 5


def test_collision_geoms_are_few_and_the_visual_walls_match_the_grid():
    m = envs.make("antmaze").mj_model
    names = [m.geom(g).name for g in range(m.ngeom)]
    colliding_walls = [n for n in names if n.startswith(("wall_", "border_")) and "visual" not in n]
    assert sorted(colliding_walls) == sorted(
        ["border_west", "border_east", "border_south", "border_north", "wall_0"]
    )
    # The inner wall of the U: cells (2,1)-(2,2) → x ∈ [-2, 6], y ∈ [2, 6] (scaling 4).
    inner = m.geom("wall_0")
    np.testing.assert_allclose(inner.pos[:2], [2, 4])
    np.testing.assert_allclose(inner.size[:2], [4, 2])
    visual_area = sum(
        4 * m.geom(g).size[0] * m.geom(g).size[1]
        for g in range(m.ngeom)
        if "wall_visual" in names[g]
    )
    assert visual_area == pytest.approx(18 * 16)  # 18 wall cells of 4 × 4


def test_wall_contacts_choose_which_ant_geoms_touch_walls_and_the_block():
    """The contact bits per ``wall_contacts`` on Push: "torso_feet" and "block_legs"
    (default) give the torso and four foot-tip spheres the walls; "block_legs" and "all"
    let every leg capsule touch the block, "all" the walls as well (no tips)."""

    def touching(option, bit):
        m = envs.make("antpush", wall_contacts=option).mj_model
        return {
            m.geom(g).name.split("_")[0]
            for g in range(m.ngeom)
            if m.geom_bodyid[g] and m.geom_contype[g] & bit and "block" not in m.geom(g).name
        }

    ant_parts = {"torso", "aux", "leg", "ankle"}
    assert touching("torso_feet", maze.BIT_WALL) == touching("torso_feet", maze.BIT_BLOCK)
    assert touching("torso_feet", maze.BIT_WALL) == {"torso", "tip"}
    assert touching("block_legs", maze.BIT_WALL) == {"torso", "tip"}
    assert touching("block_legs", maze.BIT_BLOCK) == ant_parts
    assert touching("all", maze.BIT_WALL) == touching("all", maze.BIT_BLOCK) == ant_parts

    # Without a block the default's leg bit meets nothing: every geom pair that MuJoCo's
    # contype/conaffinity filter lets collide on the U-maze is the same as with the tips
    # alone (its runs before the change keep their physics); on Push it is not.
    def colliding(task, option):
        m = envs.make(task, wall_contacts=option).mj_model
        t, a = m.geom_contype, m.geom_conaffinity
        return {
            (m.geom(i).name, m.geom(j).name)
            for i in range(m.ngeom)
            for j in range(i + 1, m.ngeom)
            if m.geom_bodyid[i] != m.geom_bodyid[j] and (t[i] & a[j] or t[j] & a[i])
        }

    for task in ("antmaze", "antfourrooms"):
        assert colliding(task, "torso_feet") == colliding(task, "block_legs")
    added = colliding("antpush", "block_legs") - colliding("antpush", "torso_feet")
    assert {b for _, b in added} == {"block0_geom"} and len(added) == 12  # 12 leg capsules


def test_block_impedance_sets_the_ant_contacts_only_in_both_block_models():
    """The block's box takes priority at ``block_impedance`` for the ant's contacts; its own
    floor and wall contacts keep the maze's 0.995 (the centre points in "point", a massless
    twin of the box in "box", which the ant cannot touch)."""
    for task, walls in (("antpush", maze.BIT_WALL), ("antfall", 0)):
        point = envs.make(task, block_impedance=0.9995).mj_model
        box = envs.make(task, block_contacts="box", block_impedance=0.9995).mj_model
        for m in (point, box):
            block = m.geom("block0_geom")
            assert block.priority == 1 and block.contype == 0
            np.testing.assert_allclose(block.solimp[:2], 0.9995)
        twin = box.geom("block0_walls_geom")
        assert twin.contype == maze.BIT_FLOOR | maze.BIT_PLATFORM | walls
        assert twin.conaffinity == 0 and twin.priority == 0
        np.testing.assert_allclose(twin.solimp[:2], 0.995)
        assert box.body_mass[box.body("block0").id] == point.body_mass[point.body("block0").id]
        np.testing.assert_allclose(point.geom("block0_core_0").solimp[:2], 0.995)


def test_bad_layouts_and_physics_are_rejected():
    with pytest.raises(ValueError, match="exactly one robot"):
        maze.Maze.create([[1, 0], [0, 1]], 4)
    with pytest.raises(ValueError, match="integrator 'verlet'"):
        ant.Physics(integrator="verlet")
    with pytest.raises(ValueError, match="wall_contacts"):
        ant.Physics(wall_contacts="legs")
    with pytest.raises(ValueError, match=r"block_impedance 0.9 applies to the mazes with a mov"):
        envs.make("antmaze", block_impedance=0.9)
    with pytest.raises(ValueError, match="frame_skip must be >= 1"):
        ant.Physics(frame_skip=0)
    with pytest.raises(ValueError, match=r"dof_padding 'on': allowed \('auto', 'always', 'none'\)"):
        ant.Physics(dof_padding="on")


def test_dof_padding_appends_one_inert_dof_that_changes_no_trajectory():
    """``dof_padding``: one extra DOF exactly where nv divides the GPU warp (Push and Fall,
    nv 16 → 17), under "auto" on GPUs only; in MuJoCo's C engine (float64) every other
    coordinate follows the unpadded model's trajectory to rounding, and the padding rests."""
    rule = [ant.padding_dofs(nv, "always", "cpu") for nv in (8, 14, 15, 16, 17, 32)]
    assert rule == [1, 0, 0, 1, 0, 1]
    assert [ant.padding_dofs(16, "auto", p) for p in ("gpu", "cuda", "rocm", "cpu", "tpu")] == [
        1,
        1,
        1,
        0,
        0,
    ]
    assert ant.padding_dofs(16, "none", "gpu") == 0
    with pytest.raises(ValueError, match="dof_padding 'on': allowed"):
        ant.padding_dofs(16, "on", "gpu")
    nvs = {t: [envs.make(t, dof_padding=p).mj_model.nv for p in ("always", "none")] for t in TASKS}
    assert nvs == {
        "ant": [14, 14],
        "antmaze": [14, 14],
        "antmaze_large": [14, 14],
        "antpush": [17, 16],
        "antfall": [17, 16],
        "antfourrooms": [14, 14],
    }
    on_gpu = jax.default_backend() in ant.GPU_PLATFORMS
    assert envs.make("antpush").mj_model.nv == (17 if on_gpu else 16)  # the default, "auto"
    for task in ("antpush", "antfall"):
        padded = envs.make(task, dof_padding="always").mj_model
        plain = envs.make(task, dof_padding="none").mj_model
        pad = padded.jnt_qposadr[padded.joint("dof_pad0").id]
        assert pad == 15 and padded.jnt_dofadr[padded.joint("dof_pad0").id] == 14  # after the ant
        rng = np.random.default_rng(1)
        ours, theirs = mujoco.MjData(padded), mujoco.MjData(plain)
        start = plain.qpos0 + np.r_[rng.uniform(-0.1, 0.1, 15), np.zeros(plain.nq - 15)]
        start[1] = 2.6 if task == "antpush" else 0.0  # Push: the torso against the block
        ours.qpos[:] = np.insert(start, pad, 0.0)
        theirs.qpos[:] = start
        theirs.qvel[:14] = 0.1 * rng.normal(size=14)
        ours.qvel[:] = np.insert(theirs.qvel, 14, 0.0)
        for _ in range(300):
            ours.ctrl[:] = theirs.ctrl[:] = rng.uniform(-16, 16, 8)
            mujoco.mj_step(padded, ours)
            mujoco.mj_step(plain, theirs)
        assert ours.qpos[pad] == 0.0 and ours.qvel[14] == 0.0
        assert np.abs(theirs.qpos[:15] - start[:15]).max() > 0.1  # the ant moved
        if task == "antpush":
            assert abs(theirs.qpos[-1] - start[-1]) > 0.1  # and pushed the block
        # float64: 1e-13 apart after 300 frames (the padding's zeros enter sums exactly)
        np.testing.assert_allclose(np.delete(ours.qpos, pad), theirs.qpos, rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.delete(ours.qvel, 14), theirs.qvel, rtol=0, atol=1e-10)


def _scripted_block_push(task, block_contacts, force, frames=800):
    """Block slide coordinates ``[frames, 2]`` in MuJoCo's C engine under an external force
    ``force(t) -> (fx, fy, fz)`` on the block (the ant idle at its start)."""
    m = envs.make(task, block_contacts=block_contacts).mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    body = m.body("block0").id
    axes = "xy" if task == "antpush" else "yz"
    adr = [m.jnt_qposadr[m.joint(f"block0_{a}").id] for a in axes]
    out = []
    for t in range(frames):
        d.xfrc_applied[body, :3] = force(t)
        mujoco.mj_step(m, d)
        out.append(d.qpos[adr].copy())
    return np.array(out)


BLOCK_PUSHES = {
    # Push: the block leaves its cell's corner junction along -x, then -y, then back up.
    "antpush": lambda t: (-0.5, 0, 0) if t < 200 else ((0, -0.5, 0) if t < 400 else (0.3, 0.5, 0)),
    # Fall: pushed along +y over the chasm to its slide limit (4 m). (In the C engine the
    # block stays hung at the chasm's edges, box and point alike; in MJX it drops:
    # test_maze_env.test_fall_block_drops_into_the_chasm_when_pushed.)
    "antfall": lambda t: (0, 1.0 if t < 300 else 0, 0),
}


@pytest.mark.parametrize("task", list(BLOCK_PUSHES))
def test_point_block_contacts_move_the_block_as_its_box_does(task):
    """The default block_contacts="point" (centre points against Minkowski-inflated walls,
    platforms and planes) against the block's own box, both in the C engine: same block
    path within 6 mm (Push) / 2.5 cm (Fall, over a 4 m slide that overshoots the slide limit
    and bounces back); the corners of the inflated geoms are rounded by BLOCK_CORE_RADIUS."""
    box = _scripted_block_push(task, "box", BLOCK_PUSHES[task])
    point = _scripted_block_push(task, "point", BLOCK_PUSHES[task])
    moved = np.abs(box - box[0]).max(0)
    assert moved.max() > (0.4 if task == "antpush" else 3.5)  # the block really travelled
    np.testing.assert_allclose(point, box, atol=6e-3 if task == "antpush" else 2.5e-2)
    assert np.abs(point - box).max() > 0  # two models, not the same one twice


def test_point_block_contacts_replace_box_pairs_with_sphere_pairs():
    """In "point" the block's box touches only the ant; four coincident centre spheres carry
    its wall, platform and floor contacts (MJX's face-on-face box contact has four points, and
    with no z motion (Push) the floor friction scales with the number of contacts)."""
    for task in ("antpush", "antfall"):
        m = envs.make(task).mj_model
        box = m.geom("block0_geom")
        assert box.contype[0] == 0 and box.conaffinity[0] == maze.BIT_BLOCK
        cores = [m.geom(f"block0_core_{i}") for i in range(maze.BLOCK_CORE_POINTS)]
        assert all(c.type[0] == mujoco.mjtGeom.mjGEOM_SPHERE for c in cores)
        names = [
            m.geom(i).name for i in range(m.ngeom) if m.geom_conaffinity[i] & maze.BIT_BLOCK_CORE
        ]
        assert "block_core_floor" in names
        half = box.size - maze.BLOCK_CORE_RADIUS
        if task == "antpush":
            assert {n for n in names if "border" in n} == {
                f"block_core_border_{s}" for s in ("west", "east", "south", "north")
            }
            wall = m.geom("wall_0")
            np.testing.assert_allclose(m.geom("block_core_wall_0").size, wall.size + half)
            np.testing.assert_allclose(m.geom("block_core_floor").pos[2], half[2])
        else:
            assert not any("wall" in n or "border" in n for n in names)  # Fall: no wall pairs
            np.testing.assert_allclose(
                m.geom("block_core_platform_0").size, m.geom("platform_0").size + half
            )
    with pytest.raises(ValueError, match=r"block_contacts 'mesh': allowed \('point', 'box'\)"):
        envs.make("antpush", block_contacts="mesh")


def test_point_block_contacts_refuse_two_blocks():
    """The centre points would not touch each other, so two blocks need "box"."""
    two = maze.Maze.create([[1, 1, 1, 1], [1, "r", "XY", 1], [1, "XY", 0, 1], [1, 1, 1, 1]], 4.0)
    with pytest.raises(ValueError, match=r'supports one movable block; use "box"'):
        maze.blocks_xml(two, "point")
    assert maze.blocks_xml(two, "box").count("<body") == 2


def _torso_against_the_raised_block(force, **options):
    """Push's deceptive end state (experiments.check_block_contacts' "press" scene): the
    block held in the goal's cell, the torso pushed +y for 30 s; the torso's y, the block's."""
    out = check_block_contacts.c_engine("press", force, **options)
    return out["torso_y"], out["block_y"]


def _torso_pushing_the_block_east(force, **options):
    """Push's solution move (the "push" scene): the torso west of the block in its home
    cell, pushed +x for 30 s; the block's x offset."""
    return check_block_contacts.c_engine("push", force, **options)["block_x"]


ORIGINAL_CONTACTS = {"wall_contacts": "all"}  # every ant geom touches walls and blocks
TIPS_ONLY = {"wall_contacts": "torso_feet"}  # the foot tips alone touch the block


def test_leg_contacts_with_the_block_reproduce_the_original_where_the_tips_alone_do_not():
    """Push's 0.0002 kg block gives way under soft contacts (solimp 0.995). With the torso
    and foot tips alone touching it ("torso_feet", this env's choice until the thirty-ninth
    session), a torso pressed with 10 N (1.1 × the ant's weight) or 20 N against the block
    held in the goal's cell sinks to within the success radius 1.5 of the goal (0, 8), which
    a policy found (0b, results/table1-gpu/README.md: 9 of 12 fixed-goal successes). The
    default "block_legs" (every leg capsule touches the block) stops it where the original's
    every-geom contacts do, and pushes the block as they do; the stiffer contact of the
    tips alone (block_impedance 0.9995) holds the torso out too, but slides the block
    differently (README "Choices")."""
    resting, _ = _torso_against_the_raised_block(0.0)
    assert resting < 5.75
    for force in (10.0, 20.0):
        legs, block_y = _torso_against_the_raised_block(force)
        original, _ = _torso_against_the_raised_block(force, **ORIGINAL_CONTACTS)
        tips, _ = _torso_against_the_raised_block(force, **TIPS_ONLY)
        stiff_tips, _ = _torso_against_the_raised_block(force, **TIPS_ONLY, block_impedance=0.9995)
        assert abs(block_y - 8.0) < 0.25  # the block stays in the cell
        assert abs(legs - original) < 0.02, (force, legs, original)
        assert 8.0 - tips < 1.5 < min(8.0 - legs, 8.0 - stiff_tips), (force, tips, legs)
    assert tips == pytest.approx(6.84, abs=0.05) and legs == pytest.approx(6.14, abs=0.05)
    for force, moved in ((5.0, 0.26), (8.0, 3.95)):
        legs = _torso_pushing_the_block_east(force)
        original = _torso_pushing_the_block_east(force, **ORIGINAL_CONTACTS)
        stiff_tips = _torso_pushing_the_block_east(force, **TIPS_ONLY, block_impedance=0.9995)
        assert legs == pytest.approx(moved, abs=0.05) and abs(legs - original) < 0.05
        assert abs(stiff_tips - original) > 0.5, (force, stiff_tips, original)
    with pytest.raises(ValueError, match=r"block_impedance must be in \[0.0001, 0.9999\]"):
        envs.make("antpush", block_impedance=1.0)
