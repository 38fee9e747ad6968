"""``CurriculumGoal``: the curriculum's goal reaches the env through a transform."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from pidcrl.mazes import MazeSpec

__all__ = ["CurriculumGoal"]


class CurriculumGoal(Transform):
    """Sets each env copy's desired goal to its curriculum goal at reset, and recomputes the
    reward and ``is_success`` for that goal after every step.

    The goals are state of the transform: a training loop calls :meth:`set_goals` after each
    episode, and the next reset applies them. Use a collector with ``reset_at_each_iter=True``
    and one episode per copy per batch, so that every batch starts with the goals chosen after
    the previous one.

    Args:
        spec: the maze (its final goal is the initial curriculum goal, its distance threshold
            defines success).

    Keyword Args:
        goal_key: the desired-goal key.
        achieved_goal_key: the achieved-goal key.
        reward_key: the reward key (sparse: 1 on success).
        success_key: the success flag.
    """

    def __init__(self, spec: MazeSpec, *, goal_key="desired_goal", achieved_goal_key="achieved_goal",
                 reward_key="reward", success_key="is_success"):
        super().__init__(in_keys=[], out_keys=[])
        self.spec = spec
        self.goal_key, self.achieved_goal_key = goal_key, achieved_goal_key
        self.reward_key, self.success_key = reward_key, success_key
        self.register_buffer("goals", torch.tensor(spec.goal, dtype=torch.float32))

    def set_goals(self, goals: torch.Tensor) -> None:
        """Goals ``[2]`` or ``[num_envs, 2]`` for the next episodes."""
        self.goals = torch.as_tensor(goals, dtype=torch.float32).clone()

    def _goals_for(self, like: torch.Tensor) -> torch.Tensor:
        return self.goals.to(like.device).expand_as(like).clone()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        current = tensordict_reset.get(self.goal_key)
        goals = self._goals_for(current)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is not None:
            goals = torch.where(reset.reshape(*reset.shape[: current.ndim - 1], 1).expand_as(current), goals, current)
        tensordict_reset.set(self.goal_key, goals)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        goal = tensordict.get(self.goal_key)
        next_tensordict.set(self.goal_key, goal.clone())
        dist = (next_tensordict.get(self.achieved_goal_key) - goal).norm(dim=-1)
        success = dist <= self.spec.distance_threshold
        next_tensordict.set(self.success_key, success.reshape(next_tensordict.get(self.success_key).shape))
        reward = next_tensordict.get(self.reward_key)
        next_tensordict.set(self.reward_key, success.to(reward.dtype).reshape(reward.shape))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
