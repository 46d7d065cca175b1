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

# Collision bits: contype/conaffinity masks.
BIT_FLOOR, BIT_WALL, BIT_BLOCK, BIT_PLATFORM = 1, 2, 4, 8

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
    interior = walls.copy()
    if maze.border_is_complete():
        interior[0, :] = interior[-1, :] = interior[:, 0] = interior[:, -1] = False
        low, high = maze.goal_box  # the interior faces of the border walls
        mid = (low + high) / 2
        zc = (h0 + wall_top) / 2
        planes = [  # (name, position, z-axis = inward normal)
            ("west", (low[0], mid[1], zc), (1, 0, 0)),
            ("east", (high[0], mid[1], zc), (-1, 0, 0)),
            ("south", (mid[0], low[1], zc), (0, 1, 0)),
            ("north", (mid[0], high[1], zc), (0, -1, 0)),
        ]
        for name, pos, normal in planes:
            lines.append(
                f'<geom name="border_{name}" type="plane" pos="{_fmt(pos)}" zaxis="{_fmt(normal)}" '
                f'size="{_fmt(max(high - low))} {_fmt(wall_top)} 0.1" contype="0" '
                f'conaffinity="{BIT_WALL}" rgba="0 0 0 0"/>'
            )
    for k, rect in enumerate(fuse_rectangles(interior)):
        c, hs = rect_box(maze, rect, h0, wall_top)
        lines.append(
            f'<geom name="wall_{k}" type="box" pos="{_fmt(c)}" size="{_fmt(hs)}" contype="0" '
            f'conaffinity="{BIT_WALL}" rgba="0 0 0 0"/>'
        )
    if maze.elevated:
        # Platforms under every non-chasm interior cell; the ant stands on them.
        support = ~maze.chasms
        support[0, :] = support[-1, :] = support[:, 0] = support[:, -1] = False
        for k, rect in enumerate(fuse_rectangles(support)):
            c, hs = rect_box(maze, rect, 0.0, h0)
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


def blocks_xml(maze: Maze) -> str:
    """MJCF bodies for the movable blocks (slide joints along their axes)."""
    s, h0 = maze.scaling, maze.height_offset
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
        # Blocks touch the floor/platforms and the walls; the ant touches them.
        contype = BIT_FLOOR | BIT_PLATFORM | (BIT_WALL if "z" not in b.axes else 0)
        out.append(
            f'<body name="block{k}" pos="{_fmt(pos)}">'
            + "".join(joints)
            + f'<geom name="block{k}_geom" type="box" size="{_fmt(half)}" mass="{b.mass:.6g}" '
            f'contype="{contype}" conaffinity="{BIT_BLOCK}" rgba="0.9 0.5 0.1 1"/></body>'
        )
    return "\n".join(out)
