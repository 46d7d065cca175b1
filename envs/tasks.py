"""Per-task constants: layout, scaling, evaluation goal, episode length (paper §5.1 and
appendix "Environments"; LESSON's ``-v1`` registrations, scaling 4, for Maze, Push and Fall;
HESS's FourRooms at scaling 2)."""

from __future__ import annotations

import dataclasses

from envs import maze


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    name: str
    grid: tuple
    scaling: float
    eval_goal: tuple[float, ...]
    episode_length: int = 500
    description: str = ""

    @property
    def goal_dim(self) -> int:
        return len(self.eval_goal)


TASKS = {
    t.name: t
    for t in (
        TaskSpec("antmaze", maze.U_MAZE, 4.0, (0.0, 8.0), 500, "U-maze, 12x12"),
        TaskSpec("antmaze_large", maze.U_MAZE, 8.0, (0.0, 16.0), 500, "U-maze, 24x24"),
        TaskSpec("antpush", maze.PUSH, 4.0, (0.0, 8.0), 500, "push the block aside"),
        TaskSpec("antfall", maze.FALL, 4.0, (0.0, 12.0, 2.5), 500, "push the block into the chasm"),
        TaskSpec("antfourrooms", maze.FOUR_ROOMS, 2.0, (14.0, 14.0), 1000, "11x11 four rooms"),
        TaskSpec("ant", maze.OPEN, 4.0, (4.0, 4.0), 500, "the plain ant, no maze (a ceiling)"),
    )
}
