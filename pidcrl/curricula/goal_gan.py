"""GoalGAN (Florensa, Held, Geng and Abbeel, ICML 2018): a least-squares GAN generates goals of
intermediate difficulty.

With the settings of ``shared/reference.md`` section 10 and of the authors' code
(rllab-curriculum, ``maze_gan``):

* a generator ``G(z)`` (``z ~ N(0, I)`` of size 4, hidden 256 x 256, ReLU, tanh output mapped
  onto the goal bounds) and a discriminator ``D(g)`` (hidden 128 x 128, leaky ReLU 0.2);
* least-squares losses with ``a = -1``, ``b = 1``, ``c = 0``: ``D`` minimises
  ``y (D(g) - b)^2 + (1 - y) (D(g) - a)^2`` over labelled goals and ``(D(G(z)) - a)^2`` over
  generated ones, ``G`` minimises ``(D(G(z)) - c)^2`` (the paper's ``c``; the code's generator
  aims at 1); RMSProp at ``lr`` 1e-3, batches of 64, one discriminator and one generator step per
  iteration, ``gan_iters`` (300) iterations per training;
* a goal is labelled good (``y = 1``) when its estimated success lies in
  ``[r_min, r_max] = [0.1, 0.9]``; the estimate is the success rate of the agent's attempts of
  this iteration at goals within ``label_radius`` of it, its own included (one attempt per goal
  here: the paper's repeated attempts at one goal become attempts at nearby goals);
* an iteration is ``new_goals`` goals from the generator, each + N(0, ``goal_noise``^2) and
  clipped to the goal bounds, and ``old_goals`` goals replayed from the earlier goals labelled
  good (2/3 and 1/3: the code's 200 and 100, scaled to this loop's one episode per goal); its
  episodes aim at them in a random order; after its last episode the goals are labelled, the
  GAN trains on them, and the good ones join the replay (a goal only if it is at least
  ``replay_distance`` (0.3) from every goal there, the code's ``coll_eps``);
* before the first iteration the GAN is pretrained on the states the first episodes reached,
  all labelled good (the code's ``smart_init`` on the initial policy's rollouts).

The first episodes aim at the final goal.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from pidcrl.curricula.base import AgentNetworks, Curriculum, episode_outcomes, episode_positions
from pidcrl.mazes import MazeSpec
from pidcrl.networks import GoalConditionedMLP, position_scaler
from pidcrl.overrides import AT_LEAST_ONE, FINITE, NON_NEGATIVE, POSITIVE, UNIT, ConfigError, check_numbers

__all__ = ["GoalGANConfig", "GoalGAN", "LSGAN", "success_labels"]


@dataclass
class GoalGANConfig:
    """GoalGAN settings (``shared/reference.md`` section 10 and the authors' code).

    Attributes:
        new_goals: generated goals per iteration (2/3 of it).
        old_goals: replayed earlier goals per iteration (1/3 of it).
        r_min: lowest estimated success of a good goal (0.1).
        r_max: highest estimated success of a good goal (0.9).
        label_radius: attempts at goals within this distance count towards a goal's success estimate.
        goal_noise: std of the noise on generated goals (the code's 0.5).
        noise_size: size of the generator's input noise (4).
        generator_hidden: hidden widths of the generator (256, 256).
        discriminator_hidden: hidden widths of the discriminator (128, 128).
        gan_iters: GAN iterations per training (300).
        batch_size: goals per GAN batch (64).
        lr: RMSProp learning rate of both networks (1e-3).
        a: least-squares target of the discriminator for bad and generated goals (-1).
        b: least-squares target of the discriminator for good goals (1).
        c: least-squares target of the generator (0).
        replay_distance: a good goal joins the replay only this far from every goal there (0.3).
    """

    new_goals: int = 20
    old_goals: int = 10
    r_min: float = 0.1
    r_max: float = 0.9
    label_radius: float = 1.0
    goal_noise: float = 0.5
    noise_size: int = 4
    generator_hidden: tuple[int, ...] = (256, 256)
    discriminator_hidden: tuple[int, ...] = (128, 128)
    gan_iters: int = 300
    batch_size: int = 64
    lr: float = 1e-3
    a: float = -1.0
    b: float = 1.0
    c: float = 0.0
    replay_distance: float = 0.3

    def validate(self) -> "GoalGANConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "goal_gan.", new_goals=AT_LEAST_ONE, old_goals=NON_NEGATIVE, r_min=UNIT, r_max=UNIT,
                      label_radius=NON_NEGATIVE, goal_noise=NON_NEGATIVE, noise_size=AT_LEAST_ONE,
                      generator_hidden=AT_LEAST_ONE, discriminator_hidden=AT_LEAST_ONE, gan_iters=NON_NEGATIVE,
                      batch_size=AT_LEAST_ONE, lr=POSITIVE, a=FINITE, b=FINITE, c=FINITE, replay_distance=NON_NEGATIVE)
        if self.r_min > self.r_max:
            raise ConfigError(f"goal_gan.r_min={self.r_min} exceeds goal_gan.r_max={self.r_max}; no goal could be "
                              "labelled good: lower r_min or raise r_max")
        if self.a == self.b:
            raise ConfigError(f"goal_gan.a and goal_gan.b are both {self.a}: the discriminator could not tell good "
                              "goals from the others; use the paper's a=-1, b=1")
        return self


def success_labels(goals: torch.Tensor, attempt_goals: torch.Tensor, attempt_success: torch.Tensor, *,
                   radius: float, r_min: float, r_max: float) -> tuple[torch.Tensor, torch.Tensor]:
    """GoalGAN's labels of ``goals`` ``[N, 2]``: each goal's estimated success (the mean success of
    the attempts ``[A, 2]`` / ``[A]`` at goals within ``radius`` of it; NaN with none) and whether
    it lies in ``[r_min, r_max]``. Returns ``(estimate [N], good [N])``."""
    near = (torch.cdist(goals.double(), attempt_goals.double()) <= radius).double()  # [N, A]
    count = near.sum(-1)
    estimate = (near @ attempt_success.double()) / count
    good = (count > 0) & (estimate >= r_min) & (estimate <= r_max)
    return estimate, good


class LSGAN:
    """The goal GAN: generator, discriminator, their RMSProp optimisers and least-squares losses.

    Args:
        spec: the maze (the generator's output is mapped onto its goal bounds, the
            discriminator's input normalised by them).
        config: GoalGAN settings.
        seed: seed of the networks' initialisation (the global generator is left as it was).
    """

    def __init__(self, spec: MazeSpec, config: GoalGANConfig, *, seed: int):
        self.config = config
        scaler = position_scaler(spec)
        self.loc, self.scale = torch.tensor(scaler.loc), torch.tensor(scaler.scale)
        self.low, self.high = torch.tensor(spec.goal_low), torch.tensor(spec.goal_high)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.generator_net = GoalConditionedMLP(scalers=[None], in_features=[config.noise_size], out_features=2,
                                                    hidden=config.generator_hidden)
            self.discriminator = GoalConditionedMLP(scalers=[scaler], in_features=[2], out_features=1,
                                                    hidden=config.discriminator_hidden,
                                                    activation=functools.partial(nn.LeakyReLU, 0.2))
        self.optim_g = torch.optim.RMSprop(self.generator_net.parameters(), lr=config.lr)
        self.optim_d = torch.optim.RMSprop(self.discriminator.parameters(), lr=config.lr)

    def generate(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        """``n`` goals ``[n, 2]`` from ``G(z)`` (no noise added; differentiable)."""
        z = torch.randn(n, self.config.noise_size, generator=generator)
        return self.loc + torch.tanh(self.generator_net(z)) * self.scale

    def sample(self, n: int, *, generator: torch.Generator) -> torch.Tensor:
        """``n`` goals for the agent: generated, + N(0, goal_noise^2), clipped to the goal bounds."""
        with torch.no_grad():
            goals = self.generate(n, generator=generator)
        goals = goals + self.config.goal_noise * torch.randn(n, 2, generator=generator)
        return torch.maximum(torch.minimum(goals, self.high), self.low)

    def train(self, goals: torch.Tensor, labels: torch.Tensor, iters: int, *, generator: torch.Generator
              ) -> tuple[float, float]:
        """``iters`` iterations of one discriminator and one generator step on labelled goals
        ``[N, 2]`` / ``[N]`` (bool), taken ``batch_size`` at a time in a cycle; returns the last
        (discriminator, generator) losses."""
        cfg = self.config
        goals, target = goals.float(), torch.where(labels.bool(), cfg.b, cfg.a).float()
        order = torch.randperm(len(goals), generator=generator)
        loss_d = loss_g = torch.tensor(float("nan"))
        for i in range(iters):
            take = order[(torch.arange(cfg.batch_size) + i * cfg.batch_size) % len(goals)]
            fake = self.generate(cfg.batch_size, generator=generator)
            d_real, d_fake = self.discriminator(goals[take])[..., 0], self.discriminator(fake.detach())[..., 0]
            loss_d = torch.cat([(d_real - target[take]) ** 2, (d_fake - cfg.a) ** 2]).mean()
            self.optim_d.zero_grad(set_to_none=True)
            loss_d.backward()
            self.optim_d.step()
            fake = self.generate(cfg.batch_size, generator=generator)
            loss_g = ((self.discriminator(fake)[..., 0] - cfg.c) ** 2).mean()
            self.optim_g.zero_grad(set_to_none=True)
            loss_g.backward()
            self.optim_g.step()
        return float(loss_d.detach()), float(loss_g.detach())

    def state_dict(self) -> dict:
        return {"generator": copy.deepcopy(self.generator_net.state_dict()),
                "discriminator": copy.deepcopy(self.discriminator.state_dict()),
                "optim_g": copy.deepcopy(self.optim_g.state_dict()), "optim_d": copy.deepcopy(self.optim_d.state_dict())}

    def load_state_dict(self, state: dict) -> None:
        self.generator_net.load_state_dict(state["generator"])
        self.discriminator.load_state_dict(state["discriminator"])
        self.optim_g.load_state_dict(copy.deepcopy(state["optim_g"]))
        self.optim_d.load_state_dict(copy.deepcopy(state["optim_d"]))


class GoalGAN(Curriculum):
    """The GoalGAN curriculum (see the module docstring).

    Args:
        spec: the maze.
        config: GoalGAN settings.
        seed: seed of the curriculum's random generator (networks, noise, replay, order).

    Attributes:
        gan: the :class:`LSGAN`; ``replay``: earlier good goals ``[R, 2]``; ``iterations``:
        GAN trainings after the pretraining; ``good_share``: share of the last iteration's goals
        labelled good.
    """

    name = "goal_gan"

    def __init__(self, spec: MazeSpec, config: GoalGANConfig | None = None, *, seed: int = 0):
        super().__init__(spec, seed=seed)
        self.config = cfg = (config or GoalGANConfig()).validate()
        self.gan = LSGAN(spec, cfg, seed=int(torch.randint(2**31 - 1, (1,), generator=self.generator)))
        self.pretrained = False
        self.queue = torch.zeros(0, 2)  # the current iteration's goals not yet handed out
        self.iteration_goals = torch.zeros(0, 2)
        self.attempt_goals = torch.zeros(0, 2)  # this iteration's attempts
        self.attempt_success = torch.zeros(0)
        self.replay = torch.zeros(0, 2)
        self.iterations = 0
        self.good_share = float("nan")

    # ------------------------------------------------------------ iterations
    def new_iteration(self) -> torch.Tensor:
        """The next iteration's goals ``[n, 2]``: generated (with noise) and replayed, in random order."""
        cfg = self.config
        goals = [self.gan.sample(cfg.new_goals, generator=self.generator)]
        if len(self.replay) and cfg.old_goals:
            pick = torch.randint(len(self.replay), (cfg.old_goals,), generator=self.generator)
            goals.append(self.replay[pick])
        goals = torch.cat(goals)
        goals = goals[torch.randperm(len(goals), generator=self.generator)]
        self.iteration_goals, self.queue = goals, goals.clone()
        self.attempt_goals, self.attempt_success = torch.zeros(0, 2), torch.zeros(0)
        return goals

    def end_iteration(self) -> torch.Tensor:
        """Labels the iteration's goals from its attempts, trains the GAN on them and adds the
        good ones to the replay; returns the labels ``[n]``."""
        cfg = self.config
        _, good = success_labels(self.iteration_goals, self.attempt_goals, self.attempt_success,
                                 radius=cfg.label_radius, r_min=cfg.r_min, r_max=cfg.r_max)
        self.gan.train(self.iteration_goals, good, cfg.gan_iters, generator=self.generator)
        self.add_to_replay(self.iteration_goals[good])
        self.iterations += 1
        self.good_share = float(good.float().mean())
        return good

    def add_to_replay(self, goals: torch.Tensor) -> None:
        """Adds goals ``[n, 2]`` that are at least ``replay_distance`` from every goal in the replay
        (and from those added before them)."""
        for g in goals:  # a few goals per iteration; each one's check depends on the previous ones
            if not len(self.replay) or (self.replay - g).norm(dim=-1).min() >= self.config.replay_distance:
                self.replay = torch.cat([self.replay, g[None]])

    # ------------------------------------------------------------ interface
    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks, prepared=None) -> torch.Tensor:
        goals, reached = episode_outcomes(episodes)
        if not self.pretrained:  # smart init: the states the first episodes reached, all labelled good
            states = episode_positions(episodes).reshape(-1, 2).detach()
            self.gan.train(states, torch.ones(len(states), dtype=torch.bool), self.config.gan_iters,
                           generator=self.generator)
            self.pretrained = True
            self.new_iteration()
        else:
            self.attempt_goals = torch.cat([self.attempt_goals, goals.detach().float()])
            self.attempt_success = torch.cat([self.attempt_success, reached.float()])
        out = []
        n = goals.shape[0]
        while n > 0:
            if not len(self.queue):
                if len(self.attempt_goals) < len(self.iteration_goals):
                    # more env copies than goals left in the iteration: the others repeat goals of it
                    pick = torch.randint(len(self.iteration_goals), (n,), generator=self.generator)
                    out.append(self.iteration_goals[pick])
                    break
                self.end_iteration()  # every goal attempted: label, train, next iteration
                self.new_iteration()
            k = min(n, len(self.queue))
            out.append(self.queue[:k])
            self.queue = self.queue[k:]
            n -= k
        return torch.cat(out).clone()

    def stats(self) -> dict[str, float]:
        """Counters for the run summary."""
        return {"iterations": self.iterations, "replay": len(self.replay),
                "good_share": round(self.good_share, 4) if self.good_share == self.good_share else None}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "gan": self.gan.state_dict(), "pretrained": self.pretrained,
                "queue": self.queue, "iteration_goals": self.iteration_goals, "attempt_goals": self.attempt_goals,
                "attempt_success": self.attempt_success, "replay": self.replay, "iterations": self.iterations,
                "good_share": self.good_share}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.gan.load_state_dict(state["gan"])
        for key in ("pretrained", "queue", "iteration_goals", "attempt_goals", "attempt_success", "replay",
                    "iterations", "good_share"):
            setattr(self, key, state[key])
