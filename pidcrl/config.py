"""Run configuration: nested dataclasses, ``key=value`` overrides, JSON round trip."""

from __future__ import annotations

import dataclasses
import difflib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pidcrl.agent import AIMConfig, SACConfig
from pidcrl.checkpoint import atomic_write_bytes
from pidcrl.curricula import (CURRICULA, ALPGMMConfig, GoalGANConfig, HGGConfig, OutpaceConfig, PIDCRLConfig,
                              VDSConfig)
from pidcrl.curricula.pidcrl import shipped_checkpoint
from pidcrl.hardware import check_device
from pidcrl.mazes import get_maze
from pidcrl.overrides import AT_LEAST_ONE, NON_NEGATIVE, SEED, ConfigError, Range, apply_overrides, check_numbers, config_from_dict
from pidcrl.palette.model import PaletteCheckpointError

__all__ = ["TrainConfig", "apply_overrides", "ConfigError", "CURRICULA"]


@dataclass
class TrainConfig:
    """One training run.

    Attributes:
        maze: registered maze name.
        curriculum: ``"none"`` (aim straight at the final goal), ``"outpace"``, ``"pidcrl"``,
            ``"hgg"``, ``"alp_gmm"``, ``"vds"``, ``"goal_gan"`` (or another registered one).
        seed: seed of torch, numpy and the envs.
        total_steps: environment steps of the run.
        num_envs: env copies collected together (episodes stay aligned: one batch is one
            episode of every copy).
        eval_every: environment steps between evaluations.
        eval_episodes: deterministic test episodes on the final goal per evaluation.
        checkpoint_every: environment steps between checkpoints (0: only at the end).
        logger: ``"csv"`` or ``"tensorboard"`` for the torchrl logger of training scalars.
        num_threads: torch threads for the learner's updates (acting always uses one).
        random_walk: after reaching its goal, a training episode goes on with random-walk goals
            (achieved position + U(-r, r)^2, OUTPACE's exploration); 0 disables it.
        random_walk_every: steps between two random-walk goals.
        random_walk_anchor: ``"agent"`` (the walk centres on the agent's position, OUTPACE's) or
            ``"candidates"`` (on the curriculum's candidate nearest the agent, the reference's
            PIDCRL loop; curricula without candidates fall back on the agent).
        random_walk_resample_on_reach: also resample a random-walk goal as soon as it is reached
            (the reference's PIDCRL loop).
        random_walk_buffer: share of every SAC batch drawn from a buffer of their own that holds
            the random-walk transitions (which then stay out of the main and AIM buffers; the
            reference: 0.2); 0: every transition in one buffer.
        record: record every training episode to ``<run_dir>/dataset`` (the teacher's dataset).
        stop_after_solved: end the run after this many consecutive evaluations at success 1.0
            (0: run the whole budget); the summary says why the run ended.
        device: where the networks, the replay buffers (their sampling and HER relabelling), AIM
            and Palette run: ``auto`` (CUDA when torch sees a GPU, else the CPU), ``cpu``,
            ``cuda`` or ``cuda:N``. The envs stay on the CPU; a collected batch moves once.
            ``agent.update=fast`` is CPU-only (on CUDA the agent takes torchrl's ``SACLoss`` path).
        overlap_curriculum: run the curriculum's network-free work (PIDCRL: heatmaps, inpainting,
            marker recovery) on a thread of its own while the learner updates, each on one core;
            the selection runs after the join, so a selector that reads the critic or AIM sees
            the networks after this batch's updates (average: the same goals as without overlap).
            ``curriculum_time_s`` in the summary then counts only the wait.
        agent: SAC settings.
        aim: AIM settings.
        outpace: OUTPACE settings (used when ``curriculum="outpace"``).
        pidcrl: PIDCRL settings (used when ``curriculum="pidcrl"``).
        hgg: HGG settings (``curriculum="hgg"``).
        alp_gmm: ALP-GMM settings (``curriculum="alp_gmm"``).
        vds: VDS settings (``curriculum="vds"``).
        goal_gan: GoalGAN settings (``curriculum="goal_gan"``).
    """

    maze: str = "PointUMaze"
    curriculum: str = "none"
    seed: int = 0
    total_steps: int = 40_000
    num_envs: int = 1
    eval_every: int = 1000
    eval_episodes: int = 10
    checkpoint_every: int = 10_000
    logger: str = "csv"
    num_threads: int = 2
    random_walk: float = 2.5
    random_walk_every: int = 10
    random_walk_anchor: str = "agent"
    random_walk_resample_on_reach: bool = False
    random_walk_buffer: float = 0.0
    record: bool = False
    stop_after_solved: int = 0
    overlap_curriculum: bool = False
    device: str = "auto"
    agent: SACConfig = field(default_factory=SACConfig)
    aim: AIMConfig = field(default_factory=AIMConfig)
    outpace: OutpaceConfig = field(default_factory=OutpaceConfig)
    pidcrl: PIDCRLConfig = field(default_factory=PIDCRLConfig)
    hgg: HGGConfig = field(default_factory=HGGConfig)
    alp_gmm: ALPGMMConfig = field(default_factory=ALPGMMConfig)
    vds: VDSConfig = field(default_factory=VDSConfig)
    goal_gan: GoalGANConfig = field(default_factory=GoalGANConfig)

    def validate(self) -> "TrainConfig":
        """Checks values a user can get wrong; raises :class:`ConfigError` naming the fix."""
        try:
            get_maze(self.maze)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        check_numbers(self, seed=SEED, total_steps=AT_LEAST_ONE, num_envs=AT_LEAST_ONE, eval_every=AT_LEAST_ONE,
                      eval_episodes=AT_LEAST_ONE, checkpoint_every=NON_NEGATIVE, num_threads=AT_LEAST_ONE,
                      random_walk=NON_NEGATIVE, random_walk_every=AT_LEAST_ONE, stop_after_solved=NON_NEGATIVE,
                      random_walk_buffer=Range(0, 1, open_high=True))
        check_device(self.device)
        if self.random_walk_anchor not in ("agent", "candidates"):
            raise ConfigError(f"random_walk_anchor must be 'agent' or 'candidates', got {self.random_walk_anchor!r}")
        if self.logger not in ("csv", "tensorboard"):
            raise ConfigError(f"logger must be 'csv' or 'tensorboard', got {self.logger!r}")
        if self.curriculum not in CURRICULA:
            close = difflib.get_close_matches(self.curriculum, list(CURRICULA), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown curriculum {self.curriculum!r}.{hint} Known: {', '.join(CURRICULA)}")
        for f in dataclasses.fields(self):  # every section: the agent, AIM and each curriculum's
            if dataclasses.is_dataclass(section := getattr(self, f.name)):
                section.validate()
        if self.curriculum == "pidcrl" and not self.pidcrl.checkpoint:
            try:
                shipped_checkpoint(get_maze(self.maze))
            except PaletteCheckpointError as err:
                raise ConfigError(str(err)) from None
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def sections(self) -> dict[str, Any]:
        """The nested settings by name (``agent``, ``aim``, ``outpace``, ``pidcrl``, ...): what
        :func:`~pidcrl.curricula.make_curriculum` takes, each curriculum its own section."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if dataclasses.is_dataclass(getattr(self, f.name))}

    def save(self, path: str | Path) -> None:
        atomic_write_bytes(path, (json.dumps(self.to_dict(), indent=2) + "\n").encode())

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        """From a (JSON) dict: nested sections built generically, keys it lacks at their
        defaults, an unknown key refused (:func:`~pidcrl.overrides.config_from_dict`)."""
        return config_from_dict(cls, data)

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))
