"""OUTPACE (Cho et al., ICLR 2023): uncertainty- and temporal-distance-aware curriculum goals.

On the pidcrl stack, with the reference's semantics (``shared/reference.md`` section 7):

* a pool of the last ``pool_size`` training trajectories;
* candidates of a trajectory: every ``stride``-th state of its last half, plus its final state;
* cost of a candidate ``s``: ``-log p(final goal | s) - w * d(s)``, where ``p`` comes from an
  uncertainty-aware classifier (positives: the final goal + N(0, 0.5^2), negatives: visited
  states) and ``d`` is the AIM temporal distance from the start, ``-f(s0, s)``, normalised to
  [-1, 1] over the pool;
* every ``refresh_every`` episodes, the ``top_k`` trajectories of lowest cost each give their
  best candidate; every episode then aims at one of them at random + N(0, noise^2), clipped
  to the goal bounds.

The classifier is pluggable: :class:`KernelGoalClassifier` (the CPU default, a calibrated
kernel-count ratio that tends to 0.5 away from all data) or
:class:`pidcrl.curricula.meta_nml.MetaNMLClassifier` (the paper's meta-learned NML).
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from pidcrl.curricula.base import AgentNetworks, Curriculum, episode_positions
from pidcrl.mazes import MazeSpec
from pidcrl.overrides import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, ConfigError, check_numbers

__all__ = ["OutpaceConfig", "OUTPACE", "KernelGoalClassifier", "candidate_states", "normalise_to_unit"]


@dataclass
class OutpaceConfig:
    """OUTPACE settings (reference values where the reference has them).

    Attributes:
        pool_size: trajectories kept in the pool.
        stride: candidate spacing in the last half of a trajectory.
        refresh_every: episodes between refreshes of the goal set.
        top_k: trajectories (and so goals) kept at a refresh.
        goal_noise: std of the noise added to the picked goal.
        distance_weight: weight of the normalised AIM temporal distance in the cost.
        positive_noise: std of the positives around the final goal.
        classifier: ``"kernel"`` (default) or ``"meta_nml"``.
        bandwidth: kernel width of the kernel classifier (world units).
        pseudo_count: prior count of each class in the kernel classifier.
        max_negatives: visited states used as negatives (subsampled).
        nml_hidden: hidden widths of the meta-NML classifier.
        nml_epochs: meta-training epochs per refresh of the meta-NML classifier.
    """

    pool_size: int = 100
    stride: int = 4
    refresh_every: int = 20
    top_k: int = 20
    goal_noise: float = 0.5
    distance_weight: float = 0.5
    positive_noise: float = 0.5
    classifier: str = "kernel"
    bandwidth: float = 1.0
    pseudo_count: float = 1.0
    max_negatives: int = 2000
    nml_hidden: tuple[int, ...] = (64, 64)
    nml_epochs: int = 20

    def validate(self) -> "OutpaceConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "outpace.", pool_size=AT_LEAST_ONE, stride=AT_LEAST_ONE, refresh_every=AT_LEAST_ONE,
                      top_k=AT_LEAST_ONE, goal_noise=NON_NEGATIVE, distance_weight=NON_NEGATIVE,
                      positive_noise=NON_NEGATIVE, bandwidth=POSITIVE, pseudo_count=POSITIVE,
                      max_negatives=AT_LEAST_ONE, nml_hidden=AT_LEAST_ONE, nml_epochs=AT_LEAST_ONE)
        if self.classifier not in ("kernel", "meta_nml"):
            raise ConfigError(f"outpace.classifier must be 'kernel' or 'meta_nml', got {self.classifier!r}")
        return self


def candidate_states(positions: torch.Tensor, *, stride: int = 4) -> torch.Tensor:
    """Candidates of trajectories ``[B, T + 1, 2]``: every ``stride``-th state of the last half,
    then the final state. Returns ``[B, C, 2]``."""
    n = positions.shape[-2]
    idx = list(range(n // 2, n - 1, stride)) + [n - 1]
    return positions[..., idx, :]


def normalise_to_unit(x: torch.Tensor) -> torch.Tensor:
    """Affine map of ``x`` onto ``[-1, 1]`` (zeros when ``x`` is constant)."""
    lo, hi = x.min(), x.max()
    if hi - lo < 1e-12:
        return torch.zeros_like(x)
    return 2 * (x - lo) / (hi - lo) - 1


class KernelGoalClassifier:
    """``p(final goal | s)`` as a ratio of Gaussian kernel counts with a prior.

    ``p = (K_pos(s) + a) / (K_pos(s) + K_neg(s) + 2 a)``: near the final goal it tends to 1,
    in often-visited regions to 0, and far from all data to 0.5, the uncertainty that NML
    assigns to novel states.

    Args:
        bandwidth: kernel width.
        pseudo_count: the prior ``a``.
    """

    def __init__(self, *, bandwidth: float = 1.0, pseudo_count: float = 1.0):
        self.bandwidth, self.pseudo_count = bandwidth, pseudo_count
        self.positives = self.negatives = None

    def fit(self, positives: torch.Tensor, negatives: torch.Tensor) -> "KernelGoalClassifier":
        self.positives, self.negatives = positives, negatives
        return self

    def _count(self, points: torch.Tensor, data: torch.Tensor) -> torch.Tensor:
        d2 = torch.cdist(points, data).pow(2)
        return torch.exp(-d2 / (2 * self.bandwidth**2)).sum(-1)

    def prob(self, states: torch.Tensor) -> torch.Tensor:
        """``p(final goal | s)`` for states ``[N, 2]``."""
        kp = self._count(states, self.positives)
        kn = self._count(states, self.negatives)
        a = self.pseudo_count
        return (kp + a) / (kp + kn + 2 * a)

    def state_dict(self) -> dict:
        """Nothing carries over between fits (the counts are refitted at every refresh)."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class OUTPACE(Curriculum):
    """The OUTPACE curriculum (see the module docstring).

    Args:
        spec: the maze.
        config: OUTPACE settings.
        seed: seed of the curriculum's random generator.
    """

    name = "outpace"

    def __init__(self, spec: MazeSpec, config: OutpaceConfig | None = None, *, seed: int = 0):
        super().__init__(spec, seed=seed)
        self.config = cfg = (config or OutpaceConfig()).validate()
        self.pool: deque[torch.Tensor] = deque(maxlen=cfg.pool_size)
        self.goal_set: torch.Tensor | None = None  # [top_k, 2] once refreshed
        self.episodes_seen = 0
        self.episodes_at_refresh = 0
        self.classifier = self._make_classifier()

    def _make_classifier(self):
        cfg = self.config
        if cfg.classifier == "kernel":
            return KernelGoalClassifier(bandwidth=cfg.bandwidth, pseudo_count=cfg.pseudo_count)
        if cfg.classifier == "meta_nml":
            from pidcrl.curricula.meta_nml import MetaNMLClassifier

            return MetaNMLClassifier(self.spec, hidden=cfg.nml_hidden, epochs=cfg.nml_epochs, generator=self.generator)
        raise ValueError(f"OUTPACE: unknown classifier {cfg.classifier!r}; use 'kernel' or 'meta_nml'")

    # ----------------------------------------------------------------- cost
    def candidate_costs(self, positions: torch.Tensor, networks: AgentNetworks | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Candidates ``[P, C, 2]`` of pool trajectories ``[P, T + 1, 2]`` and their costs ``[P, C]``."""
        cfg = self.config
        cands = candidate_states(positions, stride=cfg.stride)
        flat = cands.reshape(-1, 2)
        visited = positions.reshape(-1, 2)
        if len(visited) > cfg.max_negatives:
            pick = torch.randperm(len(visited), generator=self.generator)[: cfg.max_negatives]
            visited = visited[pick]
        positives = self.final_goal + cfg.positive_noise * torch.randn(len(visited), 2, generator=self.generator)
        prob = self.classifier.fit(positives, visited).prob(flat).clamp_min(1e-6)
        cost = -prob.log()
        if networks is not None and networks.aim_loss is not None and cfg.distance_weight != 0:
            start = positions[:, :1, :].expand_as(cands).reshape(-1, 2)
            dev = next(networks.aim_loss.parameters(), flat).device  # the potential's device (and back)
            with torch.no_grad():
                dist = -networks.aim_loss.potential(start.to(dev), flat.to(dev)).squeeze(-1).to(flat.device)
            cost = cost - cfg.distance_weight * normalise_to_unit(dist)
        return cands, cost.reshape(cands.shape[:2])

    def refresh(self, networks: AgentNetworks | None) -> torch.Tensor:
        """Recomputes the goal set from the pool; returns it ``[min(top_k, P), 2]``."""
        positions = torch.stack(list(self.pool))
        cands, cost = self.candidate_costs(positions, networks)
        best_cost, best_idx = cost.min(dim=1)  # per trajectory
        k = min(self.config.top_k, len(best_cost))
        keep = best_cost.topk(k, largest=False).indices
        self.goal_set = cands[keep, best_idx[keep]]
        self.episodes_at_refresh = self.episodes_seen
        return self.goal_set

    # ------------------------------------------------------------ interface
    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared=None) -> torch.Tensor:
        positions = episode_positions(episodes).detach()
        self.pool.extend(positions.unbind(0))
        self.episodes_seen += positions.shape[0]
        if self.goal_set is None or self.episodes_seen - self.episodes_at_refresh >= self.config.refresh_every:
            if self.episodes_seen >= self.config.refresh_every:
                self.refresh(networks)
        if self.goal_set is None:
            return self.initial_goals(positions.shape[0])
        pick = torch.randint(len(self.goal_set), (positions.shape[0],), generator=self.generator)
        noise = self.config.goal_noise * torch.randn(positions.shape[0], 2, generator=self.generator)
        return self.spec.clip_to_bounds(self.goal_set[pick] + noise)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "pool": list(self.pool), "goal_set": self.goal_set,
                "episodes_seen": self.episodes_seen, "episodes_at_refresh": self.episodes_at_refresh,
                "classifier": self.classifier.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.pool.clear()
        self.pool.extend(state["pool"])
        self.goal_set = state["goal_set"]
        self.episodes_seen = state["episodes_seen"]
        self.episodes_at_refresh = state["episodes_at_refresh"]
        if "classifier" in state:
            self.classifier.load_state_dict(state["classifier"])
        elif self.config.classifier != "kernel":  # (the kernel classifier keeps nothing between refreshes)
            warnings.warn("this OUTPACE checkpoint predates the saved classifier state: the meta-NML classifier "
                          "restarts from its initialisation, so the resumed run is not bit for bit", stacklevel=2)
