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

    With ``random_walk > 0`` (OUTPACE's exploration after success), a copy that has reached its
    curriculum goal goes on with a random-walk goal: its achieved position + U(-r, r)^2, clipped
    to the goal bounds and resampled every ``random_walk_every`` steps, until the episode ends.
    With anchors (:meth:`set_goals`; PIDCRL passes its candidates, as the reference did) the walk
    is centred on the anchor nearest the agent instead of on the agent; with
    ``resample_on_reach`` a walk goal is also resampled as soon as it is reached.

    Args:
        spec: the maze (its final goal is the initial curriculum goal, its distance threshold
            defines success).

    Keyword Args:
        goal_key: the desired-goal key.
        achieved_goal_key: the achieved-goal key.
        reward_key: the reward key (sparse: 1 on success).
        success_key: the success flag.
        random_walk: half-width ``r`` of the random-walk goals after success (0: none).
        random_walk_every: steps between two random-walk goals.
        resample_on_reach: also resample a random-walk goal when it is reached.
        seed: seed of the random-walk goals.
    """

    def __init__(self, spec: MazeSpec, *, goal_key="desired_goal", achieved_goal_key="achieved_goal",
                 reward_key="reward", success_key="is_success", random_walk: float = 0.0,
                 random_walk_every: int = 10, resample_on_reach: bool = False, seed: int = 0):
        super().__init__(in_keys=[], out_keys=[])
        if random_walk < 0 or random_walk_every <= 0:
            raise ValueError("random_walk must be >= 0 and random_walk_every > 0")
        self.spec = spec
        self.goal_key, self.achieved_goal_key = goal_key, achieved_goal_key
        self.reward_key, self.success_key = reward_key, success_key
        self.random_walk, self.random_walk_every = float(random_walk), int(random_walk_every)
        self.resample_on_reach = bool(resample_on_reach)
        self.generator = torch.Generator().manual_seed(seed)
        self.register_buffer("goals", torch.tensor(spec.goal, dtype=torch.float32))
        self.anchors: torch.Tensor | None = None  # [num_envs, n, 2] walk centres (NaN: none), or None
        self._walk_steps: torch.Tensor | None = None  # per copy: steps since success, -1 before it

    def set_goals(self, goals: torch.Tensor, anchors: torch.Tensor | None = None) -> None:
        """Goals ``[2]`` or ``[num_envs, 2]`` (one per env copy, in the order of the env's batch,
        a ``SerialEnv``'s ``[n, 1]`` included) for the next episodes, and optionally the points
        ``[num_envs, n, 2]`` (NaN rows ignored) their random walks after success centre on."""
        self.goals = torch.as_tensor(goals, dtype=torch.float32).clone()
        self.anchors = None if anchors is None else torch.as_tensor(anchors, dtype=torch.float32).clone()

    def goal_state(self) -> dict:
        """What a checkpoint keeps of the transform: the goals, the walk anchors and the state of
        the random-walk generator (:meth:`load_goal_state` restores it)."""
        return {"goals": self.goals.clone(), "anchors": self.anchors, "generator": self.generator.get_state()}

    def load_goal_state(self, state: dict) -> None:
        """Restores what :meth:`goal_state` returned."""
        self.set_goals(state["goals"], state.get("anchors"))
        self.generator.set_state(state["generator"])

    def _goals_for(self, like: torch.Tensor) -> torch.Tensor:
        goals = self.goals.to(like.device)
        if goals.dim() > 1 and goals.numel() == like.numel():  # [num_envs, 2] for a batch such as [2, 1]
            goals = goals.reshape(like.shape)
        return goals.expand_as(like).clone()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        current = tensordict_reset.get(self.goal_key)
        goals = self._goals_for(current)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones(current.shape[:-1], dtype=torch.bool, device=current.device)
        if reset is not None:
            mask = reset.reshape(current.shape[:-1])
            goals = torch.where(mask[..., None], goals, current)
        if self._walk_steps is None or self._walk_steps.shape != mask.shape:
            self._walk_steps = torch.full(mask.shape, -1, dtype=torch.long)
        self._walk_steps[mask.cpu()] = -1
        tensordict_reset.set(self.goal_key, goals)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        goal = tensordict.get(self.goal_key)
        achieved = next_tensordict.get(self.achieved_goal_key)
        dist = (achieved - goal).norm(dim=-1)
        success = dist <= self.spec.distance_threshold
        next_tensordict.set(self.success_key, success.reshape(next_tensordict.get(self.success_key).shape))
        reward = next_tensordict.get(self.reward_key)
        next_tensordict.set(self.reward_key, success.to(reward.dtype).reshape(reward.shape))
        next_tensordict.set(self.goal_key, self._next_goal(goal, achieved, success))
        return next_tensordict

    def _next_goal(self, goal: torch.Tensor, achieved: torch.Tensor, success: torch.Tensor) -> torch.Tensor:
        """The goal of the next step: the same, or a random-walk goal after success."""
        if self.random_walk == 0 or self._walk_steps is None:
            return goal.clone()
        walking = self._walk_steps >= 0
        self._walk_steps[walking] += 1
        self._walk_steps[~walking & success.cpu()] = 0
        resample = (self._walk_steps >= 0) & (self._walk_steps % self.random_walk_every == 0)
        if self.resample_on_reach:
            resample |= walking & success.cpu()
        if not resample.any():
            return goal.clone()
        noise = (torch.rand(achieved.shape, generator=self.generator) * 2 - 1) * self.random_walk
        walk = self.spec.clip_to_bounds(self._walk_centre(achieved.cpu()) + noise).to(goal.device)
        return torch.where(resample.to(goal.device)[..., None], walk, goal)

    def _walk_centre(self, achieved: torch.Tensor) -> torch.Tensor:
        """The anchor nearest each copy's position (the position itself without anchors)."""
        if self.anchors is None:
            return achieved
        anchors = self.anchors
        if anchors.dim() > 2 and anchors.shape[:-2].numel() == achieved.shape[:-1].numel():
            anchors = anchors.reshape(*achieved.shape[:-1], *anchors.shape[-2:])
        anchors = anchors.expand(*achieved.shape[:-1], *anchors.shape[-2:])
        dist = (anchors - achieved[..., None, :]).norm(dim=-1).nan_to_num(float("inf"))  # [..., n]
        nearest = anchors.gather(-2, dist.argmin(-1)[..., None, None].expand(*dist.shape[:-1], 1, 2))[..., 0, :]
        return torch.where(torch.isfinite(dist).any(-1)[..., None], nearest, achieved)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict
