"""Loss modules beside torchrl's own (``SACLoss`` is used as it is), and a faster SAC update
with ``SACLoss``'s semantics."""

from pidcrl.objectives.aim import AIMLoss, make_aim_potential
from pidcrl.objectives.fast_sac import FastActor, FastSACUpdate, SACBatch, sac_batch, sgd_alpha_step

__all__ = ["AIMLoss", "make_aim_potential", "FastActor", "FastSACUpdate", "SACBatch", "sac_batch", "sgd_alpha_step"]
