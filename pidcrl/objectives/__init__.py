"""Loss modules beside torchrl's own (``SACLoss`` is used as it is)."""

from pidcrl.objectives.aim import AIMLoss, make_aim_potential

__all__ = ["AIMLoss", "make_aim_potential"]
