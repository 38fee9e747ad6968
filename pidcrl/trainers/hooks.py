"""PIDCRL's pieces as hooks of torchrl's own ``Trainer``: the curriculum, AIM and the evaluation.

Each hook is a ``torchrl.trainers.TrainerHookBase`` with ``register(trainer)``, for
``torchrl.trainers.Trainer`` and its algorithms (``SACTrainer``). They call what pidcrl's own
loop (:func:`pidcrl.train.train`) calls: any :class:`~pidcrl.curricula.Curriculum` and the
:class:`~pidcrl.transforms.CurriculumGoal` transform, :func:`~pidcrl.batches.train_aim` and
:func:`~pidcrl.batches.prepare_batch` with :class:`~pidcrl.objectives.AIMLoss`, and
:func:`~pidcrl.evaluation.evaluate`, writing the same ``curriculum.csv`` and ``eval.csv`` rows.

The trainer runs a collected batch through its stages in this order: the ``batch_process`` ops
(in the order they were registered, each may replace the batch), then, per optimisation step,
the ``process_optim_batch`` ops and the loss, then ``post_steps`` and ``post_steps_log``. So
register them in this order::

    CurriculumHook(...).register(trainer)   # batch_process: the batch as collected, [num_envs, T]
    # the replay buffer: extend at batch_process (ReplayBufferTrainer flattens the batch there),
    # sample at process_optim_batch
    AIMHook(...).register(trainer)          # batch_process: AIM's buffer and updates;
                                            # process_optim_batch: the AIM reward on the sample
    EvaluationHook(...).register(trainer)   # post_steps_log: after the updates of the batch

Each hook checks the first batch it gets and says which order it needs when it is wrong.
torchrl's own ``EvaluatorHook`` is not used: it runs the rollouts on a thread or process of its
own, from a snapshot of the weights, and reports returns and episode lengths; eval.csv needs the
success rate and final distance of the policy of the step, evaluated before the next batch.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from pidcrl.batches import STORED_KEYS, prepare_batch, train_aim
from pidcrl.curricula import AgentNetworks, Curriculum
from pidcrl.evaluation import episode_success, evaluate
from pidcrl.objectives import AIMLoss
from pidcrl.run_state import CURRICULUM_COLUMNS, EVAL_COLUMNS, append_rows, curriculum_rows, eval_row, solved_reason
from pidcrl.train import TrainingDivergedError
from pidcrl.transforms import CurriculumGoal

__all__ = ["CurriculumHook", "AIMHook", "EvaluationHook"]


class CurriculumHook(TrainerHookBase):
    """After each collected batch of whole episodes, a curriculum picks the next episodes' goals
    and they reach the env through its :class:`~pidcrl.transforms.CurriculumGoal` transform.

    Any :class:`~pidcrl.curricula.Curriculum` works (``NoCurriculum``, ``OUTPACE``, ``PIDCRL``,
    a registered one). Its first goals (:meth:`~pidcrl.curricula.Curriculum.initial_goals`) are
    set when the hook is registered. The batches must hold one whole episode of every env copy,
    each starting with a reset: build the collector with ``frames_per_batch=num_envs * horizon``
    and ``reset_at_each_iter=True``, on an env whose episodes last the horizon
    (``make_env(..., continuing_task=True)``, the default). The hook runs at ``batch_process``
    and must see the batch as collected: register it before the replay buffer's ``extend``.

    Args:
        curriculum: the curriculum.
        goal_transform: the ``CurriculumGoal`` on the collector's env.

    Keyword Args:
        aim_loss: the AIM loss a curriculum may read (PIDCRL's ``aim`` and ``aim_q`` selectors,
            OUTPACE's distance term); the SAC loss it reads is the trainer's ``loss_module``.
        random_walk_anchor: ``"agent"``, or ``"candidates"`` to centre the random walk after
            success on the curriculum's candidate nearest the agent (``TrainConfig.random_walk_anchor``).
        goals_csv: where to write ``curriculum.csv`` (each episode's goal and whether it was
            reached); ``None``: not written.
        num_threads: torch threads while the curriculum runs (PIDCRL's inpainting is a batch of
            k images), restored after; ``None``: left as they are.

    Attributes:
        frames: frames collected so far (the ``step`` of the rows).
        time_s: seconds spent in the curriculum.
    """

    def __init__(self, curriculum: Curriculum, goal_transform: CurriculumGoal, *, aim_loss: AIMLoss | None = None,
                 random_walk_anchor: str = "agent", goals_csv: str | Path | None = None,
                 num_threads: int | None = None):
        if random_walk_anchor not in ("agent", "candidates"):
            raise ValueError(f"random_walk_anchor must be 'agent' or 'candidates', got {random_walk_anchor!r}")
        if type(curriculum).learn is not Curriculum.learn:
            raise ValueError(f"the {curriculum.name} curriculum trains on the agent's batches (Curriculum.learn), which "
                             "these hooks do not pass it; run it with pidcrl's loop (its recipe phase, or pidcrl train)")
        self.curriculum, self.goal_transform, self.aim_loss = curriculum, goal_transform, aim_loss
        self.random_walk_anchor = random_walk_anchor
        self.goals_csv = None if goals_csv is None else Path(goals_csv)
        self.num_threads = num_threads
        self.networks: AgentNetworks | None = None
        self.frames, self.time_s = 0, 0.0

    def __call__(self, batch: TensorDictBase) -> None:
        """Next goals from the batch's episodes ``[num_envs, T]``, set on the env; the rows written."""
        _check_whole_episodes(batch)
        self.frames += batch.numel()
        t0 = time.perf_counter()
        threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            next_goals = self.curriculum.next_goals(batch, self.networks)
        finally:
            torch.set_num_threads(threads)
        self.time_s += time.perf_counter() - t0
        self.goal_transform.set_goals(
            next_goals, self.curriculum.walk_anchors() if self.random_walk_anchor == "candidates" else None)
        if self.goals_csv is not None:
            append_rows(self.goals_csv, curriculum_rows(self.frames, batch.get("desired_goal")[:, 0],
                                                        episode_success(batch)))

    def _setup(self) -> None:
        if self.goals_csv is not None and self.frames == 0:
            self.goals_csv.parent.mkdir(parents=True, exist_ok=True)
            append_rows(self.goals_csv, [CURRICULUM_COLUMNS], mode="w")

    def state_dict(self) -> dict[str, Any]:
        return {"curriculum": self.curriculum.state_dict(), "goal_transform": self.goal_transform.goal_state(),
                "frames": self.frames, "time_s": self.time_s}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.curriculum.load_state_dict(state_dict["curriculum"])
        self.goal_transform.load_goal_state(state_dict["goal_transform"])
        self.frames, self.time_s = int(state_dict["frames"]), float(state_dict["time_s"])

    def register(self, trainer: Trainer, name: str = "curriculum") -> None:
        """Sets the curriculum's first goals and registers the hook at ``batch_process``."""
        self.networks = AgentNetworks(sac_loss=trainer.loss_module, aim_loss=self.aim_loss)
        num_envs = self.goal_transform.parent.batch_size.numel() if self.goal_transform.parent is not None else 1
        self.goal_transform.set_goals(self.curriculum.initial_goals(num_envs))
        trainer.register_op("setup", self._setup)
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)


