"""Goal-conditioned SAC on torchrl's ``SACLoss``, with HER and the AIM reward.

Factories in the style of torchrl's sota-implementations: :func:`make_sac_agent` builds the
actor, the twin Q-network, ``SACLoss``, the target updater and the optimisers;
:func:`make_her_replay_buffer` the ``HERReplayBuffer``; :func:`make_aim` the AIM potential, its
loss and a buffer of recent transitions to train it on.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.data import HERReplayBuffer, LazyTensorStorage
from torchrl.data.replay_buffers.her import _resolve_cursor
from torchrl.envs import EnvBase
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from pidcrl.hardware import cpu_has_bf16, cpu_model
from pidcrl.mazes import MazeSpec
from pidcrl.networks import BoundedLogStdNormalParams, GoalConditionedMLP, observation_scaler, position_scaler
from pidcrl.objectives import AIMLoss, FastActor, FastSACUpdate, make_aim_potential, sac_batch, sgd_alpha_step
from pidcrl.overrides import AT_LEAST_ONE, FINITE, NON_NEGATIVE, POSITIVE, UNIT, ConfigError, Range, check_numbers

__all__ = ["SACConfig", "AIMConfig", "SACAgent", "make_sac_agent", "make_her_replay_buffer", "make_aim", "success_reward"]


@dataclass
class SACConfig:
    """SAC settings. Defaults are the reference's (``shared/reference.md`` section 6), except the
    compact networks (2 x 256 instead of 3 x 512) and batch (256 instead of 512) that fit a
    2-core CPU (see ``docs/benchmarks.md``).

    The temperature follows the reference agent's: it starts at 0.3 and, with
    ``alpha_update="sgd"`` (the reference's "custom alpha update"), takes a plain gradient step
    on alpha itself, ``alpha -= alpha_lr * (entropy - target_entropy)``, clipped to
    ``[min_alpha, max_alpha]``. With the entropy about 2.7 nats above its target this lowers
    alpha by about 3e-5 per actor update, so alpha reaches ``min_alpha`` after about 20k env
    steps. ``alpha_update="adam"`` is torchrl's ``SACLoss`` temperature loss under Adam on
    log-alpha (at ``alpha_lr`` 1e-5 alpha only fell from 0.30 to 0.21 in 80k steps, and the
    greedy policy stood still short of the goal: ``docs/benchmarks.md`` section 3b).

    ``terminal_on_success`` (the reference's ``done_on_success`` with
    ``consider_done_true_in_critic``): a transition that ends within the success distance of
    its goal, recomputed after HER relabelling, does not bootstrap. The AIM reward is negative
    everywhere, so ending the episode at the goal is what makes reaching it worth more than
    hovering beside it.

    ``update``: ``"fast"`` runs :class:`pidcrl.objectives.FastSACUpdate`, the same update as
    ``"plain"`` (torchrl's ``SACLoss`` on the batch TensorDict) on the same parameters and
    optimisers, without TensorDicts on the hot path; with the same seed both give the same
    losses and parameters to float rounding (1.4-1.7x the plain update's updates/s at the
    default sizes, 1.1-1.3x at the paper's). ``bf16`` (fast update only) runs its
    hidden-to-hidden matmuls in bfloat16 with fp32 master weights and optimisers: on this CPU's
    AMX 1.1-1.4x the fp32 fast update at the default sizes and 1.9-2.5x at the paper's
    (``benchmarks/throughput.py``), with losses within 4e-4 relative of fp32
    (``tests/test_fast_sac.py``).
    """

    hidden: tuple[int, ...] = (256, 256)
    batch_size: int = 256
    lr: float = 1e-4
    gamma: float = 0.99
    tau: float = 0.01
    alpha_init: float = 0.3
    alpha_lr: float = 1e-5
    min_alpha: float = 1e-3
    max_alpha: float = 0.5
    target_entropy: float = -2.0
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    actor_update_every: int = 2
    utd_ratio: float = 1.0
    init_random_frames: int = 2000
    buffer_size: int = 500_000
    her_ratio: float = 0.8
    alpha_update: str = "sgd"
    terminal_on_success: bool = True
    update: str = "fast"
    bf16: bool = False

    def validate(self) -> "SACConfig":
        """Checks the choices a user can get wrong; raises :class:`ConfigError` naming the fix."""
        if self.update not in ("fast", "plain"):
            raise ConfigError(f"agent.update must be 'fast' or 'plain', got {self.update!r}")
        if self.bf16 and self.update != "fast":
            raise ConfigError("agent.bf16 needs the fast update: set agent.update=fast")
        if self.alpha_update not in ("sgd", "adam"):
            raise ConfigError(f"agent.alpha_update must be 'sgd' or 'adam', got {self.alpha_update!r}")
        check_numbers(self, "agent.", hidden=AT_LEAST_ONE, batch_size=AT_LEAST_ONE, lr=POSITIVE, gamma=UNIT,
                      tau=Range(0, 1, open_low=True), alpha_init=POSITIVE, alpha_lr=NON_NEGATIVE, min_alpha=POSITIVE,
                      max_alpha=POSITIVE, target_entropy=FINITE, log_std_min=FINITE, log_std_max=FINITE,
                      actor_update_every=AT_LEAST_ONE, utd_ratio=POSITIVE, init_random_frames=NON_NEGATIVE,
                      buffer_size=AT_LEAST_ONE, her_ratio=UNIT)
        if not self.min_alpha <= self.alpha_init <= self.max_alpha:
            raise ConfigError(f"agent.alpha_init={self.alpha_init} must lie in [agent.min_alpha, agent.max_alpha] = "
                              f"[{self.min_alpha}, {self.max_alpha}]; change one of them")
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(f"agent.log_std_min={self.log_std_min} must be below "
                              f"agent.log_std_max={self.log_std_max}")
        return self


@dataclass
class AIMConfig:
    """AIM settings (reference values, except ``her_strategy`` and ``updates``).

    ``updates``: the reference trains AIM 10 times every 1,000 steps. With 50 (still about 0.1 s
    per 1,000 steps), OUTPACE's greedy policy got out of the U maze's trap on 4 of 4 seeds
    (ending within 2.2 of the goal on 3), where with 10 it did on none of 3
    (``docs/benchmarks.md``).

    ``her_strategy`` relabels the goals AIM is trained on. With "future" goals, which always lie
    ahead on the trajectory, a goal-independent "progress" potential minimises the loss and
    the reward pulls every goal towards the same region; "random" goals (achieved states of any
    recent episode) make the potential peak at its goal (measured in ``docs/benchmarks.md``).

    ``success_bonus`` (default 0, the reference's pure AIM reward) is added to the reward of
    transitions that end within the success distance of their goal (after HER relabelling).
    Measured on PointUMaze: the AIM potential peaks at the goal but is flat around it (0.19 of
    f between the goal and 0.84 away, 0.025 of normalised reward per step), and OUTPACE's greedy
    policy stopped 0.84 short of the final goal on every test episode after 80k steps.
    """

    hidden: tuple[int, ...] = (64, 64)
    penalty_coef: float = 25.0
    margin: float = 0.1
    lr: float = 1e-4
    updates: int = 50
    every_frames: int = 1000
    batch_size: int = 512
    buffer_size: int = 10_000
    her_strategy: str = "random"
    success_bonus: float = 0.0

    def validate(self) -> "AIMConfig":
        """Checks the values a user can get wrong; raises :class:`ConfigError` naming the fix."""
        check_numbers(self, "aim.", hidden=AT_LEAST_ONE, penalty_coef=NON_NEGATIVE, margin=NON_NEGATIVE, lr=POSITIVE,
                      updates=NON_NEGATIVE, every_frames=AT_LEAST_ONE, batch_size=AT_LEAST_ONE,
                      buffer_size=AT_LEAST_ONE, success_bonus=NON_NEGATIVE)
        if self.her_strategy not in ("future", "final", "episode", "random"):
            raise ConfigError(f"aim.her_strategy must be future, final, episode or random, got {self.her_strategy!r}")
        return self


@dataclass
class SACAgent:
    """Everything one SAC learner holds.

    Its update runs torchrl's ``SACLoss`` (``update="plain"``) or
    :class:`~pidcrl.objectives.FastSACUpdate` (``"fast"``, the same losses on plain tensors): a
    change to the loss must be made on both paths;
    ``tests/test_fast_sac.py::test_fast_update_matches_sacloss`` fails when they disagree.
    """

    actor: ProbabilisticActor
    qvalue: ValueOperator
    loss: SACLoss
    target_updater: SoftUpdate
    optim_actor: torch.optim.Optimizer
    optim_critic: torch.optim.Optimizer
    optim_alpha: torch.optim.Optimizer
    config: SACConfig
    num_updates: int = field(default=0)
    fast: FastSACUpdate | None = field(default=None, repr=False)
    policy: TensorDictModuleBase | None = field(default=None, repr=False)
    """What acts (collection, evaluation): :class:`~pidcrl.objectives.FastActor` on the fast
    path, else :attr:`actor`. Both write the same actions from the same weights."""

    def __post_init__(self):
        if self.policy is None:
            self.policy = self.actor

    def update(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """One SAC update on a batch whose ``("next", "reward")`` is already the training reward.

        The critic is updated every call, the actor, temperature and target networks every
        ``actor_update_every`` calls (the reference's schedule). Runs :attr:`fast` when set
        (``config.update="fast"``), else torchrl's ``SACLoss`` on the batch TensorDict.
        """
        update_actor = self.num_updates % self.config.actor_update_every == 0
        self.num_updates += 1
        if self.fast is not None:
            tensors = sac_batch(batch)
            return self.fast.full_step(tensors) if update_actor else self.fast.critic_step(tensors)
        return self._plain_step(batch, update_actor)

    def _plain_step(self, batch: TensorDictBase, update_actor: bool) -> dict[str, torch.Tensor]:
        """:meth:`update` through torchrl's ``SACLoss`` on the batch TensorDict."""
        self.optim_critic.zero_grad(set_to_none=True)
        if not update_actor:
            # critic-only step: skip the actor and temperature losses altogether
            loss_q, _ = self.loss.qvalue_v2_loss(batch)
            loss_q.backward()
            self.optim_critic.step()
            return {"loss_qvalue": loss_q.detach()}
        losses = self.loss(batch)
        self.optim_actor.zero_grad(set_to_none=True)
        cfg = self.config
        if cfg.alpha_update == "adam":
            self.optim_alpha.zero_grad(set_to_none=True)
            (losses["loss_qvalue"] + losses["loss_actor"] + losses["loss_alpha"]).backward()
            self.optim_alpha.step()
        else:
            (losses["loss_qvalue"] + losses["loss_actor"]).backward()
            sgd_alpha_step(self.loss.log_alpha, losses["entropy"], lr=cfg.alpha_lr, target_entropy=cfg.target_entropy,
                           min_alpha=cfg.min_alpha, max_alpha=cfg.max_alpha)
        self.optim_critic.step()
        self.optim_actor.step()
        self.target_updater.step()
        return {k: losses[k].detach() for k in ("loss_qvalue", "loss_actor", "alpha", "entropy")}


def make_sac_agent(env: EnvBase, spec: MazeSpec, config: SACConfig | None = None, *, device=None) -> SACAgent:
    """Builds actor, twin Q, ``SACLoss``, soft target updates and optimisers for a maze env.

    ``device`` (default: the CPU) holds the networks, the loss and the optimisers' state. The
    fast update path is CPU-only: elsewhere the agent takes torchrl's ``SACLoss`` path (the same
    update; fused Adam either way) and says so once.
    """
    cfg = (config or SACConfig()).validate()
    device = torch.device("cpu" if device is None else device)
    if device.type != "cpu" and cfg.update == "fast":
        _notice_plain_off_cpu(str(device), cfg.bf16)
    act_dim = env.action_spec.shape[-1]
    obs_s, goal_s = observation_scaler(spec), position_scaler(spec)
    actor_net = _ActorNet(
        GoalConditionedMLP(scalers=[obs_s, goal_s], in_features=[6, 2], out_features=2 * act_dim, hidden=cfg.hidden),
        BoundedLogStdNormalParams(log_std_min=cfg.log_std_min, log_std_max=cfg.log_std_max),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation", "desired_goal"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=env.full_action_spec_unbatched["action"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )
    q_net = GoalConditionedMLP(
        scalers=[observation_scaler(spec), position_scaler(spec), None], in_features=[6, 2, act_dim], out_features=1,
        hidden=cfg.hidden,
    )
    qvalue = ValueOperator(q_net, in_keys=["observation", "desired_goal", "action"])
    actor.to(device), qvalue.to(device)  # SACLoss puts its own tensors where the networks are
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=cfg.alpha_init,
        min_alpha=cfg.min_alpha,
        max_alpha=cfg.max_alpha,
        target_entropy=cfg.target_entropy,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    target_updater = SoftUpdate(loss, tau=cfg.tau)
    critic_params = list(loss.qvalue_network_params.flatten_keys().values())
    actor_params = list(loss.actor_network_params.flatten_keys().values())
    agent = SACAgent(
        actor=actor,
        qvalue=qvalue,
        loss=loss,
        target_updater=target_updater,
        optim_actor=torch.optim.Adam(actor_params, lr=cfg.lr, fused=True),
        optim_critic=torch.optim.Adam(critic_params, lr=cfg.lr, fused=True),
        optim_alpha=torch.optim.Adam([loss.log_alpha], lr=cfg.alpha_lr),
        config=cfg,
    )
    if cfg.bf16 and device.type == "cpu" and not cpu_has_bf16():
        _warn_emulated_bf16()
    if cfg.update == "fast" and device.type == "cpu":
        agent.fast = FastSACUpdate(
            loss, optim_actor=agent.optim_actor, optim_critic=agent.optim_critic, optim_alpha=agent.optim_alpha,
            target_updater=target_updater, alpha_update=cfg.alpha_update, alpha_lr=cfg.alpha_lr,
            min_alpha=cfg.min_alpha, max_alpha=cfg.max_alpha, bf16=cfg.bf16,
        )
        agent.policy = FastActor(loss)
    return agent


@functools.cache
def _notice_plain_off_cpu(device: str, bf16: bool) -> None:
    """Once per process and device: the fast path is not used off the CPU."""
    warnings.warn(f"agent.update=fast runs on the CPU only: on {device} the agent takes torchrl's SACLoss path (the "
                  "same update)" + (", in fp32 (agent.bf16 is a fast-path option)" if bf16 else "")
                  + "; set agent.update=plain to silence this", RuntimeWarning, stacklevel=3)


@functools.cache
def _warn_emulated_bf16() -> None:
    """Once per process: bf16 asked for on a CPU that only emulates it."""
    warnings.warn(f"agent.bf16=true on a CPU without native bf16 ({cpu_model()}: no amx_bf16 or avx512_bf16 in "
                  "/proc/cpuinfo): bf16 is emulated there and measured slower than fp32 (0.3-0.6x); set "
                  "agent.bf16=false", RuntimeWarning, stacklevel=3)


class _ActorNet(torch.nn.Module):
    """``(observation, goal) -> (loc, scale)``: the MLP, then the bounded log-std head."""

    def __init__(self, mlp: GoalConditionedMLP, head: BoundedLogStdNormalParams):
        super().__init__()
        self.mlp, self.head = mlp, head

    def forward(self, *inputs):
        return self.head(self.mlp(*inputs))


def success_reward(spec: MazeSpec):
    """The env's sparse reward as a function of a transition TensorDict (for HER relabelling)."""

    def reward_fn(td: TensorDictBase) -> torch.Tensor:
        d = (td.get(("next", "achieved_goal")) - td.get(("next", "desired_goal"))).norm(dim=-1, keepdim=True)
        return (d <= spec.distance_threshold).to(torch.float32)

    return reward_fn


class _HERReplayBuffer(HERReplayBuffer):
    """torchrl 0.15's ``HERReplayBuffer`` with its episode cache keyed on an int cursor.

    Once the storage wraps, its last cursor is a tensor, and the stock buffer's cache-key
    comparison raises "Boolean value of Tensor with more than one value is ambiguous".
    """

    def _storage_cache_key(self, storage):
        n, cursor, full = super()._storage_cache_key(storage)
        return n, _resolve_cursor(cursor), full


def make_her_replay_buffer(spec: MazeSpec, config: SACConfig | None = None, *, capacity: int | None = None,
                           strategy: str = "future", batch_size: int | None = None, device=None) -> HERReplayBuffer:
    """A 1-D ``HERReplayBuffer`` relabelling with the next achieved goals ("future" by default).

    Extend it with whole episodes (``data.reshape(-1)`` of a ``[num_envs, horizon]`` batch) and
    sample with an explicit size (``rb.sample(n)``, or :func:`pidcrl.train.sample_batches`), or
    give it a ``batch_size`` for ``rb.sample()`` (what torchrl's ``ReplayBufferTrainer`` calls).
    ``capacity`` defaults to the SAC config's buffer size. ``device``: where the storage lives
    (and so where sampling and relabelling run); an extend from the CPU moves the batch once.
    """
    cfg = config or SACConfig()
    return _HERReplayBuffer(
        success_reward(spec),
        her_ratio=cfg.her_ratio,
        strategy=strategy,
        achieved_goal_key=("next", "achieved_goal"),
        storage=LazyTensorStorage(capacity or cfg.buffer_size, device="cpu" if device is None else device),
        batch_size=batch_size,
    )


def make_aim(spec: MazeSpec, config: AIMConfig | None = None, sac_config: SACConfig | None = None, *, device=None
             ) -> tuple[AIMLoss, torch.optim.Optimizer, HERReplayBuffer]:
    """The AIM loss (with its potential), its optimiser and a HER buffer of recent transitions.

    AIM is trained on relabelled goals too (``config.her_strategy``), so that the reward it
    gives SAC's relabelled batches comes from goals it has seen. ``device``: where the potential
    and its buffer live (default: the CPU).
    """
    cfg = (config or AIMConfig()).validate()
    device = torch.device("cpu" if device is None else device)
    potential = make_aim_potential(spec, hidden=cfg.hidden).to(device)
    loss = AIMLoss(potential, penalty_coef=cfg.penalty_coef, margin=cfg.margin,
                   success_bonus=cfg.success_bonus, success_threshold=spec.distance_threshold)
    loss.to(device)  # its reward-normalisation buffers
    optim = torch.optim.Adam(loss.parameters(), lr=cfg.lr)
    buffer = make_her_replay_buffer(spec, sac_config, capacity=cfg.buffer_size, strategy=cfg.her_strategy,
                                    device=device)
    return loss, optim, buffer
