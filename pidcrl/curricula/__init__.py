"""Goal curricula: the teacher (OUTPACE), none, and (later) PIDCRL, behind one interface."""

from pidcrl.curricula.base import AgentNetworks, Curriculum, NoCurriculum, episode_positions
from pidcrl.curricula.outpace import OUTPACE, KernelGoalClassifier, OutpaceConfig, candidate_states

__all__ = ["AgentNetworks", "Curriculum", "NoCurriculum", "OUTPACE", "OutpaceConfig", "KernelGoalClassifier",
           "candidate_states", "episode_positions", "make_curriculum"]


def make_curriculum(name: str, spec, *, seed: int = 0, outpace: OutpaceConfig | None = None) -> Curriculum:
    """The curriculum called ``name`` (``"none"`` or ``"outpace"``)."""
    if name == "none":
        return NoCurriculum(spec, seed=seed)
    if name == "outpace":
        return OUTPACE(spec, outpace, seed=seed)
    raise ValueError(f"unknown curriculum {name!r}; known: 'none', 'outpace'")
