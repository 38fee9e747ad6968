"""HGG, hindsight goal generation (Ren et al., NeurIPS 2019): the next episodes' goals are
achieved states, chosen by a min-cost bipartite matching between recent trajectories and goals
sampled from the target distribution.

With the settings of ``shared/reference.md`` section 10 and of the authors' code:

* a pool of the last ``pool_size`` achieved trajectories (positions and first observation),
  only those that moved more than 0.01 (the code's rule); a pool smaller than ``episodes`` is
  repeated until it holds as many trajectories as targets (the code's ``pad``);
* every ``episodes`` episodes (one HGG cycle), ``episodes`` targets ``g*_j`` are drawn from the
  target distribution, the final goal + N(0, ``target_noise``^2), and paired with the initial
  state of the next episodes (here the maze's start: the next starts are drawn by the env);
* the cost of giving target ``j`` trajectory ``i`` is
  ``min_t ( ||s_t - g*_j|| - V_i(t) / (L / d_max / (1 - gamma)) ) + c ||s_0^i - s_0^j||``, where
  ``V_i(t) = Q(o_0^i, pi(o_0^i, s_t), s_t)`` is the agent's critic (the twin-Q mean at the actor's
  deterministic action, :func:`~pidcrl.transforms.goal_selection.policy_value`, as the PIDCRL Q
  selector reads it) clipped to ``[-1 / (1 - gamma), 0]``, ``gamma`` the agent's discount,
  ``d_max`` the start-to-final-goal distance, ``c = 3``, ``L = 5``;
* ``scipy.optimize.linear_sum_assignment`` solves the matching (one trajectory per target); the
  episodes of the cycle aim, in order, at each target's matched trajectory's arg-min state, as
  they are (HGG adds no noise on point tasks).

Before any trajectory is in the pool the goals are the targets themselves (the code's first
cycle). The agent's critic is trained on the AIM reward here, not on HGG's -1/0 reward; the
clip and the scale keep the reference's form (with the AIM reward, which is negative, the clip
bounds the value term to ``[-d_max / L, 0]`` as in HGG).

The pool: ``shared/reference.md`` section 10 (this project's reading of the method) names the
last 50 trajectories, the episodes of a cycle, which is the default; the authors' code keeps
``hgg_pool_size = 1000`` trajectories (``hgg.pool_size=1000`` gives that).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from pidcrl.curricula.base import AgentNetworks, Curriculum, episode_positions
from pidcrl.mazes import MazeSpec
from pidcrl.overrides import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, check_numbers
from pidcrl.transforms.goal_selection import policy_value

__all__ = ["HGGConfig", "HGG", "match_goals"]


@dataclass
class HGGConfig:
    """HGG settings (``shared/reference.md`` section 10 and the authors' code).

    Attributes:
        episodes: episodes per cycle, and targets matched per cycle (the code's 50).
        pool_size: achieved trajectories kept (reference.md: the 50 of a cycle; the authors' code's
            ``hgg_pool_size``: 1000).
        target_noise: std of the targets around the final goal (delta, the success radius 0.5).
        c: weight of the initial-state distance in the cost (3.0).
        lipschitz: ``L``, the Lipschitz constant that scales the value term (5.0).
        min_move: a trajectory joins the pool only if its end is farther than this from its
            start (the code's 0.01).
        value_chunk: states per critic call (memory only; the result does not depend on it).
    """

    episodes: int = 50
    pool_size: int = 50
    target_noise: float = 0.5
    c: float = 3.0
    lipschitz: float = 5.0
    min_move: float = 0.01
    value_chunk: int = 16384

    def validate(self) -> "HGGConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "hgg.", episodes=AT_LEAST_ONE, pool_size=AT_LEAST_ONE, target_noise=NON_NEGATIVE,
                      c=NON_NEGATIVE, lipschitz=POSITIVE, min_move=NON_NEGATIVE, value_chunk=AT_LEAST_ONE)
        return self


def match_goals(positions: torch.Tensor, starts: torch.Tensor, targets: torch.Tensor, target_starts: torch.Tensor,
                *, values: torch.Tensor | None = None, c: float = 3.0, value_scale: float = 0.0
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """HGG's matching: every target gets a distinct trajectory and that trajectory's best state.

    Args:
        positions: achieved positions ``[P, T + 1, 2]`` of the pool's trajectories (``P`` may be
            below the number of targets: the pool is then repeated, as HGG's code pads it).
        starts: initial positions ``[P, 2]`` of those trajectories.
        targets: target goals ``[N, 2]``.
        target_starts: initial positions ``[N, 2]`` of the episodes the targets are for.
        values: ``V_i(t)`` ``[P, T + 1]`` (already clipped), or ``None`` for no value term.
        c: weight of the initial-state distance.
        value_scale: the value term's factor, ``(1 - gamma) d_max / L``.

    Returns:
        The goals ``[N, 2]`` (the matched trajectories' arg-min states), the matched trajectory
        of each target ``[N]`` (an index into the pool) and the total cost of the matching.
    """
    from scipy.optimize import linear_sum_assignment

    p, n = positions.shape[0], targets.shape[0]
    pos = positions.double()
    res = torch.cdist(pos, targets.double()[None].expand(p, n, 2))  # [P, T + 1, N]
    if values is not None:
        res = res - value_scale * values.double()[..., None]
    best, arg = res.min(dim=1)  # [P, N]
    cost = best + c * torch.cdist(starts.double(), target_starts.double())  # [P, N]
    reps = -(-n // p)  # the pool repeated until it has at least one trajectory per target
    rows, cols = linear_sum_assignment(np.tile(cost.numpy(), (reps, 1)))
    traj = torch.as_tensor(rows % p)[np.argsort(cols)]
    t = arg[traj, torch.arange(n)]
    return positions[traj, t], traj, cost[traj, torch.arange(n)].sum()


class HGG(Curriculum):
    """The HGG curriculum (see the module docstring).

    Args:
        spec: the maze.
        config: HGG settings.
        seed: seed of the curriculum's random generator (the targets).

    Attributes:
        cycles: matchings made; ``last_cost``: the total cost of the last one.
    """

    name = "hgg"

    def __init__(self, spec: MazeSpec, config: HGGConfig | None = None, *, seed: int = 0):
        super().__init__(spec, seed=seed)
        self.config = cfg = (config or HGGConfig()).validate()
        self.pool: deque[tuple[torch.Tensor, torch.Tensor]] = deque(maxlen=cfg.pool_size)  # (positions, first obs)
        self.cycle_goals: torch.Tensor | None = None  # [episodes, 2]
        self.cycle_pos = 0
        self.cycles = 0
        self.last_cost = float("nan")
        self.d_max = float(np.linalg.norm(np.subtract(spec.goal, spec.start)))

    # ------------------------------------------------------------ the cycle
    def targets(self) -> torch.Tensor:
        """``episodes`` target goals ``[N, 2]``: the final goal + N(0, target_noise^2)."""
        cfg = self.config
        return self.final_goal + cfg.target_noise * torch.randn(cfg.episodes, 2, generator=self.generator)

    def values(self, observations: torch.Tensor, states: torch.Tensor, networks: AgentNetworks | None) -> torch.Tensor:
        """``V_i(t)`` ``[P, T + 1]``: the agent's value of reaching each state ``[P, T + 1, 2]``
        from its trajectory's first observation ``[P, d_o]``, clipped to ``[-1 / (1 - gamma), 0]``."""
        loss = networks.sac_loss
        gamma = float(loss.value_estimator.gamma)
        obs = observations[:, None].expand(*states.shape[:2], observations.shape[-1]).reshape(-1, observations.shape[-1])
        flat = states.reshape(-1, 2)
        v = torch.cat([policy_value(loss, o, g) for o, g in zip(obs.split(self.config.value_chunk),
                                                                 flat.split(self.config.value_chunk), strict=True)])
        return v.clamp(-1 / (1 - gamma), 0).reshape(states.shape[:2])

    def refresh(self, networks: AgentNetworks | None) -> torch.Tensor:
        """A new cycle: targets drawn and matched with the pool; returns the cycle's goals ``[N, 2]``."""
        cfg = self.config
        targets = self.targets()
        if not self.pool:
            self.cycle_goals = targets  # the code's first cycle: the targets themselves
        else:
            positions = torch.stack([p for p, _ in self.pool])
            observations = torch.stack([o for _, o in self.pool])
            values, scale = None, 0.0
            if networks is not None and networks.sac_loss is not None:
                values = self.values(observations, positions, networks)
                gamma = float(networks.sac_loss.value_estimator.gamma)
                scale = (1 - gamma) * self.d_max / cfg.lipschitz
            target_starts = torch.tensor(self.spec.start, dtype=torch.float32).expand(cfg.episodes, 2)
            self.cycle_goals, _, cost = match_goals(positions, positions[:, 0], targets, target_starts, values=values,
                                                    c=cfg.c, value_scale=scale)
            self.last_cost = float(cost)
        self.cycle_goals = self.cycle_goals.float()
        self.cycle_pos = 0
        self.cycles += 1
        return self.cycle_goals

    def _take(self, n: int, networks: AgentNetworks | None) -> torch.Tensor:
        """The next ``n`` goals of the cycle, starting new cycles as they run out."""
        out = []
        while n > 0:
            if self.cycle_goals is None or self.cycle_pos >= len(self.cycle_goals):
                self.refresh(networks)
            k = min(n, len(self.cycle_goals) - self.cycle_pos)
            out.append(self.cycle_goals[self.cycle_pos:self.cycle_pos + k])
            self.cycle_pos += k
            n -= k
        return torch.cat(out).clone()

    # ------------------------------------------------------------ interface
    def initial_goals(self, num_envs: int) -> torch.Tensor:
        """The first cycle's goals: targets (no trajectory has been achieved yet)."""
        return self._take(num_envs, None)

    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared=None) -> torch.Tensor:
        positions = episode_positions(episodes).detach()
        first_obs = episodes.get("observation")[:, 0].detach().clone()  # (a view would keep the whole batch)
        moved = (positions[:, -1] - positions[:, 0]).norm(dim=-1) > self.config.min_move
        self.pool.extend(zip(positions[moved].unbind(0), first_obs[moved].unbind(0), strict=True))
        return self._take(positions.shape[0], networks)

    def stats(self) -> dict[str, float]:
        """Counters for the run summary."""
        return {"cycles": self.cycles, "pool": len(self.pool), "last_cost": round(self.last_cost, 4)}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "pool": list(self.pool), "cycle_goals": self.cycle_goals,
                "cycle_pos": self.cycle_pos, "cycles": self.cycles, "last_cost": self.last_cost}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.pool.clear()
        self.pool.extend(state["pool"])
        self.cycle_goals, self.cycle_pos = state["cycle_goals"], state["cycle_pos"]
        self.cycles, self.last_cost = state["cycles"], state["last_cost"]
