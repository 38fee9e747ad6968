"""PIDCRL on torchrl's stock ``SACTrainer`` (``torchrl.trainers.algorithms``), from a
:class:`~pidcrl.config.TrainConfig`: the recipes' ``trainer`` phase.

:func:`make_sac_trainer` assembles what a TorchRL project's SAC trainer holds, a ``Collector``,
a replay buffer behind torchrl's ``SelectKeys`` and ``ReplayBufferTrainer`` hooks, ``SACLoss``
under one Adam and ``SoftUpdate``, and adds pidcrl's hooks (:mod:`pidcrl.trainers.hooks`). It
builds the same parts as pidcrl's loop (:func:`pidcrl.train.train`), in the same order from the
same seed, so both start from the same networks, and runs them with the config's settings except
where the stock trainer updates its own way:

* Every optimisation step updates the critic, the actor and the temperature together
  (``SACTrainer`` backpropagates the sum of ``SACLoss``'s terms into one optimiser); the loop
  updates the actor, the temperature and the target networks once every
  ``agent.actor_update_every`` (2) critic steps.
* The temperature is ``SACLoss``'s loss on log-alpha under that Adam at ``agent.lr``, in place
  of the reference's SGD step on alpha itself (``agent.alpha_update`` and ``agent.alpha_lr``
  are not used).
* The target networks take a soft step after every optimisation step, with
  ``agent.tau / agent.actor_update_every`` (0.005 by default): the loop's rate per env step.
* Each step samples its own batch of ``agent.batch_size`` (HER relabels 80 % of it); the loop
  samples all of a batch's updates at once and shuffles them. The update is ``SACLoss`` itself
  (``agent.update`` is set to ``"plain"``): the fast update path is the loop's.
* Nothing is checkpointed: torchrl's ``Checkpoint`` could save the trainer and the hooks have
  state dicts, but a resumed run would not equal an uninterrupted one bit for bit, which is what
  ``pidcrl train --resume`` gives; a trainer run that stops starts again.

The replay buffer keeps what the loop's keeps (:data:`pidcrl.batches.STORED_KEYS`, plus the
collector's trajectory ids) and gets every batch from the first, random, one: ``SACTrainer``'s own
``replay_buffer=`` argument extends the buffer at ``pre_epoch``, which the trainer runs only once
``init_random_frames`` have been collected, so the random episodes would never be stored.
``overlap_curriculum``, ``random_walk_buffer``, ``record`` and ``agent.bf16`` belong to the loop
and are refused.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torchrl.data import ReplayBuffer
from torchrl.record.loggers import get_logger
from torchrl.trainers import ReplayBufferTrainer, SelectKeys
from torchrl.trainers.algorithms import SACTrainer

from pidcrl.agent import make_aim, make_her_replay_buffer, make_sac_agent
from pidcrl.batches import STORED_KEYS
from pidcrl.config import ConfigError, TrainConfig
from pidcrl.curricula import make_curriculum
from pidcrl.hardware import code_commit
from pidcrl.mazes import get_maze
from pidcrl.run_state import check_run_dir, finish_run, prepare_run_dir, run_lock
from pidcrl.train import make_curriculum_goal, make_run_collector, make_run_envs, seed_run
from pidcrl.trainers.hooks import AIMHook, CurriculumHook, EvaluationHook

__all__ = ["TrainerRun", "sac_trainer_config", "make_sac_trainer", "train_with_sac_trainer"]


@dataclass
class TrainerRun:
    """A stock ``SACTrainer`` with pidcrl's hooks registered, and those hooks."""

    trainer: SACTrainer
    curriculum: CurriculumHook
    aim: AIMHook
    evaluation: EvaluationHook
    replay: ReplayBuffer


def sac_trainer_config(cfg: TrainConfig) -> TrainConfig:
    """A validated copy of ``cfg`` for the stock trainer (``agent.update="plain"``: it runs
    ``SACLoss``).

    Raises:
        ConfigError: for a setting only pidcrl's loop has, naming it.
    """
    cfg = TrainConfig.from_dict(cfg.to_dict()).validate()
    loop_only = {"overlap_curriculum=true": cfg.overlap_curriculum, "random_walk_buffer > 0": cfg.random_walk_buffer > 0,
                 "record=true": cfg.record, "agent.bf16=true": cfg.agent.bf16}
    bad = [name for name, on in loop_only.items() if on]
    if bad:
        raise ConfigError(f"{', '.join(bad)}: only pidcrl's own loop has this; drop it for torchrl's SACTrainer "
                          "(the trainer phase), or run the pidcrl phase")
    cfg.agent.update = "plain"
    return cfg


