"""Adversarial intrinsic motivation (AIM): the potential f(s, g) and its loss.

AIM (Durugkar et al., 2021) learns a potential ``f(s, g)`` that increases towards the goal by
estimating the Wasserstein-1 distance between the agent's state distribution and the goal
distribution (paper Eq. 1). With the reference's semantics:

``L = mean f(s', g) - mean f(g + N(0, sigma^2), g) + lambda * mean(max(|f(s') - f(s)| - margin, 0)^2)``

Minimising it lowers ``f`` on visited states, raises it at the goal, and keeps ``f`` close to
1-Lipschitz along transitions (the penalty). SAC is trained on the normalised potential of the
next state, ``(f(s', g) - (max f + 0.1)) / (2 (std f + 0.1))``, where ``max f`` and ``std f``
are taken over the potential of the goal and policy states of the batches AIM was last trained
on (:meth:`AIMLoss.update_reward_normalisation`), as in the reference, and held fixed between
AIM updates.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.nn.common import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from pidcrl.mazes import MazeSpec
from pidcrl.networks import GoalConditionedMLP, position_scaler

__all__ = ["AIMLoss", "make_aim_potential"]


def make_aim_potential(spec: MazeSpec, *, hidden: tuple[int, ...] = (64, 64),
                       in_keys: tuple[NestedKey, NestedKey] = ("achieved_goal", "desired_goal"),
                       out_key: NestedKey = "aim_potential") -> TensorDictModule:
    """The AIM potential ``f(achieved_goal, desired_goal)`` as a ``TensorDictModule``.

    Both inputs are normalised by the maze's goal bounds inside the module.
    """
    net = GoalConditionedMLP(
        scalers=[position_scaler(spec), position_scaler(spec)], in_features=[2, 2], out_features=1, hidden=hidden
    )
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=[out_key])


class AIMLoss(LossModule):
    """Wasserstein loss with a Lipschitz penalty for the AIM potential.

    Args:
        potential_network: a module reading ``(achieved_goal, desired_goal)`` and writing the
            potential (see :func:`make_aim_potential`).

    Keyword Args:
        penalty_coef: lambda of the Lipschitz penalty (reference: 25 on U/N mazes, 50 on Spiral).
        margin: allowed change of f along one transition before the penalty engages.
        goal_noise_std: std of the noise added to goals for the "target" samples.
        reward_offset: the 0.1 of the reward normalisation.
        success_bonus: added to the reward of transitions that end within ``success_threshold``
            of the goal (0: the pure AIM reward of the reference).
        success_threshold: the task's success distance.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            achieved_goal: achieved goal at time t.
            next_achieved_goal: achieved goal at t + 1.
            desired_goal: the goal the transition was collected (or relabelled) for.
            potential: the potential network's output key.
            reward: where :meth:`reward` writes the AIM reward.
        """

        achieved_goal: NestedKey = "achieved_goal"
        next_achieved_goal: NestedKey = ("next", "achieved_goal")
        desired_goal: NestedKey = "desired_goal"
        potential: NestedKey = "aim_potential"
        reward: NestedKey = ("next", "reward")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    potential_network: TensorDictModule
    potential_network_params: TensorDict
    target_potential_network_params: TensorDict | None
    out_keys = ["loss_aim", "aim_wasserstein", "aim_penalty"]

    def __init__(self, potential_network: TensorDictModule, *, penalty_coef: float = 25.0, margin: float = 0.1,
                 goal_noise_std: float = 0.1, reward_offset: float = 0.1, success_bonus: float = 0.0,
                 success_threshold: float = 0.5):
        super().__init__()
        if penalty_coef < 0 or margin < 0 or goal_noise_std < 0:
            raise ValueError("penalty_coef, margin and goal_noise_std must be >= 0")
        self.convert_to_functional(potential_network, "potential_network", create_target_params=False)
        self.penalty_coef = penalty_coef
        self.margin = margin
        self.goal_noise_std = goal_noise_std
        self.reward_offset = reward_offset
        self.success_bonus = float(success_bonus)
        self.success_threshold = float(success_threshold)
        self.register_buffer("reward_loc", torch.zeros(()))
        self.register_buffer("reward_scale", torch.ones(()))

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.achieved_goal, k.next_achieved_goal, k.desired_goal]

    def potential(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        """``f(achieved_goal, desired_goal)`` with the current parameters; shape ``[..., 1]``."""
        net = self.potential_network
        with self.potential_network_params.to_module(net):
            return net.module(achieved_goal, desired_goal)

    def _goal_samples(self, g: torch.Tensor) -> torch.Tensor:
        return g + self.goal_noise_std * torch.randn_like(g)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Computes ``loss_aim`` (and its two parts, detached) on a batch of transitions."""
        k = self.tensor_keys
        s = tensordict.get(k.achieved_goal)
        s_next = tensordict.get(k.next_achieved_goal)
        g = tensordict.get(k.desired_goal)
        f = self.potential(torch.cat([s, s_next, self._goal_samples(g)]), torch.cat([g, g, g]))
        f_s, f_next, f_goal = f.split(len(s))
        wasserstein = f_next.mean() - f_goal.mean()
        penalty = ((f_s - f_next).abs() - self.margin).clamp_min(0).pow(2).mean()
        loss = wasserstein + self.penalty_coef * penalty
        return TensorDict(
            {"loss_aim": loss, "aim_wasserstein": wasserstein.detach(), "aim_penalty": penalty.detach()}, batch_size=[]
        )

    @torch.no_grad()
    def update_reward_normalisation(self, tensordict: TensorDictBase) -> None:
        """Sets ``max f`` and ``std f`` of the reward from the potential of the goal samples and
        the policy states of ``tensordict`` (the transitions AIM was just trained on)."""
        k = self.tensor_keys
        s, g = tensordict.get(k.achieved_goal), tensordict.get(k.desired_goal)
        f = self.potential(torch.cat([self._goal_samples(g), s]), torch.cat([g, g]))
        self.reward_loc.copy_(f.max() + self.reward_offset)
        self.reward_scale.copy_(f.std() + self.reward_offset)

    @torch.no_grad()
    def reward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the normalised AIM reward ``(f(s', g) - loc) / (2 scale)`` of each transition
        to ``tensor_keys.reward`` (``loc``, ``scale``: see :meth:`update_reward_normalisation`)."""
        k = self.tensor_keys
        s_next, g = tensordict.get(k.next_achieved_goal), tensordict.get(k.desired_goal)
        r = (self.potential(s_next, g) - self.reward_loc) / (2 * self.reward_scale)
        if self.success_bonus:
            r = r + self.success_bonus * ((s_next - g).norm(dim=-1, keepdim=True) <= self.success_threshold)
        tensordict.set(k.reward, r)
        return tensordict
