"""The curriculum interface: see each finished episode, return the next episode's goal."""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase

from pidcrl.evaluation import episode_success
from pidcrl.mazes import MazeSpec

__all__ = ["AgentNetworks", "Curriculum", "NoCurriculum", "episode_positions", "episode_outcomes", "free_space_goals",
           "uniform_goals"]


@dataclass
class AgentNetworks:
    """What a curriculum may read of the learner: the SAC loss (actor, twin Q and their
    parameters) and the AIM loss (the potential)."""

    sac_loss: Any
    aim_loss: Any


def episode_positions(episodes: TensorDictBase) -> torch.Tensor:
    """Achieved positions ``[B, T + 1, 2]`` of a batch of whole episodes ``[B, T]``:
    the start state followed by every next state."""
    first = episodes.get("achieved_goal")[..., :1, :]
    return torch.cat([first, episodes.get(("next", "achieved_goal"))], dim=-2)


def episode_outcomes(episodes: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """The curriculum goal ``[B, 2]`` of each of a batch of whole episodes ``[B, T]`` (its first
    desired goal, not a random-walk goal set after success) and whether it was reached ``[B]``
    (success at any step: the random walk only starts once the curriculum goal is reached)."""
    return episodes.get("desired_goal")[:, 0], episode_success(episodes)


def uniform_goals(spec: MazeSpec, n: int, *, generator: torch.Generator) -> torch.Tensor:
    """``n`` goals ``[n, 2]`` uniform in the maze's goal bounds (walls included)."""
    lo, hi = torch.tensor(spec.goal_low), torch.tensor(spec.goal_high)
    return lo + torch.rand(n, 2, generator=generator) * (hi - lo)


def free_space_goals(spec: MazeSpec, n: int, *, generator: torch.Generator) -> torch.Tensor:
    """``n`` goals ``[n, 2]`` uniform over the free space the agent's centre can reach (walls
    inflated by the agent's radius: :meth:`~pidcrl.mazes.MazeSpec.free_boxes`) inside the goal
    bounds: a box is drawn by its area, then a point in it."""
    boxes = torch.as_tensor(spec.free_boxes(margin=spec.agent_radius))
    lo, hi = torch.tensor(spec.goal_low, dtype=boxes.dtype), torch.tensor(spec.goal_high, dtype=boxes.dtype)
    low = torch.maximum(boxes[:, [0, 2]], lo)
    high = torch.minimum(boxes[:, [1, 3]], hi)
    area = (high - low).clamp_min(0).prod(-1)
    pick = torch.multinomial(area, n, replacement=True, generator=generator)
    u = torch.rand(n, 2, generator=generator, dtype=boxes.dtype)
    return (low[pick] + u * (high[pick] - low[pick])).float()


class Curriculum(abc.ABC):
    """A goal curriculum. A training loop calls :meth:`initial_goals` once, then
    :meth:`next_goals` after every batch of finished episodes.

    Args:
        spec: the maze.
        seed: seed of the curriculum's own random generator.
    """

    name: str = "curriculum"

    def __init__(self, spec: MazeSpec, *, seed: int = 0):
        self.spec = spec
        self.generator = torch.Generator().manual_seed(seed)

    @property
    def final_goal(self) -> torch.Tensor:
        return torch.tensor(self.spec.goal, dtype=torch.float32)

    def initial_goals(self, num_envs: int) -> torch.Tensor:
        """Goals ``[num_envs, 2]`` of the first episodes: the final goal (Algorithm 1, line 3)."""
        return self.final_goal.expand(num_envs, 2).clone()

    def prepare(self, episodes: TensorDictBase) -> Any:
        """The part of the next goals' work that reads no network of the agent, for a loop that
        runs it while the learner updates (``overlap_curriculum``); its result is passed to
        :meth:`next_goals` as ``prepared``. Default: nothing to prepare (``None``)."""
        return None

    @abc.abstractmethod
    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared: Any = None) -> torch.Tensor:
        """Goals ``[B, 2]`` for the next episodes, given the finished episodes ``[B, T]``
        (keys ``achieved_goal``, ``("next", "achieved_goal")``, ``desired_goal``, ...) and what
        :meth:`prepare` returned for them (``None`` when it was not called)."""

    def learn(self, batch: TensorDictBase, networks: AgentNetworks) -> dict[str, torch.Tensor]:
        """Called by the training loop with every SAC batch (its reward already the AIM reward,
        success marked terminal), right after the agent's update on it: for a curriculum that
        trains networks of its own on the agent's replay data (VDS's Q ensemble). Returns the
        losses to log (``train/<key>``). Default: nothing to learn (``{}``)."""
        return {}

    def walk_anchors(self) -> torch.Tensor | None:
        """Points ``[B, n, 2]`` (NaN: none) the random walk after success may centre on
        (``random_walk_anchor="candidates"``): PIDCRL's last candidates; ``None`` for others."""
        return None

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


class NoCurriculum(Curriculum):
    """Every episode aims at the final goal."""

    name = "none"

    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared: Any = None) -> torch.Tensor:
        return self.initial_goals(episodes.shape[0])
