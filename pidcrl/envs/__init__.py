"""Environments: the point mazes (gymnasium) and the TorchRL factory.

Importing this module registers ``pidcrl/<MazeName>-v0`` with gymnasium for every maze in
:data:`pidcrl.mazes.MAZES` (single env, and a native vector env for ``gym.make_vec``).
"""

from __future__ import annotations

import gymnasium as gym

from pidcrl.envs.point_maze import PointMazeEnv, PointMazeSim, PointMazeVectorEnv, goal_distance
from pidcrl.mazes import MAZES, MazeSpec

__all__ = ["PointMazeEnv", "PointMazeSim", "PointMazeVectorEnv", "goal_distance", "register_gym_envs", "env_id"]


def env_id(maze: str | MazeSpec) -> str:
    """The gymnasium id of a maze: ``"pidcrl/PointUMaze-v0"``."""
    name = maze.name if isinstance(maze, MazeSpec) else maze
    return f"pidcrl/{name}-v0"


def register_gym_envs() -> None:
    """Registers every maze of :data:`~pidcrl.mazes.MAZES` with gymnasium (idempotent)."""
    for name, spec in MAZES.items():
        eid = env_id(name)
        if eid in gym.registry:
            continue
        gym.register(
            id=eid,
            entry_point="pidcrl.envs.point_maze:PointMazeEnv",
            vector_entry_point="pidcrl.envs.point_maze:PointMazeVectorEnv",
            max_episode_steps=spec.horizon,
            kwargs={"maze": name},
        )


register_gym_envs()
