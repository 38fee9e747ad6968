"""Environments: the point mazes (gymnasium) and the TorchRL factory.

Importing this module registers ``pidcrl/<MazeName>-v0`` with gymnasium for every maze in
:data:`pidcrl.mazes.MAZES` (single env, and a native vector env for ``gym.make_vec``), and for
every maze :func:`pidcrl.mazes.register_maze` adds afterwards (and removes the ids of a maze
:func:`pidcrl.mazes.unregister_maze` removes).
"""

from __future__ import annotations

import gymnasium as gym

from pidcrl.envs.point_maze import PointMazeEnv, PointMazeSim, PointMazeVectorEnv, goal_distance
from pidcrl.mazes import MAZES, ON_REGISTER, ON_UNREGISTER, MazeSpec

__all__ = ["PointMazeEnv", "PointMazeSim", "PointMazeVectorEnv", "goal_distance", "register_gym_env", "register_gym_envs",
           "unregister_gym_env", "env_id"]


def env_id(maze: str | MazeSpec) -> str:
    """The gymnasium id of a maze: ``"pidcrl/PointUMaze-v0"``."""
    name = maze.name if isinstance(maze, MazeSpec) else maze
    return f"pidcrl/{name}-v0"


def register_gym_env(spec: MazeSpec) -> None:
    """Registers ``pidcrl/<name>-v0`` for ``spec`` with gymnasium (again when its horizon changed)."""
    eid = env_id(spec)
    if eid in gym.registry:
        if gym.registry[eid].max_episode_steps == spec.horizon:
            return
        del gym.registry[eid]  # a maze re-registered with overwrite=True and another horizon
    gym.register(
        id=eid,
        entry_point="pidcrl.envs.point_maze:PointMazeEnv",
        vector_entry_point="pidcrl.envs.point_maze:PointMazeVectorEnv",
        max_episode_steps=spec.horizon,
        kwargs={"maze": spec.name},
    )


def unregister_gym_env(spec: MazeSpec) -> None:
    """Removes ``pidcrl/<name>-v0`` of ``spec`` from gymnasium's registry, if it is there."""
    gym.registry.pop(env_id(spec), None)


def register_gym_envs() -> None:
    """Registers every maze of :data:`~pidcrl.mazes.MAZES` with gymnasium (idempotent)."""
    for spec in MAZES.values():
        register_gym_env(spec)


register_gym_envs()
ON_REGISTER.append(register_gym_env)  # and every maze registered from now on
ON_UNREGISTER.append(unregister_gym_env)
