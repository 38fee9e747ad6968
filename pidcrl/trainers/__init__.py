"""pidcrl inside torchrl's own trainers (``torchrl.trainers``): the curriculum, AIM and the
evaluation as ``TrainerHookBase`` hooks, and PIDCRL on the stock ``SACTrainer``."""

from pidcrl.trainers.hooks import AIMHook, CurriculumHook, EvaluationHook
from pidcrl.trainers.sac import TrainerRun, make_sac_trainer, sac_trainer_config, train_with_sac_trainer

__all__ = ["CurriculumHook", "AIMHook", "EvaluationHook", "TrainerRun", "make_sac_trainer", "sac_trainer_config",
           "train_with_sac_trainer"]
