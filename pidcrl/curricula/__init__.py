"""Goal curricula behind one interface: none, the teacher (OUTPACE) and PIDCRL."""

from pidcrl.curricula.base import AgentNetworks, Curriculum, NoCurriculum, episode_positions
from pidcrl.curricula.outpace import OUTPACE, KernelGoalClassifier, OutpaceConfig, candidate_states

from pidcrl.curricula.pidcrl import PIDCRL, PIDCRLConfig, shipped_checkpoint

__all__ = ["AgentNetworks", "Curriculum", "NoCurriculum", "OUTPACE", "OutpaceConfig", "KernelGoalClassifier",
           "PIDCRL", "PIDCRLConfig", "shipped_checkpoint", "candidate_states", "episode_positions",
           "make_curriculum", "CURRICULA"]

CURRICULA = ("none", "outpace", "pidcrl")


def make_curriculum(name: str, spec, *, seed: int = 0, outpace: OutpaceConfig | None = None,
                    pidcrl: PIDCRLConfig | None = None) -> Curriculum:
    """The curriculum called ``name`` (one of :data:`CURRICULA`)."""
    if name == "none":
        return NoCurriculum(spec, seed=seed)
    if name == "outpace":
        return OUTPACE(spec, outpace, seed=seed)
    if name == "pidcrl":
        return PIDCRL(spec, pidcrl, seed=seed)
    raise ValueError(f"unknown curriculum {name!r}; known: {', '.join(CURRICULA)}")
