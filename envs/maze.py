"""Maze layouts as grids, cell ↔ world geometry, and the MJCF builder with fused walls.

Grid convention (rllab/HIRO/LESSON): ``grid[i][j]``, row i ↦ y and column j ↦ x; the cell
(i, j) is centred at ``((j − j_r)·S, (i − i_r)·S)`` where (i_r, j_r) is the robot cell ``r``,
so the robot starts at the origin. Codes: ``1`` wall, ``0`` free, ``"r"`` robot start,
``"g"`` fixed evaluation goal, ``-1`` chasm, ``"XY"``/``"YZ"`` movable blocks.

Speed (MJX checks every candidate geom pair every step and treats boxes as convex meshes):

- The complete outer border becomes four inward-facing **planes** (plane–capsule and
  plane–sphere tests are closed-form) instead of border boxes; a box border is kept only for a
  layout whose border has gaps.
- Interior wall cells are **fused into maximal rectangles**, one box each, in the world body.
- Only the ant geoms named by ``wall_contacts`` get the wall collision bit.
- Visual copies of every wall (fused boxes with collisions off) keep renders faithful.
"""

from __future__ import annotations

import dataclasses

import numpy as np

WALL, FREE, CHASM = 1, 0, -1
MAZE_HEIGHT = 0.5  # walls are MAZE_HEIGHT·S high (rllab)

# Collision bits: contype/conaffinity masks. BIT_BLOCK_CORE: a block's centre point and the
# static geoms it touches in the "point" representation of block contacts (blocks_xml).
BIT_FLOOR, BIT_WALL, BIT_BLOCK, BIT_PLATFORM, BIT_BLOCK_CORE = 1, 2, 4, 8, 16
BLOCK_CONTACTS = ("point", "box")
BLOCK_CORE_RADIUS = 0.01  # rounds the corners of the Minkowski-inflated geoms by this much
BLOCK_CORE_POINTS = 4  # coincident centre points: MJX's face-on-face box contact has four