def _check_whole_episodes(batch: TensorDictBase) -> None:
    done = batch.get(("next", "done"))
    if batch.ndim == 2 and done.reshape(batch.shape)[:, -1].all() and not done.reshape(batch.shape)[:, :-1].any():
        return
    raise ValueError(
        f"CurriculumHook got a batch of shape {list(batch.shape)} that is not one whole episode of every env copy: "
        "build the Collector with frames_per_batch=num_envs * horizon and reset_at_each_iter=True on an env whose "
        "episodes last the horizon (make_env(..., continuing_task=True)), and register the hook before the replay "
        "buffer's extend, which flattens the batch")


class AIMHook(TrainerHookBase):
    """AIM (:class:`~pidcrl.objectives.AIMLoss`) inside a trainer.

    At ``batch_process`` every collected batch goes into AIM's own buffer, and AIM trains
    ``updates`` times every ``every_frames`` frames (:func:`~pidcrl.batches.train_aim`). At
    ``process_optim_batch`` each batch sampled for the loss becomes a SAC batch
    (:func:`~pidcrl.batches.prepare_batch`): the AIM reward replaces the env's sparse one in
    ``("next", "reward")``, the next goal is the transition's goal and, with
    ``success_threshold``, success is terminal. Register it after the replay buffer's
    ``sample`` hook, whose output it rewrites.

    Args:
        aim_loss: the AIM loss (:func:`pidcrl.agent.make_aim` builds it with the next two).
        aim_optim: its optimiser.
        aim_buffer: a replay buffer of recent transitions for AIM (a HER buffer).

    Keyword Args:
        every_frames: frames between two AIM phases (``AIMConfig.every_frames``).
        updates: AIM steps per phase (``AIMConfig.updates``).
        batch_size: AIM's batch size (``AIMConfig.batch_size``).
        success_threshold: mark transitions that end within this distance of their goal as
            terminal (``SACConfig.terminal_on_success``: ``spec.distance_threshold``); ``None``:
            leave ``terminated`` as sampled.

    Attributes:
        frames: frames collected so far.
    """

    def __init__(self, aim_loss: AIMLoss, aim_optim: torch.optim.Optimizer, aim_buffer, *, every_frames: int = 1000,
                 updates: int = 50, batch_size: int = 512, success_threshold: float | None = None):
        if every_frames < 1 or updates < 0 or batch_size < 1:
            raise ValueError("every_frames and batch_size must be >= 1 and updates >= 0")
        self.aim_loss, self.aim_optim, self.aim_buffer = aim_loss, aim_optim, aim_buffer
        self.every_frames, self.updates, self.batch_size = every_frames, updates, batch_size
        self.success_threshold = success_threshold
        self.frames, self.next_update = 0, every_frames

    def extend(self, batch: TensorDictBase) -> None:
        """AIM's buffer gets the batch's transitions; AIM trains when its frames are due."""
        self.aim_buffer.extend(batch.select(*STORED_KEYS).reshape(-1))
        self.frames += batch.numel()
        if self.frames >= self.next_update:
            self.next_update += self.every_frames
            train_aim(self.aim_loss, self.aim_optim, self.aim_buffer, updates=self.updates,
                      batch_size=self.batch_size, check=self._check_finite)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        """The sampled batch with the AIM reward (and the next goal and success flags) set."""
        if "index" not in batch.keys():
            raise ValueError(
                "AIMHook got a batch that was not sampled from a replay buffer (it has no 'index' entry), so the "
                "AIM reward would not reach the loss: register AIMHook after the replay buffer's sample hook "
                "(ReplayBufferTrainer's sample at process_optim_batch, or SACTrainer's replay_buffer=)")
        return prepare_batch(batch, aim_loss=self.aim_loss, success_threshold=self.success_threshold)

    def _check_finite(self, loss: torch.Tensor) -> None:
        if not torch.isfinite(loss).all():
            raise TrainingDivergedError(f"non-finite loss_aim after {self.frames} frames; lower aim.lr")

    def state_dict(self) -> dict[str, Any]:
        return {"aim_loss": self.aim_loss.state_dict(), "aim_optim": self.aim_optim.state_dict(),
                "aim_buffer": self.aim_buffer.state_dict(), "frames": self.frames, "next_update": self.next_update}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.aim_loss.load_state_dict(state_dict["aim_loss"])
        self.aim_optim.load_state_dict(state_dict["aim_optim"])
        self.aim_buffer.load_state_dict(state_dict["aim_buffer"])
        self.frames, self.next_update = int(state_dict["frames"]), int(state_dict["next_update"])

    def register(self, trainer: Trainer, name: str = "aim") -> None:
        """Registers :meth:`extend` at ``batch_process`` and the reward at ``process_optim_batch``."""
        trainer.register_op("batch_process", self.extend)
        trainer.register_op("process_optim_batch", self)
        trainer.register_module(name, self)


