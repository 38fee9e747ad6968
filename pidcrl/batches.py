"""The learner's batches: what the replay buffers keep of a transition, HER samples split into
SAC batches with the per-transition work done once for all of them, and the random-walk split.

Used by the training loop (:mod:`pidcrl.train`) and the benchmarks; it reads no run state.
"""

from __future__ import annotations

import torch

from pidcrl.objectives import AIMLoss

__all__ = ["STORED_KEYS", "sample_batches", "prepare_batch", "training_batches", "split_random_walk",
           "mark_success_terminal", "train_aim"]

# What the replay buffers keep of each transition (the policy's loc/scale/log-prob are dropped).
STORED_KEYS = [
    "observation", "achieved_goal", "desired_goal", "action",
    ("next", "observation"), ("next", "achieved_goal"), ("next", "desired_goal"), ("next", "reward"),
    ("next", "done"), ("next", "terminated"), ("next", "truncated"), ("next", "is_success"),
]


def sample_batches(buffer, n: int, batch_size: int, *, prepare=None, walk_buffer=None, walk_share: float = 0.0):
    """``n`` independent batches from one buffer call: one sample of ``n * batch_size``
    transitions, shuffled (HER relabels the head of a sample), passed through ``prepare``
    (``TensorDict -> TensorDict``, per-transition work done once for all ``n`` batches) and split.
    With a non-empty ``walk_buffer``, a ``walk_share`` of the transitions come from it instead
    (one sample of it, shuffled in with the rest)."""
    if n <= 0:
        return []
    k = int(round(n * batch_size * walk_share)) if walk_buffer is not None and len(walk_buffer) else 0
    big = buffer.sample(n * batch_size - k)
    if k:
        big = torch.cat([big, walk_buffer.sample(k)])
    big = big[torch.randperm(len(big), device=big.device)]
    if prepare is not None:
        big = prepare(big)
    return big.split(batch_size)


def training_batches(buffer, n: int, *, batch_size: int, aim_loss: AIMLoss, success_threshold: float | None = None,
                     walk_buffer=None, walk_share: float = 0.0):
    """The ``n`` SAC batches of one learner phase, each transition's reward and flags set once
    for all of them (the AIM potential does not change during the phase): the next goal set to
    the transition's goal (so a random-walk switch does not leak into the bootstrap), success
    marked terminal when ``success_threshold`` is given (:func:`mark_success_terminal`), and
    the AIM reward (:func:`prepare_batch`). ``walk_buffer`` and ``walk_share``: see
    :func:`sample_batches`."""

    def prepare(batch):
        return prepare_batch(batch, aim_loss=aim_loss, success_threshold=success_threshold)

    return sample_batches(buffer, n, batch_size, prepare=prepare, walk_buffer=walk_buffer, walk_share=walk_share)


def prepare_batch(batch, *, aim_loss: AIMLoss, success_threshold: float | None = None):
    """A sampled (HER-relabelled) batch made a SAC batch, in place: the next goal set to the
    transition's goal (so a random-walk switch does not leak into the bootstrap), success marked
    terminal when ``success_threshold`` is given (:func:`mark_success_terminal`), and the AIM
    reward written to ``("next", "reward")`` (:meth:`AIMLoss.reward`). Returns the batch."""
    batch.set_(("next", "desired_goal"), batch["desired_goal"])
    if success_threshold is not None:
        mark_success_terminal(batch, success_threshold)
    return aim_loss.reward(batch)


def split_random_walk(episodes):
    """Whole episodes ``[B, T]`` -> ``(curriculum, walk)`` transitions, each flat and in episode
    order: ``walk`` are the steps after success, whose goal is a random-walk goal (it differs
    from the episode's first goal). The last curriculum step before a walk is marked truncated
    (and done), so that each part stores whole segments and HER's future goals stay inside them."""
    goals = episodes["desired_goal"]
    walk = (goals != goals[:, :1]).any(-1)  # [B, T]
    end = ~walk & torch.cat([walk[:, 1:], torch.zeros_like(walk[:, :1])], 1)
    curriculum = episodes[~walk]  # boolean indexing copies: the input is left as it was
    cut = end[~walk]
    for key in (("next", "truncated"), ("next", "done")):
        curriculum[key][cut] = True
    return curriculum, episodes[walk]


def mark_success_terminal(batch, threshold: float) -> None:
    """Marks transitions that end within ``threshold`` of their (possibly relabelled) goal as
    terminal, in place: SAC's target then does not bootstrap past them (the reference's
    ``done_on_success``). The env's own ``terminated`` flag would be stale after relabelling."""
    success = (batch["next", "achieved_goal"] - batch["next", "desired_goal"]).norm(dim=-1, keepdim=True) <= threshold
    batch.set_(("next", "terminated"), success)
    batch.set_(("next", "done"), success | batch["next", "truncated"])


def train_aim(aim_loss: AIMLoss, aim_optim: torch.optim.Optimizer, buffer, *, updates: int, batch_size: int,
              check=None) -> None:
    """``updates`` steps of the AIM potential on batches of ``buffer`` (all sampled first), then
    its reward normalisation from them (:meth:`AIMLoss.update_reward_normalisation`).
    ``check(loss)``, when given, sees each loss before its backward pass (a finite-loss check)."""
    batches = [buffer.sample(batch_size) for _ in range(updates)]
    for batch in batches:
        aim_optim.zero_grad(set_to_none=True)
        loss = aim_loss(batch)["loss_aim"]
        if check is not None:
            check(loss.detach())
        loss.backward()
        aim_optim.step()
    if batches:
        aim_loss.update_reward_normalisation(torch.cat(batches))
