"""Run configuration: nested dataclasses, ``key=value`` overrides, JSON round trip."""

from __future__ import annotations

import dataclasses
import difflib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pidcrl.agent import AIMConfig, SACConfig
from pidcrl.curricula import CURRICULA, OutpaceConfig, PIDCRLConfig
from pidcrl.mazes import get_maze
from pidcrl.overrides import ConfigError, _tuples, apply_overrides

__all__ = ["TrainConfig", "apply_overrides", "ConfigError", "CURRICULA"]



@dataclass
class TrainConfig:
    """One training run.

    Attributes:
        maze: registered maze name.
        curriculum: ``"none"`` (aim straight at the final goal) or ``"outpace"``.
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
        agent: SAC settings.
        aim: AIM settings.
        outpace: OUTPACE settings (used when ``curriculum="outpace"``).
        pidcrl: PIDCRL settings (used when ``curriculum="pidcrl"``).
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
    agent: SACConfig = field(default_factory=SACConfig)
    aim: AIMConfig = field(default_factory=AIMConfig)
    outpace: OutpaceConfig = field(default_factory=OutpaceConfig)
    pidcrl: PIDCRLConfig = field(default_factory=PIDCRLConfig)

    def validate(self) -> "TrainConfig":
        """Checks values a user can get wrong; raises :class:`ConfigError` naming the fix."""
        try:
            get_maze(self.maze)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        positive = {
            "total_steps": self.total_steps, "num_envs": self.num_envs, "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes, "num_threads": self.num_threads,
            "agent.batch_size": self.agent.batch_size, "agent.buffer_size": self.agent.buffer_size,
            "agent.actor_update_every": self.agent.actor_update_every, "aim.batch_size": self.aim.batch_size,
            "aim.every_frames": self.aim.every_frames, "aim.buffer_size": self.aim.buffer_size,
        }
        for key, value in positive.items():
            if value <= 0:
                raise ConfigError(f"{key} must be positive, got {value}; set {key}=<a positive number>")
        for key, value in {"checkpoint_every": self.checkpoint_every, "agent.init_random_frames": self.agent.init_random_frames,
                           "aim.updates": self.aim.updates, "stop_after_solved": self.stop_after_solved}.items():
            if value < 0:
                raise ConfigError(f"{key} must be >= 0, got {value}")
        if self.random_walk < 0 or self.random_walk_every <= 0:
            raise ConfigError("random_walk must be >= 0 and random_walk_every positive")
        if not 0.0 <= self.random_walk_buffer < 1.0:
            raise ConfigError(f"random_walk_buffer must be in [0, 1) (a share of each batch), got {self.random_walk_buffer}")
        if self.random_walk_anchor not in ("agent", "candidates"):
            raise ConfigError(f"random_walk_anchor must be 'agent' or 'candidates', got {self.random_walk_anchor!r}")
        self.agent.validate()
        if self.aim.her_strategy not in ("future", "final", "episode", "random"):
            raise ConfigError(f"aim.her_strategy must be future, final, episode or random, got {self.aim.her_strategy!r}")
        if self.logger not in ("csv", "tensorboard"):
            raise ConfigError(f"logger must be 'csv' or 'tensorboard', got {self.logger!r}")
        if self.curriculum not in CURRICULA:
            close = difflib.get_close_matches(self.curriculum, CURRICULA, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown curriculum {self.curriculum!r}.{hint} Known: {', '.join(CURRICULA)}")
        if self.outpace.classifier not in ("kernel", "meta_nml"):
            raise ConfigError(f"outpace.classifier must be 'kernel' or 'meta_nml', got {self.outpace.classifier!r}")
        for key in ("pool_size", "stride", "refresh_every", "top_k"):
            if getattr(self.outpace, key) <= 0:
                raise ConfigError(f"outpace.{key} must be positive, got {getattr(self.outpace, key)}")
        if self.curriculum == "pidcrl":
            self.pidcrl.validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        data = dict(data)
        agent = SACConfig(**_tuples(data.pop("agent", {})))
        aim = AIMConfig(**_tuples(data.pop("aim", {})))
        outpace = OutpaceConfig(**_tuples(data.pop("outpace", {})))
        pidcrl = PIDCRLConfig(**_tuples(data.pop("pidcrl", {})))
        return cls(agent=agent, aim=aim, outpace=outpace, pidcrl=pidcrl, **data)

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))