class EvaluationHook(TrainerHookBase):
    """Every ``every_frames`` collected frames, after that batch's updates: one deterministic
    episode on the final goal in every copy of ``eval_env`` (:func:`~pidcrl.evaluation.evaluate`),
    a row of ``eval.csv`` (what ``pidcrl report`` reads) and ``eval/success_rate`` and
    ``eval/final_distance`` in the trainer's logger.

    Args:
        eval_env: the evaluation env, built with ``continuing_task=False`` (its copies are the
            test episodes).
        policy: what acts (the actor; evaluated deterministically).

    Keyword Args:
        every_frames: frames between two evaluations (``TrainConfig.eval_every``).
        max_steps: the episode length (the maze's horizon).
        eval_csv: where to write ``eval.csv``; ``None``: not written.
        stop_after_solved: ask the trainer to stop (``Trainer.request_stop``) after this many
            consecutive evaluations at success 1.0; 0: never.

    Attributes:
        next_eval: the step of the next evaluation.
        time_s: seconds spent evaluating.
        stopped: why the hook stopped the run (``None``: it did not).
    """

    def __init__(self, eval_env, policy, *, every_frames: int, max_steps: int, eval_csv: str | Path | None = None,
                 stop_after_solved: int = 0):
        if every_frames < 1 or max_steps < 1 or stop_after_solved < 0:
            raise ValueError("every_frames and max_steps must be >= 1 and stop_after_solved >= 0")
        self.eval_env, self.policy = eval_env, policy
        self.every_frames, self.max_steps, self.stop_after_solved = every_frames, max_steps, stop_after_solved
        self.eval_csv = None if eval_csv is None else Path(eval_csv)
        self.next_eval, self.solved_streak, self.time_s, self.elapsed = every_frames, 0, 0.0, 0.0
        self.stopped: str | None = None
        self._trainer: Trainer | None = None
        self._start = time.perf_counter()

    def __call__(self, batch: TensorDictBase) -> None:
        """The evaluations due at the trainer's frame count (none, one, or several)."""
        frames = self._trainer.collected_frames
        if frames < self.next_eval:
            return
        train_success = episode_success(batch).float().mean().item()
        logger = self._trainer.logger
        while frames >= self.next_eval:
            t0 = time.perf_counter()
            result = evaluate(self.eval_env, self.policy, max_steps=self.max_steps)
            self.time_s += time.perf_counter() - t0
            self.solved_streak = self.solved_streak + 1 if result["success_rate"] >= 1.0 else 0
            self.elapsed = time.perf_counter() - self._start
            if self.eval_csv is not None:
                append_rows(self.eval_csv, [eval_row(self.next_eval, result, train_success=train_success,
                                                     wall_time_s=self.elapsed)])
            if logger is not None:
                for key in ("success_rate", "final_distance"):
                    logger.log_scalar(f"eval/{key}", result[key], step=self.next_eval)
            self.next_eval += self.every_frames
        if 0 < self.stop_after_solved <= self.solved_streak:
            self.stopped = solved_reason(self.stop_after_solved)
            self._trainer.request_stop(self.stopped)

    def _setup(self) -> None:
        self._start = time.perf_counter() - self.elapsed
        if self.eval_csv is not None and self.next_eval == self.every_frames:
            self.eval_csv.parent.mkdir(parents=True, exist_ok=True)
            append_rows(self.eval_csv, [EVAL_COLUMNS], mode="w")

    def state_dict(self) -> dict[str, Any]:
        return {"next_eval": self.next_eval, "solved_streak": self.solved_streak, "time_s": self.time_s,
                "elapsed": self.elapsed}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.next_eval, self.solved_streak = int(state_dict["next_eval"]), int(state_dict["solved_streak"])
        self.time_s, self.elapsed = float(state_dict["time_s"]), float(state_dict["elapsed"])

    def register(self, trainer: Trainer, name: str = "evaluation") -> None:
        """Registers the evaluation at ``post_steps_log`` (and the clock and header at ``setup``)."""
        self._trainer = trainer
        trainer.register_op("setup", self._setup)
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)
