"""TorchRL environment factory for the point mazes."""

from __future__ import annotations

import torch
from torchrl.data import Unbounded
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    GymWrapper,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.gym_like import default_info_dict_reader

from pidcrl.envs.point_maze import PointMazeVectorEnv
from pidcrl.mazes import MazeSpec

__all__ = ["make_env", "OBS_KEYS"]

OBS_KEYS = ("observation", "achieved_goal", "desired_goal")


def make_env(
    maze: str | MazeSpec,
    *,
    num_envs: int = 1,
    continuing_task: bool = True,
    seed: int | None = None,
    device: str | torch.device = "cpu",
) -> TransformedEnv:
    """A batched TorchRL env of a point maze: ``GymWrapper`` + float32, step counter,
    episode reward and init tracker.

    The wrapped gymnasium env is the native :class:`~pidcrl.envs.PointMazeVectorEnv`, so
    ``num_envs`` copies step in one call (batch size ``[num_envs]``). Keys:
    ``observation`` (6), ``achieved_goal`` (2), ``desired_goal`` (2), ``is_success``,
    ``step_count``, ``episode_reward``, ``is_init``.

    Args:
        maze: registered maze name or spec.
        num_envs: number of copies stepped together.
        continuing_task: if ``False`` (evaluation), reaching the goal ends the episode.
        seed: seeds the env when given.
        device: device of the output tensors.
    """
    base = GymWrapper(
        PointMazeVectorEnv(maze, num_envs=num_envs, continuing_task=continuing_task),
        device=device,
    )
    base.set_info_dict_reader(
        default_info_dict_reader(
            ["is_success"],
            spec={"is_success": Unbounded(shape=(num_envs,), dtype=torch.bool, device=device)},
        )
    )
    env = TransformedEnv(
        base,
        Compose(
            DoubleToFloat(),
            StepCounter(),
            RewardSum(),
            InitTracker(),
        ),
    )
    if seed is not None:
        env.set_seed(seed)
    return env
