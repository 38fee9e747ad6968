"""Goal curricula behind one interface: none, the teacher (OUTPACE), PIDCRL and the paper's
baselines HGG, ALP-GMM, VDS and GoalGAN."""

import inspect

from pidcrl.curricula.alp_gmm import ALPGMM, ALPGMMConfig
from pidcrl.curricula.base import (AgentNetworks, Curriculum, NoCurriculum, episode_outcomes, episode_positions,
                                   free_space_goals, uniform_goals)
from pidcrl.curricula.goal_gan import GoalGAN, GoalGANConfig
from pidcrl.curricula.hgg import HGG, HGGConfig
from pidcrl.curricula.outpace import OUTPACE, KernelGoalClassifier, OutpaceConfig, candidate_states
from pidcrl.curricula.pidcrl import PIDCRL, PIDCRLConfig, shipped_checkpoint
from pidcrl.curricula.vds import VDS, VDSConfig

__all__ = ["AgentNetworks", "Curriculum", "NoCurriculum", "OUTPACE", "OutpaceConfig", "KernelGoalClassifier",
           "PIDCRL", "PIDCRLConfig", "shipped_checkpoint", "HGG", "HGGConfig", "ALPGMM", "ALPGMMConfig", "VDS",
           "VDSConfig", "GoalGAN", "GoalGANConfig", "candidate_states", "episode_positions", "episode_outcomes",
           "free_space_goals", "uniform_goals", "make_curriculum", "register_curriculum", "CURRICULA"]

#: Registered curricula: name -> (class, the TrainConfig section holding its settings or None).
CURRICULA: dict[str, tuple[type[Curriculum], str | None]] = {}


def register_curriculum(name: str, cls: type[Curriculum], *, config: str | None = None, overwrite: bool = False) -> None:
    """Makes ``cls`` selectable as ``curriculum=name``; ``config`` names the ``TrainConfig``
    section whose dataclass is passed to it (``cls(spec, settings, seed=...)``), ``None`` for a
    curriculum without settings (``cls(spec, seed=...)``)."""
    if name in CURRICULA and not overwrite:
        raise ValueError(f"a curriculum named {name!r} is registered already; pass overwrite=True to replace it")
    CURRICULA[name] = (cls, config)


register_curriculum("none", NoCurriculum)
register_curriculum("outpace", OUTPACE, config="outpace")
register_curriculum("pidcrl", PIDCRL, config="pidcrl")
register_curriculum("hgg", HGG, config="hgg")
register_curriculum("alp_gmm", ALPGMM, config="alp_gmm")
register_curriculum("vds", VDS, config="vds")
register_curriculum("goal_gan", GoalGAN, config="goal_gan")


def make_curriculum(name: str, spec, *, seed: int = 0, device=None, **settings) -> Curriculum:
    """The curriculum registered as ``name`` (:data:`CURRICULA`); ``settings`` are the config
    sections by name (``outpace=OutpaceConfig(...)``, ``pidcrl=...``), each curriculum takes its own.
    ``device`` (the run's) goes to a curriculum whose constructor takes one (PIDCRL: where Palette
    runs); the others work on the CPU and move what they give the agent's networks."""
    if name not in CURRICULA:
        raise ValueError(f"unknown curriculum {name!r}; known: {', '.join(CURRICULA)}")
    cls, section = CURRICULA[name]
    kwargs = {"seed": seed}
    if device is not None and "device" in inspect.signature(cls.__init__).parameters:
        kwargs["device"] = device
    if section is None:
        return cls(spec, **kwargs)
    return cls(spec, settings.get(section), **kwargs)
