"""torchrl's ``SACLoss`` update (v2, twin Q, TD(0) target) without TensorDicts on the hot path.

:class:`FastSACUpdate` computes the same losses as ``SACLoss.forward`` (and
``SACLoss.qvalue_v2_loss`` for critic-only steps), from the same parameter tensors, and steps
the same optimisers: it reads the weights straight out of the loss's own containers
(``actor_network_params``, the stacked ``[2, ...]`` ``qvalue_network_params``,
``target_qvalue_network_params`` and ``log_alpha``), so the optimisers, the ``SoftUpdate``
target updater and ``loss.state_dict()`` checkpoints are shared with the plain path. What it
drops is the per-call cost of building TensorDicts, ``vmap`` over the twin Q-network,
``to_module`` parameter swaps and the distribution objects (about a third of an fp32 update at
the default sizes); ``bf16=True`` then runs the big matmuls on the CPU's bf16 units.

A change to the loss must be made on both paths: here and in the plain path's
:meth:`pidcrl.agent.SACAgent.update` (torchrl's ``SACLoss``).
``tests/test_fast_sac.py::test_fast_update_matches_sacloss`` fails when the two disagree.

Semantics copied from torchrl 0.15 (``torchrl/objectives/sac.py``):

* ``alpha = exp(log_alpha)`` after clamping ``log_alpha`` in place to
  ``[min_log_alpha, max_log_alpha]`` (``SACLoss._alpha``);
* target: ``a' ~ pi(s')`` (the first normal draw), ``V(s') = min_k(Q'_k(s', a') - alpha
  log pi(a'|s'))``, ``y = r + gamma (1 - terminated) V(s')`` (``TD0Estimator``);
* critic: ``mean_batch(sum_k (Q_k(s, a) - y)^2)`` (``loss_function="l2"``);
* actor: ``a~ ~ pi(s)`` (the second normal draw), ``mean(alpha log pi(a~|s) - min_k Q_k(s,
  a~))`` with the Q parameters detached;
* temperature: ``mean(-log_alpha (log pi + target_entropy))`` (Adam), or the reference's
  plain gradient step on alpha (:func:`sgd_alpha_step`);
* ``TanhNormal(loc, scale)`` with bounds -1, 1: ``x = loc + scale * eps`` with ``eps`` from
  ``normal_`` (``Normal.rsample``), ``a = safetanh(x)``, and ``log pi = Normal.log_prob(x) -
  sum log|d tanh/dx|`` scored on the pre-tanh draw (``TanhNormal.rsample_and_log_prob``).

With the same torch seed the fast and plain paths draw the same noise in the same order and
their losses and updated parameters agree to float rounding (``tests/test_fast_sac.py``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, ProbabilisticTensorDictModule, TensorDictModuleBase, interaction_type
from torch import nn
from torchrl.modules import TanhNormal
from torchrl.modules.distributions.utils import safetanh_noeps
from torchrl.objectives import SACLoss, SoftUpdate

from pidcrl.networks import BoundedLogStdNormalParams, GoalConditionedMLP, InputScaler

__all__ = ["SACBatch", "FastActor", "FastSACUpdate", "sac_batch", "sgd_alpha_step"]

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
_LOG_2 = math.log(2.0)


class SACBatch(NamedTuple):
    """The tensors of one SAC batch (``[B, ...]`` each; ``reward`` and ``terminated`` ``[B, 1]``)."""

    observation: torch.Tensor
    desired_goal: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_observation: torch.Tensor
    next_desired_goal: torch.Tensor
    terminated: torch.Tensor


def sac_batch(batch: TensorDictBase) -> SACBatch:
    """Pulls the entries ``SACLoss`` reads out of a batch TensorDict, once.

    ``("next", "terminated")`` falls back on ``("next", "done")`` when absent, as torchrl's
    TD(0) estimator does.

    Raises:
        ValueError: if the batch carries priority weights or a loss mask, which ``SACLoss``
            would apply and :class:`FastSACUpdate` does not.
    """
    for key in ("priority_weight", ("collector", "mask"), "shifted_valid"):
        if batch.get(key, None) is not None:
            raise ValueError(f"FastSACUpdate does not implement SACLoss's {key!r} weighting")
    terminated = batch.get(("next", "terminated"), None)
    if terminated is None:
        terminated = batch.get(("next", "done"))
    return SACBatch(
        observation=batch.get("observation"),
        desired_goal=batch.get("desired_goal"),
        action=batch.get("action"),
        reward=batch.get(("next", "reward")),
        next_observation=batch.get(("next", "observation")),
        next_desired_goal=batch.get(("next", "desired_goal")),
        terminated=terminated,
    )


@torch.no_grad()
def sgd_alpha_step(log_alpha: torch.Tensor, entropy: torch.Tensor, *, lr: float, target_entropy: float,
                   min_alpha: float, max_alpha: float) -> None:
    """The reference's temperature step, in place: plain gradient descent on alpha (not
    log-alpha), ``alpha -= lr * (entropy - target_entropy)``, clipped to ``[min_alpha, max_alpha]``."""
    alpha = log_alpha.exp() - lr * (entropy - target_entropy)
    log_alpha.copy_(alpha.clamp(min_alpha, max_alpha).log())


class _Inputs:
    """The input scaling of a :class:`GoalConditionedMLP`, per input in call order, computed as
    :class:`InputScaler` does: ``(x - loc) * (1 / scale)`` (identity inputs are passed through)."""

    def __init__(self, mlp: GoalConditionedMLP):
        self.spec, self.consts = [], []
        for scaler in mlp.scalers:
            if isinstance(scaler, InputScaler):
                self.spec.append((scaler.loc, scaler.scale))
                self.consts.append((torch.tensor(scaler.loc), torch.tensor(scaler.scale).reciprocal()))
            elif isinstance(scaler, nn.Identity):
                self.spec.append(None)
                self.consts.append(None)
            else:
                raise TypeError(f"unsupported input scaler {type(scaler).__name__}")

    def __call__(self, *inputs: torch.Tensor) -> list[torch.Tensor]:
        """The scaled ``inputs`` (the first ``len(inputs)`` of the network's)."""
        return [x if c is None else (x - c[0]) * c[1] for c, x in zip(self.consts, inputs, strict=False)]


def _linear_layers(params: TensorDictBase, mlp: GoalConditionedMLP) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``(weight, bias)`` of each ``nn.Linear`` of ``mlp.net``, in order, taken from the flat keys
    of the loss's parameter container (``...net.<i>.weight``)."""
    flat = params.flatten_keys(".")
    prefixes = {key.rsplit(".", 2)[0] for key in flat.keys() if key.endswith(".weight")}
    if len(prefixes) != 1:
        raise ValueError(f"expected the parameters of one MLP, got prefixes {sorted(prefixes)}")
    prefix = prefixes.pop()
    layers = []
    for i, module in enumerate(mlp.net):
        if isinstance(module, nn.Linear):
            layers.append((flat.get(f"{prefix}.{i}.weight"), flat.get(f"{prefix}.{i}.bias")))
        elif not isinstance(module, nn.ReLU):
            raise TypeError(f"FastSACUpdate supports Linear/ReLU MLPs, found {type(module).__name__}")
    if len(layers) * 2 - 1 != len(mlp.net) or len(flat.keys()) != 2 * len(layers):
        raise ValueError("unexpected MLP layout")
    return layers


def _only(modules, cls):
    found = [m for m in modules if isinstance(m, cls)]
    if len(found) != 1:
        raise ValueError(f"expected one {cls.__name__}, found {len(found)}")
    return found[0]


def _actor_parts(loss: SACLoss) -> tuple[GoalConditionedMLP, list[tuple[torch.Tensor, torch.Tensor]],
                                         BoundedLogStdNormalParams]:
    """The actor's MLP, its ``(weight, bias)`` layers in the loss's parameter container and its
    (parameter-free) ``(loc, scale)`` head, after checking that it is the supported actor."""
    modules = list(loss.actor_network.modules())
    mlp = _only(modules, GoalConditionedMLP)
    head = _only(modules, BoundedLogStdNormalParams)
    dist = _only(modules, ProbabilisticTensorDictModule)
    kw = dist.distribution_kwargs
    if (dist.distribution_class is not TanhNormal or kw.get("low", -1.0) != -1.0 or kw.get("high", 1.0) != 1.0
            or kw.get("tanh_loc", False) or not kw.get("safe_tanh", True)):
        raise ValueError("the fast path implements TanhNormal(low=-1, high=1) with safe tanh")
    return mlp, _linear_layers(loss.actor_network_params, mlp), head


def _adam_step(optimizer: torch.optim.Optimizer) -> None:
    """``optimizer.step()`` of a single-group fused Adam, without its Python bookkeeping.

    A speed trick (``docs/benchmarks.md`` section 1d: ``Optimizer.step``'s Python wrapper costs
    about 0.15 ms a call at the default sizes, as long as the fused kernel itself): the two
    calls ``torch.optim.Adam(fused=True)`` makes on CPU, ``_foreach_add_`` of the step counts
    and ``_fused_adam_``, on the optimiser's own state tensors, looked up at each call (so a
    loaded state dict is followed). Anything else falls back on ``optimizer.step()``: another
    configuration, a parameter without a gradient, or state not initialised yet.
    """
    group = optimizer.param_groups[0]
    if (len(optimizer.param_groups) != 1 or not isinstance(optimizer, torch.optim.Adam) or not group.get("fused")
            or group["amsgrad"] or group["maximize"] or group.get("capturable") or group.get("differentiable")
            or group.get("decoupled_weight_decay") or isinstance(group["lr"], torch.Tensor)):
        optimizer.step()
        return
    params = group["params"]
    grads = [p.grad for p in params]
    states = [optimizer.state.get(p) for p in params]
    if any(g is None for g in grads) or not all(states):
        optimizer.step()
        return
    steps = [st["step"] for st in states]
    torch._foreach_add_(steps, 1)
    beta1, beta2 = group["betas"]
    torch._fused_adam_(params, grads, [st["exp_avg"] for st in states], [st["exp_avg_sq"] for st in states], [], steps,
                       amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
                       eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)


class FastActor(TensorDictModuleBase):
    """The SAC actor for acting (collection and evaluation), on plain tensors.

    It reads the weights the loss trains (``loss.actor_network_params``, so updates and
    checkpoint loads reach it) and writes the same ``"action"`` as the torchrl actor: under
    ``ExplorationType.RANDOM`` (a collector's default) the ``TanhNormal`` draw, with the same
    normal noise from the same generator; otherwise (the actor's default, and evaluation's
    ``DETERMINISTIC``) its deterministic sample ``tanh(loc)``. It skips what acting does not
    need: the distribution object, the TensorDict round trips of the actor's submodules and the
    log-probability (its ``loc``, ``scale`` and ``action_log_prob`` outputs are not written).
    A batch-1 action measured 0.42 -> 0.12 ms of CPU time (``docs/benchmarks.md`` section 1c), and
    0.13 -> 0.09 ms (0.09 -> 0.05 deterministic) with the safe tanh inlined (section 1d).

    Args:
        loss: the ``SACLoss`` whose actor is acted with (as :class:`FastSACUpdate` supports).
    """

    in_keys = ["observation", "desired_goal"]
    out_keys = ["action"]

    def __init__(self, loss: SACLoss):
        super().__init__()
        mlp, self._layers, self._head = _actor_parts(loss)
        self._inputs = _Inputs(mlp)
        if len(self._inputs.spec) != 2:
            raise ValueError("the actor reads (observation, desired_goal)")

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        h = torch.cat(self._inputs(tensordict.get("observation"), tensordict.get("desired_goal")), -1)
        for w, b in self._layers[:-1]:
            h = F.linear(h, w, b).relu_()
        out = F.linear(h, *self._layers[-1])
        if (interaction_type() or InteractionType.DETERMINISTIC) is InteractionType.RANDOM:
            loc, scale = self._head(out)
            x = loc + torch.empty_like(loc).normal_() * scale  # Normal.rsample's draw
        else:
            x = out.chunk(2, dim=-1)[0]  # the deterministic sample needs no scale
        # safetanh_noeps's forward (tanh clamped 1 ulp inside +-1), without the autograd.Function
        # call, whose argument binding costs about a third of this method (no gradient here)
        lim = 1.0 - torch.finfo(x.dtype).resolution
        tensordict.set("action", x.tanh().clamp_(-lim, lim))
        return tensordict


class FastSACUpdate:
    """One SAC update (critic-only or full) on plain tensors, with ``SACLoss``'s semantics.

    Args:
        loss: the ``SACLoss`` (v2, twin Q, ``loss_function="l2"``, TD(0) value estimator) whose
            parameters are trained; its actor is ``GoalConditionedMLP`` -> ``BoundedLogStdNormalParams``
            -> ``TanhNormal(low=-1, high=1)`` and its Q-network a ``GoalConditionedMLP`` over
            ``(observation, desired_goal, action)`` (:func:`pidcrl.agent.make_sac_agent`).

    Keyword Args:
        optim_actor: optimiser of ``loss.actor_network_params``.
        optim_critic: optimiser of ``loss.qvalue_network_params``.
        optim_alpha: optimiser of ``loss.log_alpha`` (used with ``alpha_update="adam"``).
        target_updater: the ``SoftUpdate`` of the target Q-network.
        alpha_update: ``"sgd"`` (:func:`sgd_alpha_step`) or ``"adam"`` (torchrl's temperature loss).
        alpha_lr: step size of the ``"sgd"`` temperature step.
        min_alpha: lower clip of the ``"sgd"`` step.
        max_alpha: upper clip of the ``"sgd"`` step.
        bf16: run the hidden-to-hidden matmuls in bfloat16 (weights cast per update from the fp32
            masters, which the fp32 optimisers keep). Input and output layers, the distribution
            and the losses stay in fp32.
    """

    def __init__(self, loss: SACLoss, *, optim_actor: torch.optim.Optimizer, optim_critic: torch.optim.Optimizer,
                 optim_alpha: torch.optim.Optimizer, target_updater: SoftUpdate, alpha_update: str = "sgd",
                 alpha_lr: float = 1e-5, min_alpha: float = 1e-3, max_alpha: float = 0.5, bf16: bool = False):
        if loss._version != 2 or loss.num_qvalue_nets != 2 or loss.loss_function != "l2":
            raise ValueError("FastSACUpdate implements SACLoss v2 with 2 Q-nets and the l2 loss")
        if type(loss.value_estimator).__name__ != "TD0Estimator" or loss.value_estimator.average_rewards:
            raise ValueError("FastSACUpdate implements the TD(0) target")
        if loss.delay_actor:
            raise ValueError("FastSACUpdate implements SACLoss without a target actor")
        if alpha_update not in ("sgd", "adam"):
            raise ValueError(f"alpha_update must be 'sgd' or 'adam', got {alpha_update!r}")
        self.loss = loss
        self.optim_actor, self.optim_critic, self.optim_alpha = optim_actor, optim_critic, optim_alpha
        self.target_updater = target_updater
        self.alpha_update, self.alpha_lr, self.min_alpha, self.max_alpha = alpha_update, alpha_lr, min_alpha, max_alpha
        self.bf16 = bf16

        actor_mlp, self.actor_layers, self.actor_head = _actor_parts(loss)
        q_mlp = _only(loss.qvalue_network.modules(), GoalConditionedMLP)

        self.q_layers = _linear_layers(loss.qvalue_network_params, q_mlp)
        self.target_q_layers = _linear_layers(loss.target_qvalue_network_params, q_mlp)
        if self.q_layers[-1][0].shape[-2] != 1:
            raise ValueError("the Q-network must output one value")
        self.actor_inputs, self.q_inputs = _Inputs(actor_mlp), _Inputs(q_mlp)
        if len(self.actor_inputs.spec) != 2 or len(self.q_inputs.spec) != 3:
            raise ValueError("the actor reads (observation, desired_goal), the Q-network (observation, desired_goal, action)")
        # the actor and the Q-network normally scale the state alike: then it is scaled once
        self._shared_state_scaling = self.actor_inputs.spec == self.q_inputs.spec[:2]
        # SoftUpdate.step's pairs (target.lerp_(source, 1 - eps)), on the same tensors: one
        # foreach call instead of a TensorDict walk
        pairs = [(src, target_updater._targets.get(("target_" + key[0], *key[1:])))
                 for key, src in target_updater._sources.items(True, True)]
        self._soft_sources, self._soft_targets = map(list, zip(*pairs, strict=True))
        self._soft_weight = 1 - target_updater.eps

    # -- networks ---------------------------------------------------------------------------

    def _cast(self, layers):
        """Per-update weights: hidden-to-hidden ones cast to bf16 in bf16 mode (the cast is in
        the autograd graph, so gradients reach the fp32 masters)."""
        if not self.bf16:
            return layers
        return [layers[0], *[(w.to(torch.bfloat16), b.to(torch.bfloat16)) for w, b in layers[1:-1]], layers[-1]]

    def _actor(self, x: torch.Tensor, layers) -> tuple[torch.Tensor, torch.Tensor]:
        """``(loc, scale)`` of the policy at the scaled state ``x`` (``BoundedLogStdNormalParams``)."""
        h, low = x, self.bf16 and len(layers) > 2
        for i, (w, b) in enumerate(layers[:-1]):
            h = F.linear(h, w, b).relu_()  # in place: no fresh buffer, and linear's backward does not need its output
            if low and i == 0:
                h = h.to(torch.bfloat16)
        w, b = layers[-1]
        return self.actor_head(F.linear(h.float() if low else h, w, b))  # fp32 output layer

    def _twin_q(self, x: torch.Tensor, layers) -> torch.Tensor:
        """``[2, B]`` values of both Q-nets at the scaled inputs ``x`` (``[B, in]``): one batched
        matmul per layer over the stacked ``[2, out, in]`` weights."""
        h, low = x.expand(2, *x.shape), self.bf16 and len(layers) > 2
        for i, (w, b) in enumerate(layers[:-1]):
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2)).relu_()
            if low and i == 0:
                h = h.to(torch.bfloat16)
        w, b = layers[-1]
        if low:
            # the one-unit output layer as a dot product accumulated in fp32 (a bf16 matmul would
            # round Q to ~3 digits; upcasting h for an fp32 one, whose backward is a K=1 bmm,
            # measured ~15% slower on the paper-size critic step)
            return (h * w.to(h.dtype)).sum(-1, dtype=torch.float32) + b
        return torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2)).squeeze(-1)

    @staticmethod
    def _rsample_log_prob(loc: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``TanhNormal.rsample_and_log_prob``, term for term (so that it matches to rounding)."""
        eps = torch.empty_like(loc).normal_()  # Normal.rsample's draw
        x = loc + eps * scale
        action = safetanh_noeps(x)
        log_prob = (-((x - loc) ** 2) / (2 * scale.pow(2)) - scale.log() - _LOG_SQRT_2PI).sum(-1)
        log_det = 2.0 * (_LOG_2 - x - F.softplus(-2.0 * x))  # TanhTransform.log_abs_det_jacobian
        return action, log_prob - log_det.sum(-1)

    def _alpha(self) -> torch.Tensor:
        """``SACLoss._alpha``: clamps ``log_alpha`` in place, returns ``exp`` of it without grad."""
        loss = self.loss
        if loss.min_log_alpha is not None or loss.max_log_alpha is not None:
            loss.log_alpha.data.clamp_(loss.min_log_alpha, loss.max_log_alpha)
        with torch.no_grad():
            return loss.log_alpha.exp()

    # -- losses -----------------------------------------------------------------------------

    def _states(self, observation: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The scaled, concatenated state as the actor and as the Q-network read it."""
        x_pi = torch.cat(self.actor_inputs(observation, goal), -1)
        x_q = x_pi if self._shared_state_scaling else torch.cat(self.q_inputs(observation, goal), -1)
        return x_pi, x_q

    def _q_input(self, x_q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The Q-network's input: the scaled state, then the (scaled) action."""
        c = self.q_inputs.consts[2]
        return torch.cat([x_q, action if c is None else (action - c[0]) * c[1]], -1)

    def _critic_loss(self, b: SACBatch, x_q: torch.Tensor, alpha: torch.Tensor, actor_layers, q_layers) -> torch.Tensor:
        """``SACLoss.qvalue_v2_loss`` (draws the next actions: the first normal draw)."""
        with torch.no_grad():
            x_pi_next, x_q_next = self._states(b.next_observation, b.next_desired_goal)
            loc, scale = self._actor(x_pi_next, actor_layers)
            next_action, next_log_prob = self._rsample_log_prob(loc, scale)
            q_next = self._twin_q(self._q_input(x_q_next, next_action), self._cast(self.target_q_layers))
            next_value = (q_next - alpha * next_log_prob).min(0)[0].unsqueeze(-1)
            not_terminated = (~b.terminated).int()
            target = (b.reward + self.loss.value_estimator.gamma * not_terminated * next_value).squeeze(-1)
        q = self._twin_q(self._q_input(x_q, b.action), q_layers)
        return F.mse_loss(q, target.expand_as(q), reduction="none").sum(0).mean()

    def _actor_loss(self, x_pi: torch.Tensor, x_q: torch.Tensor, alpha: torch.Tensor, actor_layers, q_layers
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``SACLoss.actor_loss`` (the second normal draw), Q parameters detached: ``(loss, log_prob)``."""
        loc, scale = self._actor(x_pi, actor_layers)
        action, log_prob = self._rsample_log_prob(loc, scale)
        q = self._twin_q(self._q_input(x_q, action), [(w.detach(), b.detach()) for w, b in q_layers])
        return (alpha * log_prob - q.min(0)[0]).mean(), log_prob.detach()

    # -- updates ----------------------------------------------------------------------------

    def critic_step(self, batch: SACBatch) -> dict[str, torch.Tensor]:
        """A critic-only step: ``loss_qvalue`` and one step of the critic optimiser."""
        self.optim_critic.zero_grad(set_to_none=True)
        alpha = self._alpha()
        _, x_q = self._states(batch.observation, batch.desired_goal)
        with torch.no_grad():
            actor_layers = self._cast(self.actor_layers)
        loss_q = self._critic_loss(batch, x_q, alpha, actor_layers, self._cast(self.q_layers))
        loss_q.backward()
        _adam_step(self.optim_critic)
        return {"loss_qvalue": loss_q.detach()}

    def full_step(self, batch: SACBatch) -> dict[str, torch.Tensor]:
        """A full step, in ``SACAgent.update``'s order: the ``SACLoss.forward`` losses, one backward,
        the temperature step, the critic and actor steps, then the soft target update.

        Returns:
            ``loss_qvalue``, ``loss_actor``, ``alpha`` (the value the losses used) and ``entropy``.
        """
        loss = self.loss
        alpha = self._alpha()
        x_pi, x_q = self._states(batch.observation, batch.desired_goal)
        actor_layers, q_layers = self._cast(self.actor_layers), self._cast(self.q_layers)
        loss_q = self._critic_loss(batch, x_q, alpha, actor_layers, q_layers)
        loss_actor, log_prob = self._actor_loss(x_pi, x_q, alpha, actor_layers, q_layers)
        entropy = -log_prob.mean()
        total = loss_q + loss_actor
        self.optim_critic.zero_grad(set_to_none=True)
        self.optim_actor.zero_grad(set_to_none=True)
        if self.alpha_update == "adam":
            self.optim_alpha.zero_grad(set_to_none=True)
            total = total + (-loss.log_alpha * (log_prob + loss.target_entropy)).mean()  # SACLoss._alpha_loss
        total.backward()
        if self.alpha_update == "adam":
            self.optim_alpha.step()
        else:
            sgd_alpha_step(loss.log_alpha, entropy, lr=self.alpha_lr, target_entropy=float(loss.target_entropy),
                           min_alpha=self.min_alpha, max_alpha=self.max_alpha)
        _adam_step(self.optim_critic)
        _adam_step(self.optim_actor)
        self.soft_update()
        return {"loss_qvalue": loss_q.detach(), "loss_actor": loss_actor.detach(), "alpha": alpha, "entropy": entropy}

    @torch.no_grad()
    def soft_update(self) -> None:
        """``SoftUpdate.step``: ``target.lerp_(source, 1 - eps)`` on every target Q tensor."""
        torch._foreach_lerp_(self._soft_targets, self._soft_sources, self._soft_weight)