U_MAZE = [
    [1, 1, 1, 1, 1],
    [1, "r", 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, "g", 0, 0, 1],
    [1, 1, 1, 1, 1],
]
PUSH = [
    [1, 1, 1, 1, 1],
    [1, 0, "r", 1, 1],
    [1, 0, "XY", 0, 1],
    [1, 1, "g", 1, 1],
    [1, 1, 1, 1, 1],
]
FALL = [
    [1, 1, 1, 1],
    [1, "r", 0, 1],
    [1, 0, "YZ", 1],
    [1, -1, -1, 1],
    [1, "g", 0, 1],
    [1, 1, 1, 1],
]
FOUR_ROOMS = [
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
    [1, 0, "r", 0, 0, 1, 0, 0, 0, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
    [1, 1, 0, 1, 1, 1, 1, 1, 0, 1, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1],
    [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1],
    [1, 0, 0, 0, 0, 1, 0, 0, 0, "g", 1],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
]
OPEN = [["r"]]  # the plain ant: no maze


@dataclasses.dataclass(frozen=True)
class Block:
    """A movable block: its cell, the axes it slides along, size factors and mass."""

    cell: tuple[int, int]
    axes: str  # e.g. "xy" or "yz"
    shrink: float
    height_scale: float
    mass: float


def find(grid, code) -> list[tuple[int, int]]:
    return [(i, j) for i, row in enumerate(grid) for j, c in enumerate(row) if c == code]


@dataclasses.dataclass(frozen=True)
class Maze:
    """A layout at a scaling S, with its derived geometry (host-side NumPy)."""

    grid: tuple
    scaling: float

    @classmethod
    def create(cls, grid, scaling: float) -> Maze:
        if len(find(grid, "r")) != 1:
            raise ValueError("a maze grid needs exactly one robot cell 'r'")
        if len({len(r) for r in grid}) != 1:
            raise ValueError("maze rows must all have the same length")
        return cls(grid=tuple(tuple(r) for r in grid), scaling=float(scaling))

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.grid), len(self.grid[0])

    @property
    def robot_cell(self) -> tuple[int, int]:
        return find(self.grid, "r")[0]

    def cell_center(self, i, j) -> np.ndarray:
        i_r, j_r = self.robot_cell
        return np.array([(j - j_r) * self.scaling, (i - i_r) * self.scaling])

    def mask(self, code) -> np.ndarray:
        return np.array([[c == code for c in row] for row in self.grid], dtype=bool)

    @property
    def walls(self) -> np.ndarray:
        return self.mask(WALL)

    @property
    def chasms(self) -> np.ndarray:
        return self.mask(CHASM)

    @property
    def elevated(self) -> bool:
        return bool(self.chasms.any())

    @property
    def height_offset(self) -> float:
        """Platform height for elevated mazes (Fall): MAZE_HEIGHT·S, else 0."""
        return MAZE_HEIGHT * self.scaling if self.elevated else 0.0

    @property
    def blocks(self) -> list[Block]:
        out = []
        for i, row in enumerate(self.grid):
            for j, c in enumerate(row):
                if isinstance(c, str) and c not in ("r", "g"):
                    axes = c.lower()
                    if "z" in axes:  # falling blocks: shrunk, heavier (rllab)
                        out.append(Block((i, j), axes, 0.99, 1.0, 0.001))
                    else:
                        out.append(Block((i, j), axes, 1.0, 1.0, 0.0002))
        return out

    @property
    def goal_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The interior bounding box (LESSON's goal space), exactly the interior cells."""
        n, m = self.shape
        if (n, m) == (1, 1):
            return np.array([-6.0, -6.0]), np.array([6.0, 6.0])
        low = self.cell_center(1, 1) - self.scaling / 2
        high = self.cell_center(n - 2, m - 2) + self.scaling / 2
        return low, high

    def sample_cells(self, allow_blocks: bool) -> np.ndarray:
        """``[K, 2]`` (i, j) of the interior cells where a goal (``allow_blocks``) or a start
        may lie: not a wall, not a chasm, and for starts not a block cell."""
        n, m = self.shape
        if (n, m) == (1, 1):
            return np.array([[0, 0]])
        cells = []
        for i in range(1, n - 1):
            for j in range(1, m - 1):
                c = self.grid[i][j]
                if c in (WALL, CHASM):
                    continue
                if not allow_blocks and isinstance(c, str) and c not in ("r", "g"):
                    continue
                cells.append((i, j))
        return np.array(cells)

    def border_is_complete(self) -> bool:
        w = self.walls
        return bool(w[0].all() and w[-1].all() and w[:, 0].all() and w[:, -1].all())


def fuse_rectangles(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Greedy cover of the True cells by disjoint maximal rectangles.

    Returns ``(i0, j0, i1, j1)`` inclusive corners, row-major from the top-left cell.
    """
    todo = mask.copy()
    rects = []
    n, m = mask.shape
    for i in range(n):
        for j in range(m):
            if not todo[i, j]:
                continue
            j1 = j
            while j1 + 1 < m and todo[i, j1 + 1]:
                j1 += 1
            i1 = i
            while i1 + 1 < n and todo[i1 + 1, j : j1 + 1].all():
                i1 += 1
            todo[i : i1 + 1, j : j1 + 1] = False
            rects.append((i, j, i1, j1))
    return rects


def _fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in np.atleast_1d(v))


def rect_box(maze: Maze, rect, z_low: float, z_high: float) -> tuple[np.ndarray, np.ndarray]:
    """World centre and half-size of the box covering a rectangle of cells between z bounds."""
    i0, j0, i1, j1 = rect
    c0, c1 = maze.cell_center(i0, j0), maze.cell_center(i1, j1)
    center = np.r_[(c0 + c1) / 2, (z_low + z_high) / 2]
    half = np.r_[(np.abs(c1 - c0) + maze.scaling) / 2, (z_high - z_low) / 2]
    return center, half


def collision_walls(maze: Maze) -> tuple[list, list]:
    """The colliding walls: ``(border, boxes)``. With a complete border its inner faces are
    four planes ``(name, point, inward normal)``; every other wall cell is covered by fused
    boxes ``(centre [3], half-size [3])``."""
    s, h0 = maze.scaling, maze.height_offset
    wall_top = h0 + MAZE_HEIGHT * s
    interior, border = maze.walls.copy(), []
    if maze.border_is_complete():
        interior[0, :] = interior[-1, :] = interior[:, 0] = interior[:, -1] = False
        low, high = maze.goal_box  # the interior faces of the border walls
        mid = (low + high) / 2
        zc = (h0 + wall_top) / 2
        border = [
            ("west", np.r_[low[0], mid[1], zc], np.r_[1.0, 0, 0]),
            ("east", np.r_[high[0], mid[1], zc], np.r_[-1.0, 0, 0]),
            ("south", np.r_[mid[0], low[1], zc], np.r_[0, 1.0, 0]),
            ("north", np.r_[mid[0], high[1], zc], np.r_[0, -1.0, 0]),
        ]
    boxes = [rect_box(maze, rect, h0, wall_top) for rect in fuse_rectangles(interior)]
    return border, boxes


def border_size(maze: Maze) -> float:
    low, high = maze.goal_box
    return float(max(high - low))


def platform_boxes(maze: Maze) -> list:
    """Elevated mazes: fused boxes ``(centre, half-size)`` under every non-chasm interior
    cell, from the floor to the platform height; else ``[]``."""
    if not maze.elevated:
        return []
    support = ~maze.chasms
    support[0, :] = support[-1, :] = support[:, 0] = support[:, -1] = False
    return [rect_box(maze, r, 0.0, maze.height_offset) for r in fuse_rectangles(support)]


def world_xml(maze: Maze) -> str:
    """MJCF ``<worldbody>`` children for the maze: floor, walls, platforms (static geoms)."""
    s, h0 = maze.scaling, maze.height_offset
    wall_top = h0 + MAZE_HEIGHT * s
    floor = _fmt(max(40.0, 3 * s * max(maze.shape)))
    lines = [
        f'<geom name="floor" type="plane" pos="0 0 0" size="{floor} {floor} 40" '
        f'conaffinity="{BIT_FLOOR}" contype="0" rgba="0.8 0.9 0.8 1" condim="3"/>'
    ]
    n, m = maze.shape
    if (n, m) == (1, 1):
        return "\n".join(lines)
    walls = maze.walls
    # Visual walls: every wall cell, fused, collisions off.
    for k, rect in enumerate(fuse_rectangles(walls)):
        c, hs = rect_box(maze, rect, h0, wall_top)
        lines.append(
            f'<geom name="wall_visual_{k}" type="box" pos="{_fmt(c)}" size="{_fmt(hs)}" '
            'contype="0" conaffinity="0" rgba="0.4 0.4 0.4 1" group="1"/>'
        )
    # Colliding walls.
    border, boxes = collision_walls(maze)
    for name, pos, normal in border:
        lines.append(
            f'<geom name="border_{name}" type="plane" pos="{_fmt(pos)}" zaxis="{_fmt(normal)}" '
            f'size="{_fmt(border_size(maze))} {_fmt(wall_top)} 0.1" contype="0" '
            f'conaffinity="{BIT_WALL}" rgba="0 0 0 0"/>'
        )
    for k, (c, hs) in enumerate(boxes):
        lines.append(
            f'<geom name="wall_{k}" type="box" pos="{_fmt(c)}" size="{_fmt(hs)}" contype="0" '
            f'conaffinity="{BIT_WALL}" rgba="0 0 0 0"/>'
        )
    if maze.elevated:
        # Platforms under every non-chasm interior cell; the ant stands on them.
        for k, (c, hs) in enumerate(platform_boxes(maze)):
            lines.append(
                f'<geom name="platform_{k}" type="box" pos="{_fmt(c)}" size="{_fmt(hs)}" '
                f'contype="0" conaffinity="{BIT_PLATFORM}" rgba="0.6 0.6 0.7 1"/>'
            )
        visual = ~maze.chasms
        for k, rect in enumerate(fuse_rectangles(visual)):
            c, hs = rect_box(maze, rect, 0.0, h0)
            lines.append(
                f'<geom name="platform_visual_{k}" type="box" pos="{_fmt(c)}" '
                f'size="{_fmt(hs * np.r_[1, 1, 0.999])}" contype="0" conaffinity="0" '
                'rgba="0.6 0.6 0.7 1" group="1"/>'
            )
    return "\n".join(lines)


def blocks_xml(maze: Maze, contacts: str = "point", impedance: float | None = None) -> str:
    """MJCF bodies for the movable blocks (slide joints along their axes), and in the
    ``"point"`` representation of their contacts the static geoms that carry them.

    A block only translates (slide joints, no rotation), and every geom it meets is a plane
    or an axis-aligned box. Its contact with a box of half-size ``w`` is then the contact of
    its centre point with the box inflated by the block's half-size ``h`` (the Minkowski sum
    of two axis-aligned boxes is the box of half-size ``w + h``): same distance, same normal,
    and, with no rotation, the same generalised force wherever on the face it acts. So in
    ``"point"`` spheres of radius ``r = BLOCK_CORE_RADIUS`` at the block's centre touch the
    walls and platforms inflated by ``h − r`` and the floor and border planes moved by
    ``h − r``: sphere–box and sphere–plane pairs, one contact each, instead of MJX's
    box–box (separating axes and face clipping) and plane–box routines. There are
    ``BLOCK_CORE_POINTS`` = 4 coincident spheres because a face resting on a face gives
    four contacts, and where the block cannot move along the normal (Push's floor) each
    contact's normal force, hence the friction, is set by the constraint regularisation,
    so the count matters. The corners are rounded by ``r``; the ant still touches the
    block's real box. ``"box"`` is
    the direct model (the block's box collides with everything). One block at most in
    ``"point"`` (blocks would not touch each other).

    ``impedance``: the solimp ``dmin = dmax`` of the ant's contacts with the block (its box
    takes priority over the ant's geoms); ``None`` leaves the model's default
    (envs.ant.Physics.block_impedance says why). The block's own contacts keep the default
    (a stiffer floor contact raises the light block's friction, see above): in ``"box"`` a
    massless twin of the box, ``block<k>_walls_geom``, carries them.
    """
    if contacts not in BLOCK_CONTACTS:
        raise ValueError(f"block_contacts {contacts!r}: allowed {BLOCK_CONTACTS}")
    if contacts == "point" and len(maze.blocks) > 1:
        raise ValueError('block_contacts="point" supports one movable block; use "box"')
    s, h0 = maze.scaling, maze.height_offset
    r = BLOCK_CORE_RADIUS
    out = []
    for k, b in enumerate(maze.blocks):
        center = maze.cell_center(*b.cell)
        half_z = MAZE_HEIGHT * s / 2 * b.height_scale
        pos = np.r_[center, h0 + half_z]
        half = np.r_[s / 2 * b.shrink, s / 2 * b.shrink, half_z]
        joints = []
        for axis in b.axes:
            vec = {"x": "1 0 0", "y": "0 1 0", "z": "0 0 1"}[axis]
            if "z" in b.axes:  # falling block: limited slides (rllab)
                rng = f"{-s:.6g} {s:.6g}" if axis != "z" else f"{-h0:.6g} 0"
                limit = f'limited="true" range="{rng}"'
            else:
                limit = 'limited="false"'
            joints.append(
                f'<joint name="block{k}_{axis}" type="slide" axis="{vec}" armature="0" '
                f'damping="0" margin="0.01" {limit}/>'
            )
        # Blocks touch the floor/platforms and, sliding in the plane, the walls; the ant
        # touches them.
        touches_walls = "z" not in b.axes
        contype = BIT_FLOOR | BIT_PLATFORM | (BIT_WALL if touches_walls else 0)
        core = ""
        if contacts == "point":
            contype = 0
            core = "".join(
                f'<geom name="block{k}_core_{i}" type="sphere" size="{r:.6g}" mass="0" '
                f'contype="{BIT_BLOCK_CORE}" conaffinity="0" rgba="0 0 0 0"/>'
                for i in range(BLOCK_CORE_POINTS)
            )
        stiff, walls = "", ""
        if impedance is not None:
            stiff = f'priority="1" solimp="{impedance:.6g} {impedance:.6g} 0.01" '
            if contype:  # "box": a massless twin carries the floor and wall contacts
                walls = (
                    f'<geom name="block{k}_walls_geom" type="box" size="{_fmt(half)}" '
                    f'mass="0" contype="{contype}" conaffinity="0" rgba="0 0 0 0"/>'
                )
                contype = 0
        out.append(
            f'<body name="block{k}" pos="{_fmt(pos)}">'
            + "".join(joints)
            + f'<geom name="block{k}_geom" type="box" size="{_fmt(half)}" mass="{b.mass:.6g}" '
            f'contype="{contype}" conaffinity="{BIT_BLOCK}" {stiff}rgba="0.9 0.5 0.1 1"/>'
            + walls
            + core
            + "</body>"
        )
        if contacts == "point":
            out += _core_contact_geoms(maze, half - r, touches_walls)
    return "\n".join(out)


def _core_contact_geoms(maze: Maze, grow: np.ndarray, touches_walls: bool) -> list[str]:
    """Static geoms that only a block's centre point touches: the floor raised, the border
    planes moved inward, and the wall and platform boxes inflated, each by ``grow`` (the
    block's half-size less the point's radius) along the geom's normal(s)."""
    hidden = f'contype="0" conaffinity="{BIT_BLOCK_CORE}" rgba="0 0 0 0" group="3"'
    lines = [
        f'<geom name="block_core_floor" type="plane" pos="0 0 {grow[2]:.6g}" size="40 40 40" '
        f"{hidden}/>"
    ]
    boxes = [("platform", c, hs) for c, hs in platform_boxes(maze)]
    if touches_walls:
        border, walls = collision_walls(maze)
        size = border_size(maze)
        for name, pos, normal in border:
            lines.append(
                f'<geom name="block_core_border_{name}" type="plane" '
                f'pos="{_fmt(pos + grow * normal)}" zaxis="{_fmt(normal)}" '
                f'size="{size:.6g} {size:.6g} 0.1" {hidden}/>'
            )
        boxes += [("wall", c, hs) for c, hs in walls]
    for k, (kind, c, hs) in enumerate(boxes):
        lines.append(
            f'<geom name="block_core_{kind}_{k}" type="box" pos="{_fmt(c)}" '
            f'size="{_fmt(hs + grow)}" {hidden}/>'
        )
    return lines
