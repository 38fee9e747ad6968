"""ALP-GMM (Portelas et al., CoRL 2019): goals sampled where the absolute learning progress is high.

With the settings of ``shared/reference.md`` section 10 and of the authors' code (teachDeepRL):

* after every episode, the absolute learning progress of its goal is
  ``ALP = |outcome - outcome of the nearest earlier goal|`` (nearest in goal space among all
  earlier episodes; 0 for the very first); the outcome is whether the episode reached its goal
  (the reward of this sparse goal-reaching task: 1 on success);
* every ``fit_every`` episodes (250), Gaussian mixtures with ``min_components`` ..
  ``max_components`` (2 .. 10) full-covariance components are fitted with scikit-learn's
  ``GaussianMixture`` (one EM start each, seeded from the curriculum's generator) on the last
  ``window`` (250) points ``(goal_x, goal_y, ALP)``, and the one of lowest AIC is kept;
* each goal: with probability ``random_share`` (0.2), or before the first fit, uniform in the
  goal bounds; else a component is drawn with probability proportional to its mean ALP (any
  component when they are all 0) and the goal from that Gaussian (ALP dimension dropped),
  clipped to the goal bounds.

The first episodes' goals are uniform too (the method has no notion of a final goal; the
evaluation still aims at it).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from pidcrl.curricula.base import AgentNetworks, Curriculum, episode_outcomes, uniform_goals
from pidcrl.mazes import MazeSpec
from pidcrl.overrides import AT_LEAST_ONE, UNIT, ConfigError, Range, check_numbers

__all__ = ["ALPGMMConfig", "ALPGMM", "absolute_learning_progress", "fit_alp_gmm"]


@dataclass
class ALPGMMConfig:
    """ALP-GMM settings (``shared/reference.md`` section 10 and the authors' code).

    Attributes:
        fit_every: episodes between two fits of the mixtures (250).
        window: the last (goal, ALP) pairs a fit uses (250).
        min_components: fewest Gaussians tried (2).
        max_components: most Gaussians tried (10).
        random_share: share of goals drawn uniformly in the goal bounds (0.2).
        em_inits: EM starts per mixture (scikit-learn's ``n_init``; the code's 1).
    """

    fit_every: int = 250
    window: int = 250
    min_components: int = 2
    max_components: int = 10
    random_share: float = 0.2
    em_inits: int = 1

    def validate(self) -> "ALPGMMConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "alp_gmm.", fit_every=AT_LEAST_ONE, window=Range(2), min_components=AT_LEAST_ONE,
                      max_components=AT_LEAST_ONE, random_share=UNIT, em_inits=AT_LEAST_ONE)
        if self.min_components > self.max_components:
            raise ConfigError(f"alp_gmm.min_components={self.min_components} exceeds alp_gmm.max_components="
                              f"{self.max_components}; lower the first or raise the second")
        if self.window < self.min_components:
            raise ConfigError(f"alp_gmm.window={self.window} is below alp_gmm.min_components={self.min_components}: "
                              "a mixture needs at least one point per component; raise alp_gmm.window")
        return self


def absolute_learning_progress(goals: torch.Tensor, outcomes: torch.Tensor, earlier_goals: torch.Tensor,
                               earlier_outcomes: torch.Tensor) -> torch.Tensor:
    """ALP ``[B]`` of episodes in order: ``|outcome - outcome of the nearest earlier goal|``.

    Args:
        goals: the episodes' goals ``[B, 2]``, in the order they count as played.
        outcomes: their outcomes ``[B]``.
        earlier_goals: goals ``[M, 2]`` of all earlier episodes.
        earlier_outcomes: their outcomes ``[M]``.

    Episode ``b`` compares with every earlier episode and with episodes ``0 .. b - 1`` of the batch;
    an episode without any earlier one gets 0.
    """
    b, m = goals.shape[0], earlier_goals.shape[0]
    pool = torch.cat([earlier_goals, goals]).double()
    pool_outcomes = torch.cat([earlier_outcomes, outcomes]).double()
    d = torch.cdist(goals.double(), pool)  # [B, M + B]
    earlier = torch.arange(m + b)[None] < (m + torch.arange(b))[:, None]
    d = torch.where(earlier, d, torch.inf)
    nearest = d.argmin(-1)
    alp = (outcomes.double() - pool_outcomes[nearest]).abs()
    return torch.where(earlier.any(-1), alp, 0.0)


def fit_alp_gmm(points: np.ndarray, *, components: range, seed: int, em_inits: int = 1) -> dict[str, torch.Tensor]:
    """Fits a full-covariance ``GaussianMixture`` (scikit-learn) with each number of components in
    ``components`` (those above the number of points are skipped) to ``points`` ``[n, d]`` and
    returns the one of lowest AIC as tensors: ``weights`` ``[K]``, ``means`` ``[K, d]``,
    ``covariances`` ``[K, d, d]``, ``aic``."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    best = None
    for k in components:
        if k > len(points):
            break
        gmm = GaussianMixture(n_components=k, covariance_type="full", random_state=seed, n_init=em_inits)
        with warnings.catch_warnings(), np.errstate(under="ignore"):
            warnings.simplefilter("ignore", ConvergenceWarning)
            gmm.fit(points)
        aic = gmm.aic(points)
        if best is None or aic < best[0]:
            best = (aic, gmm)
    aic, gmm = best
    return {"weights": torch.as_tensor(gmm.weights_), "means": torch.as_tensor(gmm.means_),
            "covariances": torch.as_tensor(gmm.covariances_), "aic": torch.tensor(float(aic))}


class ALPGMM(Curriculum):
    """The ALP-GMM curriculum (see the module docstring).

    Args:
        spec: the maze.
        config: ALP-GMM settings.
        seed: seed of the curriculum's random generator (goals, EM seeds).

    Attributes:
        gmm: the last fitted mixture (``weights``, ``means``, ``covariances``, ``aic``), or ``None``.
        fits: mixtures fitted so far.
    """

    name = "alp_gmm"

    def __init__(self, spec: MazeSpec, config: ALPGMMConfig | None = None, *, seed: int = 0):
        super().__init__(spec, seed=seed)
        self.config = (config or ALPGMMConfig()).validate()
        self.goals = torch.zeros(0, 2)
        self.outcomes = torch.zeros(0)
        self.alps = torch.zeros(0, dtype=torch.float64)
        self.gmm: dict[str, torch.Tensor] | None = None
        self.fits = 0

    def observe(self, goals: torch.Tensor, outcomes: torch.Tensor) -> torch.Tensor:
        """Records finished episodes (goals ``[B, 2]``, outcomes ``[B]``), refits the mixtures when
        a multiple of ``fit_every`` episodes is crossed; returns the episodes' ALP ``[B]``."""
        cfg = self.config
        goals, outcomes = goals.detach().float(), outcomes.detach().float()
        alp = absolute_learning_progress(goals, outcomes, self.goals, self.outcomes)
        before = len(self.goals)
        self.goals = torch.cat([self.goals, goals])
        self.outcomes = torch.cat([self.outcomes, outcomes])
        self.alps = torch.cat([self.alps, alp])
        if len(self.goals) // cfg.fit_every > before // cfg.fit_every and len(self.goals) >= cfg.min_components:
            self.fit()
        return alp

    def fit(self) -> dict[str, torch.Tensor]:
        """Fits the mixtures on the last ``window`` (goal, ALP) pairs (:func:`fit_alp_gmm`)."""
        cfg = self.config
        points = torch.cat([self.goals.double(), self.alps[:, None]], -1)[-cfg.window:].numpy()
        seed = int(torch.randint(2**31 - 1, (1,), generator=self.generator))
        self.gmm = fit_alp_gmm(points, components=range(cfg.min_components, cfg.max_components + 1), seed=seed,
                               em_inits=cfg.em_inits)
        self.fits += 1
        return self.gmm

    def sample(self, n: int) -> torch.Tensor:
        """``n`` goals ``[n, 2]``: uniform before the first fit and with probability ``random_share``,
        else from a component drawn by its mean ALP."""
        uniform = uniform_goals(self.spec, n, generator=self.generator)
        if self.gmm is None:
            return uniform
        means, covs = self.gmm["means"], self.gmm["covariances"]
        alp = means[:, -1].clamp_min(0)
        weights = alp if alp.sum() > 0 else torch.ones_like(alp)
        comp = torch.multinomial(weights, n, replacement=True, generator=self.generator)
        z = torch.randn(n, means.shape[-1], generator=self.generator, dtype=means.dtype)
        chol = torch.linalg.cholesky(covs + 1e-9 * torch.eye(means.shape[-1], dtype=covs.dtype))
        x = means[comp] + (chol[comp] @ z[..., None])[..., 0]
        gmm_goals = self.spec.clip_to_bounds(x[:, :2].float())
        use_uniform = torch.rand(n, generator=self.generator) < self.config.random_share
        return torch.where(use_uniform[:, None], uniform, gmm_goals)

    # ------------------------------------------------------------ interface
    def initial_goals(self, num_envs: int) -> torch.Tensor:
        """Uniform goals (no mixture has been fitted yet)."""
        return self.sample(num_envs)

    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared=None) -> torch.Tensor:
        goals, reached = episode_outcomes(episodes)
        self.observe(goals, reached)
        return self.sample(goals.shape[0])

    def stats(self) -> dict[str, float]:
        """Counters for the run summary."""
        return {"fits": self.fits, "components": 0 if self.gmm is None else len(self.gmm["weights"]),
                "mean_alp": round(float(self.alps.mean()), 4) if len(self.alps) else 0.0}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "goals": self.goals, "outcomes": self.outcomes, "alps": self.alps,
                "gmm": self.gmm, "fits": self.fits}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.goals, self.outcomes, self.alps = state["goals"], state["outcomes"], state["alps"]
        self.gmm, self.fits = state["gmm"], state["fits"]
