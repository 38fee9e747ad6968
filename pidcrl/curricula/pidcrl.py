"""PIDCRL (paper Algorithm 1): Palette inpaints the next curriculum goal from the last trajectory.

After every batch of finished episodes (every ``every`` batches), one chain of TorchRL
transforms runs on the episodes' TensorDict::

    episodes [B, T] --TrajectoryHeatmap--> [B] (heatmap, last step, + start, episode)
                    --PaletteInpainting--> candidate_goals [B, k, 2], candidate_valid [B, k]
                    --GoalSelection------> curriculum_goal [B, 2]

The first episodes aim at the final goal (line 3). Between inpainting calls (``every > 1``) the
last selected goals are kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch
from tensordict import TensorDictBase

from pidcrl.curricula.base import AgentNetworks, Curriculum
from pidcrl.mazes import MazeSpec
from pidcrl.overrides import AT_LEAST_ONE, FINITE, NON_NEGATIVE, ConfigError, check_numbers
from pidcrl.palette.model import PaletteCheckpointError, check_sampler, load_palette
from pidcrl.transforms.goal_selection import SELECTORS, make_selector
from pidcrl.transforms.heatmap import TrajectoryHeatmap
from pidcrl.transforms.palette import PaletteInpainting

__all__ = ["PIDCRLConfig", "PIDCRL", "shipped_checkpoint"]


@dataclass
class PIDCRLConfig:
    """PIDCRL settings.

    Attributes:
        checkpoint: Palette checkpoint (``palette.pt``); empty: the one shipped for the maze.
        k: candidates per episode.
        selector: ``"average"``, ``"aim"``, ``"q"``, ``"aim_q"``, ``"progress"`` (an oracle, not the
            paper's: the candidate farthest along the maze's path to the final goal), ``"novelty"``
            (not the paper's: the candidate farthest from the episode's heatmap) or a registered one.
        every: run the inpainting after every ``every``-th batch of episodes.
        temperature: softmax temperature of the score-based selectors.
        q_weight: weight of Q in ``aim_q``.
        aim_weight: weight of the AIM potential in ``aim_q``.
        sampler: ``"ddim"`` or ``"ddpm"``; empty: the checkpoint's.
        steps: the sampler's model calls (DDPM below the schedule's 1,000: a respaced chain; the
            reference ran 250 ancestral steps); 0: the checkpoint's.
        project_to_free: a mean of valid candidates that falls inside a wall (candidates on
            either side of it) moves to the nearest point the agent can reach
            (:class:`~pidcrl.transforms.goal_selection.AverageSelection`). Only averaging can
            make such a goal, so the other selectors ignore it, as averaging ignores
            ``temperature``. Off here; the PointUMaze and PointNMaze recipes turn it on
            (measured there, docs/results.md), and ``--set pidcrl.selector=aim`` still works with them.
        channels_last: keep the UNet's weights in ``channels_last`` memory format for inference:
            1.19-1.26x faster calls on an AVX2 core (docs/benchmarks.md section 7) with the same
            candidates to float rounding (not bit for bit, so off by default).
    """

    checkpoint: str = ""
    k: int = 8
    selector: str = "aim_q"
    every: int = 1
    temperature: float = 1.0
    q_weight: float = 10.0
    aim_weight: float = 1.0
    sampler: str = ""
    steps: int = 0
    project_to_free: bool = False
    channels_last: bool = False

    def validate(self) -> "PIDCRLConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "pidcrl.", k=AT_LEAST_ONE, every=AT_LEAST_ONE, temperature=NON_NEGATIVE, q_weight=FINITE,
                      aim_weight=FINITE, steps=NON_NEGATIVE)
        if self.selector not in SELECTORS:
            raise ConfigError(f"unknown pidcrl.selector {self.selector!r}; known: {', '.join(SELECTORS)}")
        if self.sampler not in ("", "ddim", "ddpm"):
            raise ConfigError(f"pidcrl.sampler must be 'ddim', 'ddpm' or empty, got {self.sampler!r}")
        if self.checkpoint and not Path(self.checkpoint).is_file():
            raise ConfigError(f"pidcrl.checkpoint={self.checkpoint!r} does not exist: train a Palette model first "
                              "(the recipe's `palette` phase) or leave it empty for the shipped one")
        return self


def shipped_checkpoint(spec: MazeSpec) -> Path:
    """The Palette checkpoint shipped with pidcrl for ``spec`` (``pidcrl/data/palette/<maze>.pt``).

    Raises:
        PaletteCheckpointError: when none is shipped for that maze.
    """
    path = Path(str(resources.files("pidcrl") / "data" / "palette" / f"{spec.name}.pt"))
    if not path.is_file():
        raise PaletteCheckpointError(
            f"pidcrl ships no Palette checkpoint for {spec.name}: train one (the recipe's `palette` phase, or "
            f"`pidcrl palette train --data <teacher run>/dataset --out DIR`) and pass pidcrl.checkpoint=DIR/palette.pt")
    return path


class PIDCRL(Curriculum):
    """Palette-inpainted curriculum goals.

    Args:
        spec: the maze.
        config: :class:`PIDCRLConfig`.
        seed: seed of the masks, the sampling noise and the selector.
        device: where Palette runs (the run's device); its candidates come back to the CPU.

    Attributes:
        calls: inpainting calls made; ``fallbacks``: episodes whose candidates were all invalid;
        ``valid_fraction``: running mean of valid candidates; ``time_s``: wall time spent.
    """

    name = "pidcrl"

    def __init__(self, spec: MazeSpec, config: PIDCRLConfig | None = None, *, seed: int = 0, device="cpu"):
        super().__init__(spec, seed=seed)
        self.config = cfg = (config or PIDCRLConfig()).validate()
        palette = load_palette(cfg.checkpoint or shipped_checkpoint(spec), spec, device=device)
        if cfg.channels_last:
            palette.network = palette.network.to(memory_format=torch.channels_last)
        sampling = palette.config.sampling.with_overrides(sampler=cfg.sampler, steps=cfg.steps)
        # PaletteInpainting checks this too, as sampling.*; checked here first so that the message names
        # the keys the user set (pidcrl.steps, pidcrl.sampler)
        check_sampler(sampling, palette.schedule.num_timesteps, prefix="pidcrl.")
        self.heatmap = TrajectoryHeatmap(palette.geometry, in_key=("next", "achieved_goal"),
                                         footprint=palette.config.footprint)
        self.inpainting = PaletteInpainting(palette, spec=spec, k=cfg.k, sampling=sampling, seed=seed)
        self.selector = None  # built on the first call, from the agent's networks
        self.batches = 0
        self.calls = 0
        self.candidates = 0
        self.valid = 0
        self.time_s = 0.0
        self._last: torch.Tensor | None = None
        self._candidates: torch.Tensor | None = None  # [B, k, 2] of the last call, NaN where invalid
        self._selector_state = None  # (generator state, fallbacks) restored from a checkpoint

    @property
    def fallbacks(self) -> int:
        if self.selector is None:  # not built yet: a restored count, else none
            return 0 if self._selector_state is None else self._selector_state[1]
        return self.selector.fallbacks

    @property
    def valid_fraction(self) -> float:
        return self.valid / max(1, self.candidates)

    def _build(self, networks: AgentNetworks) -> None:
        cfg = self.config
        self.selector = make_selector(cfg.selector, networks, temperature=cfg.temperature, q_weight=cfg.q_weight,
                                      aim_weight=cfg.aim_weight, spec=self.spec, project_to_free=cfg.project_to_free,
                                      geometry=self.heatmap.geometry,
                                      seed=int(torch.randint(2**31, (1,), generator=self.generator)))
        if self._selector_state is not None:
            self.selector.generator.set_state(self._selector_state[0])
            self.selector.fallbacks = self._selector_state[1]

    def _due(self) -> bool:
        """Whether the next call inpaints (every ``every``-th batch, and the first)."""
        return self._last is None or self.batches % self.config.every == 0

    def candidates_of(self, episodes: TensorDictBase) -> TensorDictBase:
        """Heatmaps and inpainted candidates of finished episodes ``[B, T]`` -> ``[B]``: the part
        of a proposal that reads no network of the agent (the selection reads them)."""
        td = self.heatmap(episodes)  # [B]: last step + heatmap
        td.set("start", episodes.get("achieved_goal")[:, 0])
        # the fallback: the finished episode's curriculum goal (not a random-walk goal set after success)
        td.set("desired_goal", episodes.get("desired_goal")[:, 0])
        td.set("episode", episodes.select("observation", "action"))
        return self.inpainting(td)

    def propose(self, episodes: TensorDictBase, networks: AgentNetworks,
                prepared: TensorDictBase | None = None) -> TensorDictBase:
        """Runs the transform chain on finished episodes ``[B, T]`` (from ``prepared``, the
        :meth:`candidates_of` them, when given); returns the ``[B]`` TensorDict with the heatmaps,
        candidates, validity, selection and the chosen ``curriculum_goal``."""
        if self.selector is None:
            self._build(networks)
        return self.selector(prepared if prepared is not None else self.candidates_of(episodes))

    def prepare(self, episodes: TensorDictBase) -> TensorDictBase | None:
        """The candidates of a batch that is due for inpainting (:meth:`candidates_of`), else
        ``None``; reads no network, so it may run while the learner updates."""
        if not self._due():
            return None
        t0 = time.perf_counter()
        with torch.no_grad():
            td = self.candidates_of(episodes)
        self.time_s += time.perf_counter() - t0
        return td

    def next_goals(self, episodes: TensorDictBase, networks: AgentNetworks,
                   prepared: TensorDictBase | None = None) -> torch.Tensor:
        due = self._due()
        self.batches += 1
        if not due:
            return self._last.clone()
        t0 = time.perf_counter()
        with torch.no_grad():
            td = self.propose(episodes, networks, prepared)
        self.calls += 1
        self.candidates += td["candidate_valid"].numel()
        self.valid += int(td["candidate_valid"].sum())
        self._last = self.spec.clip_to_bounds(td["curriculum_goal"].float())
        self._candidates = torch.where(td["candidate_valid"][..., None], td["candidate_goals"].float(), torch.nan)
        self.time_s += time.perf_counter() - t0
        return self._last.clone()

    def walk_anchors(self) -> torch.Tensor | None:
        """The valid candidates of the last inpainting call ``[B, k, 2]`` (NaN elsewhere)."""
        return None if self._candidates is None else self._candidates.clone()

    def stats(self) -> dict[str, float]:
        """Counters for the run summary."""
        return {"calls": self.calls, "fallbacks": self.fallbacks, "valid_fraction": round(self.valid_fraction, 4),
                "time_s": round(self.time_s, 3)}

    def state_dict(self) -> dict:
        state = super().state_dict()
        state.update(batches=self.batches, calls=self.calls, candidates=self.candidates, valid=self.valid,
                     last=self._last, candidates_last=self._candidates, inpainting_generator=self.inpainting.generator.get_state(),
                     selector_generator=None if self.selector is None else self.selector.generator.get_state(),
                     fallbacks=self.fallbacks, time_s=self.time_s)
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.batches, self.calls = state["batches"], state["calls"]
        self.candidates, self.valid, self._last = state["candidates"], state["valid"], state["last"]
        self._candidates = state.get("candidates_last")
        self.time_s = state.get("time_s", 0.0)  # a checkpoint written before it was kept: counted from here
        self.inpainting.generator.set_state(state["inpainting_generator"])
        if state["selector_generator"] is not None:
            self._selector_state = (state["selector_generator"], state["fallbacks"])
