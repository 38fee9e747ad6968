"""VDS, value disagreement sampling (Zhang, Abbeel and Pinto, NeurIPS 2020): goals where an
ensemble of Q functions disagrees most about the value from the start.

With the settings of ``shared/reference.md`` section 10 and of the authors' code:

* an ensemble of ``ensemble`` (3) goal-conditioned Q networks, each with a target network,
  lives in the curriculum and trains on the agent's own replay batches
  (:meth:`~pidcrl.curricula.Curriculum.learn`: every SAC batch, after the agent's update): the
  batch is split into one equal slice per member (the code samples ``size_ensemble`` times a
  batch and gives each member its own), the TD(0) target is
  ``r + gamma (1 - terminal) Q'_e(o', pi(o', g), g)`` with the agent's reward (the AIM reward),
  terminal flags, discount and deterministic action, Adam at ``lr`` 1e-3, and the targets move
  by ``tau`` 0.05 every ``target_every`` 40 updates (the code's polyak 0.95 once per cycle of
  40 batches);
* for each next episode, ``candidates`` (1,000) goals uniform in free space
  (:func:`~pidcrl.curricula.base.free_space_goals`; the code's feasible grid with uniform noise)
  are scored by the ensemble's standard deviation of ``Q(s_0, pi(s_0, g), g)`` at the finished
  episode's start observation, and one is drawn with probability proportional to it (uniformly
  when every score is 0).

Why an ensemble of its own, not SAC's twin critics: VDS measures the spread of independently
trained value estimates (three in the paper); SAC's two critics share one clipped double-Q
target, which ties them together, and two values give a one-number spread. The ensemble costs
about one more critic update per SAC update (each member sees a third of the batch).

The first episodes aim at the final goal (no start observation has been seen yet).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch.func import functional_call, stack_module_state, vmap

from pidcrl.curricula.base import AgentNetworks, Curriculum, free_space_goals
from pidcrl.mazes import MazeSpec
from pidcrl.networks import GoalConditionedMLP, observation_scaler, position_scaler
from pidcrl.overrides import AT_LEAST_ONE, POSITIVE, Range, check_numbers
from pidcrl.transforms.goal_selection import deterministic_action

__all__ = ["VDSConfig", "VDS", "QEnsemble", "disagreement_probs"]


@dataclass
class VDSConfig:
    """VDS settings (``shared/reference.md`` section 10 and the authors' code).

    Attributes:
        ensemble: Q networks in the ensemble (3).
        candidates: uniform free-space candidates scored per goal (1,000).
        hidden: hidden widths of each member (the agent's default critic widths).
        lr: Adam learning rate of the ensemble (the code's 1e-3).
        tau: target-network step (the code's 1 - polyak = 0.05).
        target_every: ensemble updates between two target steps (the code's 40 batches per cycle).
        update_every: train the ensemble on every ``update_every``-th SAC batch (1: all of them).
    """

    ensemble: int = 3
    candidates: int = 1000
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    tau: float = 0.05
    target_every: int = 40
    update_every: int = 1

    def validate(self) -> "VDSConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "vds.", ensemble=Range(2), candidates=AT_LEAST_ONE, hidden=AT_LEAST_ONE, lr=POSITIVE,
                      tau=Range(0, 1, open_low=True), target_every=AT_LEAST_ONE, update_every=AT_LEAST_ONE)
        return self


def disagreement_probs(values: torch.Tensor) -> torch.Tensor:
    """Sampling probabilities ``[..., C]`` from ensemble values ``[E, ..., C]``: each candidate's
    standard deviation over the members, normalised (uniform where every deviation is 0)."""
    std = values.std(0, correction=0)
    total = std.sum(-1, keepdim=True)
    return torch.where(total > 1e-12, std / total.clamp_min(1e-12), torch.full_like(std, 1.0 / std.shape[-1]))


class QEnsemble:
    """``E`` goal-conditioned Q networks ``Q_e(o, g, a)`` with stacked parameters (one batched
    call through ``torch.func.vmap``), their target copies and one Adam over all of them (Adam
    is per element, so one optimiser over stacked tensors is E independent ones).

    Args:
        spec: the maze (input normalisation).
        obs_dim: observation size.
        act_dim: action size.
        ensemble: number of members.
        hidden: hidden widths.
        lr: Adam learning rate.
        seed: seed of the members' initialisation (the global generator is left as it was).
    """

    def __init__(self, spec: MazeSpec, *, obs_dim: int, act_dim: int, ensemble: int, hidden, lr: float, seed: int):
        self.obs_dim, self.act_dim = obs_dim, act_dim

        def member():
            return GoalConditionedMLP(scalers=[observation_scaler(spec), position_scaler(spec), None],
                                      in_features=[obs_dim, 2, act_dim], out_features=1, hidden=hidden)

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            members = [member() for _ in range(ensemble)]
        params, _ = stack_module_state(members)
        self.params = params
        self.target = {k: v.detach().clone() for k, v in params.items()}
        self.base = copy.deepcopy(members[0]).to("meta")
        self.optim = torch.optim.Adam(self.params.values(), lr=lr, fused=True)

    def _call(self, params, o, g, a):
        return functional_call(self.base, params, (o, g, a))[..., 0]

    def __call__(self, observation, goal, action, *, target: bool = False, shared: bool = False) -> torch.Tensor:
        """Values ``[E, ...]``: of inputs ``[E, ..., d]`` (member ``e`` reads slice ``e``), or with
        ``shared`` of inputs ``[..., d]`` every member reads."""
        dims = (0, None, None, None) if shared else (0, 0, 0, 0)
        return vmap(self._call, in_dims=dims)(self.target if target else self.params, observation, goal, action)

    def soft_update(self, tau: float) -> None:
        with torch.no_grad():
            for k, v in self.params.items():
                self.target[k].lerp_(v.detach(), tau)

    def state_dict(self) -> dict:
        return {"params": {k: v.detach().clone() for k, v in self.params.items()},
                "target": {k: v.clone() for k, v in self.target.items()},
                "optim": copy.deepcopy(self.optim.state_dict()), "obs_dim": self.obs_dim, "act_dim": self.act_dim}

    def load_state_dict(self, state: dict) -> None:
        with torch.no_grad():
            for k, v in state["params"].items():
                self.params[k].copy_(v)
                self.target[k].copy_(state["target"][k])
        self.optim.load_state_dict(copy.deepcopy(state["optim"]))


class VDS(Curriculum):
    """The VDS curriculum (see the module docstring).

    Args:
        spec: the maze.
        config: VDS settings.
        seed: seed of the curriculum's random generator (candidates, picks, the ensemble's initialisation).

    Attributes:
        q: the :class:`QEnsemble` (built from the first data it sees, whose sizes it takes).
        updates: ensemble updates made; ``last_disagreement``: mean deviation of the last candidates.
    """

    name = "vds"

    def __init__(self, spec: MazeSpec, config: VDSConfig | None = None, *, seed: int = 0):
        super().__init__(spec, seed=seed)
        self.config = (config or VDSConfig()).validate()
        self.ensemble_seed = int(torch.randint(2**31 - 1, (1,), generator=self.generator))
        self.q: QEnsemble | None = None
        self.batches = 0
        self.updates = 0
        self.last_disagreement = float("nan")

    def _ensemble(self, obs_dim: int, act_dim: int) -> QEnsemble:
        if self.q is None:
            cfg = self.config
            self.q = QEnsemble(self.spec, obs_dim=obs_dim, act_dim=act_dim, ensemble=cfg.ensemble, hidden=cfg.hidden,
                               lr=cfg.lr, seed=self.ensemble_seed)
        return self.q

    # --------------------------------------------------------------- learning
    def learn(self, batch: TensorDictBase, networks: AgentNetworks) -> dict[str, torch.Tensor]:
        """One TD(0) step of every member on its slice of the agent's batch (every
        ``update_every``-th call), the targets stepped every ``target_every`` updates."""
        cfg = self.config
        self.batches += 1
        if (self.batches - 1) % cfg.update_every:
            return {}
        # the ensemble lives on the CPU: on a run with device=cuda the batch moves here (a known
        # cost of VDS off the CPU, see README "On a GPU")
        batch = batch.to("cpu")
        obs = batch.get("observation")
        q = self._ensemble(obs.shape[-1], batch.get("action").shape[-1])
        e = cfg.ensemble
        m = obs.shape[0] // e
        if m == 0:
            return {}

        def split(x):
            return x[: m * e].reshape(e, m, *x.shape[1:])

        goal = batch.get("desired_goal")
        next_obs = batch.get(("next", "observation"))
        reward = batch.get(("next", "reward")).reshape(-1)
        live = 1.0 - batch.get(("next", "terminated")).reshape(-1).float()
        gamma = float(networks.sac_loss.value_estimator.gamma)
        next_action = deterministic_action(networks.sac_loss, next_obs[: m * e], goal[: m * e])
        with torch.no_grad():
            target = split(reward) + gamma * split(live) * q(split(next_obs), split(goal), split(next_action), target=True)
        pred = q(split(obs), split(goal), split(batch.get("action").detach()))
        loss = (pred - target).pow(2).mean(-1).sum()  # each member's own mean squared error
        q.optim.zero_grad(set_to_none=True)
        loss.backward()
        q.optim.step()
        self.updates += 1
        if self.updates % cfg.target_every == 0:
            q.soft_update(cfg.tau)
        return {"vds_loss": loss.detach() / e}

    # ------------------------------------------------------------ the goals
    def values(self, start_obs: torch.Tensor, candidates: torch.Tensor, networks: AgentNetworks) -> torch.Tensor:
        """Ensemble values ``[E, B, C]`` of ``Q(s_0, pi(s_0, g), g)`` for start observations
        ``[B, d_o]`` and candidates ``[C, 2]``."""
        b, c = start_obs.shape[0], candidates.shape[0]
        obs = start_obs[:, None].expand(b, c, start_obs.shape[-1])
        goals = candidates[None].expand(b, c, 2)
        action = deterministic_action(networks.sac_loss, obs, goals)
        q = self._ensemble(start_obs.shape[-1], action.shape[-1])
        with torch.no_grad():
            return q(obs, goals, action, shared=True)

    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared=None) -> torch.Tensor:
        start_obs = episodes.get("observation")[:, 0]
        candidates = free_space_goals(self.spec, self.config.candidates, generator=self.generator)
        values = self.values(start_obs, candidates, networks)
        self.last_disagreement = float(values.std(0, correction=0).mean())
        pick = torch.multinomial(disagreement_probs(values), 1, generator=self.generator)[:, 0]
        return candidates[pick].clone()

    def stats(self) -> dict[str, float]:
        """Counters for the run summary."""
        return {"updates": self.updates, "last_disagreement": round(self.last_disagreement, 6)}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "batches": self.batches, "updates": self.updates,
                "last_disagreement": self.last_disagreement, "q": None if self.q is None else self.q.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.batches, self.updates = state["batches"], state["updates"]
        self.last_disagreement = state["last_disagreement"]
        if state["q"] is not None:
            self._ensemble(state["q"]["obs_dim"], state["q"]["act_dim"]).load_state_dict(state["q"])