def make_sac_trainer(cfg: TrainConfig, *, run_dir: str | Path | None = None, progress: bool = True) -> TrainerRun:
    """torchrl's ``SACTrainer`` for ``cfg`` (see :func:`sac_trainer_config`) with the curriculum,
    AIM and evaluation hooks registered; with ``run_dir`` the hooks write ``curriculum.csv`` and
    ``eval.csv`` there when the trainer starts. Seeds the process like pidcrl's loop. Writes
    nothing itself; the trainer has no logger (set ``trainer.logger`` before ``train()``)."""
    cfg = sac_trainer_config(cfg)
    spec = get_maze(cfg.maze)
    seed_run(cfg.seed)
    agent_cfg = dataclasses.replace(cfg.agent, tau=cfg.agent.tau / cfg.agent.actor_update_every)
    # the loop's order of construction (and of random draws)
    env, eval_env = make_run_envs(cfg, spec)
    agent = make_sac_agent(env, spec, agent_cfg)
    aim_loss, aim_optim, aim_buffer = make_aim(spec, cfg.aim, cfg.agent)
    replay = make_her_replay_buffer(spec, cfg.agent, batch_size=cfg.agent.batch_size)
    curriculum = make_curriculum(cfg.curriculum, spec, seed=cfg.seed, **cfg.sections())
    goal_transform = make_curriculum_goal(cfg, spec, curriculum)
    env.append_transform(goal_transform)
    collector = make_run_collector(cfg, spec, env, agent.actor)

    frames_per_batch = cfg.num_envs * spec.horizon
    trainer = SACTrainer(
        collector=collector,
        total_frames=cfg.total_steps,
        frame_skip=1,
        optim_steps_per_batch=int(frames_per_batch * cfg.agent.utd_ratio),
        loss_module=agent.loss,
        optimizer=torch.optim.Adam(agent.loss.parameters(), lr=cfg.agent.lr, fused=True),
        target_net_updater=agent.target_updater,
        progress_bar=progress,
        log_interval=0,  # the losses of every batch, as the loop logs them
        enable_logging=False,  # its reward and UTD logs need torchrl's own replay path and a RewardSum
    )
    run_dir = None if run_dir is None else Path(run_dir)
    curriculum_hook = CurriculumHook(curriculum, goal_transform, aim_loss=aim_loss,
                                     random_walk_anchor=cfg.random_walk_anchor, num_threads=cfg.num_threads,
                                     goals_csv=run_dir and run_dir / "curriculum.csv")
    curriculum_hook.register(trainer)
    SelectKeys([*STORED_KEYS, ("collector", "traj_ids")]).register(trainer)
    buffer_hook = ReplayBufferTrainer(replay, flatten_tensordicts=True)
    trainer.register_op("batch_process", buffer_hook.extend)
    trainer.register_op("process_optim_batch", buffer_hook.sample)
    trainer.register_module("replay_buffer", buffer_hook)
    aim_hook = AIMHook(aim_loss, aim_optim, aim_buffer, every_frames=cfg.aim.every_frames, updates=cfg.aim.updates,
                       batch_size=cfg.aim.batch_size,
                       success_threshold=spec.distance_threshold if cfg.agent.terminal_on_success else None)
    aim_hook.register(trainer)
    # the loop's threads: cfg.num_threads for the updates, one for acting and evaluating
    trainer.register_op("pre_optim_steps", lambda: torch.set_num_threads(cfg.num_threads))
    trainer.register_op("post_steps", lambda: torch.set_num_threads(1))
    evaluation = EvaluationHook(eval_env, agent.actor, every_frames=cfg.eval_every, max_steps=spec.horizon,
                                eval_csv=run_dir and run_dir / "eval.csv", stop_after_solved=cfg.stop_after_solved)
    evaluation.register(trainer)
    return TrainerRun(trainer=trainer, curriculum=curriculum_hook, aim=aim_hook, evaluation=evaluation, replay=replay)


def train_with_sac_trainer(cfg: TrainConfig, run_dir: str | Path, *, overwrite: bool = False,
                           progress: bool = True) -> Path:
    """Trains ``cfg`` with torchrl's ``SACTrainer`` and pidcrl's hooks (:func:`make_sac_trainer`)
    and writes a run directory that ``pidcrl report`` reads: ``config.json``, ``eval.csv``,
    ``curriculum.csv``, ``success.png``, ``curriculum.png``, ``summary.json`` and torchrl logs
    (no checkpoint). Like :func:`pidcrl.train.train`, it writes nothing until every part is
    built. Returns the path of ``eval.csv``.

    Raises:
        ConfigError: for a bad config, a setting only pidcrl's loop has, or a ``run_dir`` that
            holds another run (without ``overwrite``).
    """
    code = code_commit()  # the code this process loaded, before a checkout can move on
    run_dir = Path(run_dir)
    cfg = sac_trainer_config(cfg)
    with run_lock(run_dir):  # a second process on the same run is refused
        check_run_dir(run_dir, overwrite=overwrite, resumable=False)
        run = make_sac_trainer(cfg, run_dir=run_dir, progress=progress)
        prepare_run_dir(run_dir, cfg, overwrite=overwrite)
        run.trainer.logger = get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs")
        start = time.perf_counter()
        run.trainer.train()
        finish_run(run_dir, cfg, {
            "steps": int(run.trainer.collected_frames), "wall_time_s": round(time.perf_counter() - start, 3),
            "stopped": run.evaluation.stopped or "step budget",
            "curriculum_time_s": round(run.curriculum.time_s, 3), "eval_time_s": round(run.evaluation.time_s, 3),
            "overlap_curriculum": False, "trainer": "torchrl.trainers.algorithms.SACTrainer",
            "target_tau_per_step": cfg.agent.tau / cfg.agent.actor_update_every,
            "code": [{"from_step": 0, **code}]}, curriculum=run.curriculum.curriculum)
    return run_dir / "eval.csv"
