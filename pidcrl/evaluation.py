"""Deterministic test rollouts on the final goal, and the success of collected training episodes."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["evaluate", "first_episode_mask", "episode_success"]


class _OnDevice(TensorDictModuleBase):
    """``policy`` run on ``device`` for an env on ``env_device``: inputs there, outputs back."""

    def __init__(self, policy, device: torch.device, env_device):
        super().__init__()
        self.policy, self.device, self.env_device = policy, device, env_device
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.policy(tensordict.select(*self.in_keys).to(self.device))
        return tensordict.update(out.select(*self.out_keys).to(self.env_device))


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """``[B, T]`` mask of the steps up to and including each row's first ``done``."""
    done = done.long()
    return (done.cumsum(-1) - done) == 0


def episode_success(batch: TensorDictBase) -> torch.Tensor:
    """Whether each episode of a collected batch reached its goal at some step: ``[B]`` for a
    batch of whole episodes ``[B, T]``; for a flat batch ``[N]`` (a replay buffer's view of it),
    one value per ``("collector", "traj_ids")``, in the order of the ids."""
    success = batch.get(("next", "is_success")).reshape(batch.shape)
    if batch.ndim > 1:
        return success.any(-1)
    if ("collector", "traj_ids") not in batch.keys(True):
        raise KeyError("episode_success needs a batch of whole episodes [B, T], or a flat batch with the "
                       "collector's ('collector', 'traj_ids'): keep that key when selecting keys")
    _, episode = batch.get(("collector", "traj_ids")).reshape(-1).unique(return_inverse=True)
    hits = torch.zeros(int(episode.max()) + 1).index_add_(0, episode, success.float())
    return hits > 0


@torch.no_grad()
def evaluate(env: EnvBase, policy, *, max_steps: int, policy_device=None) -> dict[str, float]:
    """Runs one deterministic episode in every copy of ``env`` (built with
    ``continuing_task=False``, so reaching the goal ends the episode). With ``policy_device``
    other than the env's, each step's inputs move there and the actions back.

    Returns:
        ``success_rate`` (fraction of copies that reached the goal), ``final_distance``
        (mean distance to the goal at each episode's end) and ``episode_length``.
    """
    if policy_device is not None and torch.device(policy_device) != torch.device(env.device or "cpu"):
        policy = _OnDevice(policy, torch.device(policy_device), env.device)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td: TensorDictBase = env.rollout(max_steps, policy, break_when_any_done=False, auto_reset=True)
    nxt = td["next"]
    mask = first_episode_mask(nxt["done"].squeeze(-1))
    success = (nxt["is_success"] & mask).any(-1)
    last = mask.sum(-1) - 1
    rows = torch.arange(len(last))
    final = (nxt["achieved_goal"][rows, last] - nxt["desired_goal"][rows, last]).norm(dim=-1)
    return {
        "success_rate": success.float().mean().item(),
        "final_distance": final.mean().item(),
        "episode_length": (last + 1).float().mean().item(),
    }
