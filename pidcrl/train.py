"""The training loop: SAC + HER + AIM on a point maze, evaluated on the final goal.

A plain loop in the style of torchrl's sota-implementations: a ``Collector`` gathers one
episode from every env copy per batch (episodes stay aligned, so the HER buffer receives whole
episodes), then the learner does ``utd_ratio`` SAC updates per collected step on HER batches
whose reward is recomputed by the current AIM potential, and trains AIM ``aim.updates`` times
every ``aim.every_frames`` steps.
"""

from __future__ import annotations

import random
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm
from torchrl.collectors import Collector
from torchrl.record.loggers import get_logger

from pidcrl.agent import make_aim, make_her_replay_buffer, make_sac_agent
from pidcrl.batches import (STORED_KEYS, mark_success_terminal, sample_batches, split_random_walk, train_aim,
                            training_batches)
from pidcrl.config import TrainConfig
from pidcrl.curricula import AgentNetworks, Curriculum, episode_outcomes, episode_positions, make_curriculum
from pidcrl.dataset import TrajectoryRecorder
from pidcrl.envs.torchrl_env import make_env
from pidcrl.evaluation import evaluate
from pidcrl.hardware import code_commit, resolve_device
from pidcrl.mazes import MazeSpec, get_maze
from pidcrl.run_state import (CURRICULUM_COLUMNS, EVAL_COLUMNS, RunParts, append_rows, check_run_dir, curriculum_rows,
                              eval_row, finish_run, has_checkpoint, load_run_checkpoint, prepare_run_dir, run_lock,
                              save_run, solved_reason, truncate_after)
from pidcrl.transforms import CurriculumGoal

# the run's directory and state live in pidcrl.run_state, the learner's batches in pidcrl.batches;
# their public names are re-exported here, where the loop's users look for them
__all__ = ["train", "TrainingDivergedError", "seed_run", "make_run_envs", "make_curriculum_goal", "make_run_collector", "prepare_run_dir",
           "has_checkpoint", "load_run_checkpoint", "sample_batches", "training_batches", "split_random_walk",
           "mark_success_terminal", "STORED_KEYS", "EVAL_COLUMNS", "CURRICULUM_COLUMNS"]


class TrainingDivergedError(RuntimeError):
    """A non-finite loss or Q-value: the run stops and its last good checkpoint is kept."""


def seed_run(seed: int) -> None:
    """Seeds torch, numpy and Python's ``random``, and sets one torch thread (acting is batch-1
    inference) with denormal floats flushed to zero: Adam's second moments and small gradients
    drift into denormals, which the CPU handles in slow microcode (flushing measured ~8% more
    updates/s)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)


def make_run_envs(cfg: TrainConfig, spec: MazeSpec):
    """A run's envs: ``(env, eval_env)``, the training env of ``cfg.num_envs`` copies and the
    evaluation env of ``cfg.eval_episodes`` copies (reaching the goal ends its episodes; seeded
    ``cfg.seed + 10000``)."""
    env = make_env(spec, num_envs=cfg.num_envs, seed=cfg.seed)
    eval_env = make_env(spec, num_envs=cfg.eval_episodes, continuing_task=False, seed=cfg.seed + 10_000)
    return env, eval_env


def make_curriculum_goal(cfg: TrainConfig, spec: MazeSpec, curriculum: Curriculum) -> CurriculumGoal:
    """The run's :class:`CurriculumGoal` transform (the random walk after success as ``cfg`` says),
    holding the curriculum's first goals; append it to the training env."""
    goal_transform = CurriculumGoal(spec, random_walk=cfg.random_walk, random_walk_every=cfg.random_walk_every,
                                    resample_on_reach=cfg.random_walk_resample_on_reach, seed=cfg.seed)
    goal_transform.set_goals(curriculum.initial_goals(cfg.num_envs))
    return goal_transform


def make_run_collector(cfg: TrainConfig, spec: MazeSpec, env, policy, *, collected: int = 0,
                       device: torch.device | None = None) -> Collector:
    """The run's ``Collector``: one batch is one episode of every copy and every batch starts
    with a reset, so the goals a curriculum picks after a batch are the goals of the next one
    (``collected``: the steps a resumed run has already made). With a ``device`` other than the
    CPU, the policy acts there and the batch comes back to the CPU, where the curriculum reads
    it; it moves to the buffers' device once, in their ``extend``."""
    off_cpu = device is not None and torch.device(device).type != "cpu"
    frames_per_batch = cfg.num_envs * spec.horizon
    return Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=max(cfg.total_steps - collected, frames_per_batch),
        init_random_frames=max(cfg.agent.init_random_frames - collected, 0),
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
        **({"policy_device": device, "env_device": "cpu", "storing_device": "cpu"} if off_cpu else {}),
    )



def train(cfg: TrainConfig, run_dir: str | Path, *, overwrite: bool = False, resume: bool = False,
          progress: bool = True) -> Path:
    """Trains one agent and writes into ``run_dir``: ``config.json``, ``eval.csv`` (the success
    curve), ``curriculum.csv`` (every episode's goal), ``success.png``, ``curriculum.png`` (the
    goals on the maze), ``summary.json``, torchrl logs, ``checkpoint.pt`` and, with
    ``cfg.record``, the trajectory dataset ``dataset/``. Returns the path of ``eval.csv``.

    Every ``cfg.checkpoint_every`` steps (and at the end) the whole state is written atomically
    to ``checkpoint.pt``, the one before kept as ``checkpoint.prev.pt``: networks, optimisers,
    temperature, AIM, both replay buffers, curriculum, every random generator, counters.
    ``resume=True`` continues the run in ``run_dir`` from it: rows the CSV files and the dataset
    got after that checkpoint are dropped, so the resumed curve equals an uninterrupted one
    (tested bit for bit). ``cfg`` must equal the run's ``config.json`` except ``total_steps``.

    Nothing is written to ``run_dir`` until every part of the run (envs, agent, curriculum with
    its Palette checkpoint, collector) has been built: a start that fails leaves the directory
    as it was, and the corrected call can use it. While the run trains, ``running.json`` names
    its process (:func:`pidcrl.run_state.run_lock`): a second process started on the same
    ``run_dir`` is refused, and ``pidcrl status`` shows the run as running.

    Raises:
        ConfigError: for a bad config, a ``run_dir`` that holds another run (without
            ``overwrite``/``resume``), or one that another live process is training.
        CheckpointError: ``resume`` without a readable checkpoint.
        TrainingDivergedError: a non-finite loss or Q-value (the last checkpoint is kept).
    """
    cfg.validate()
    code = code_commit()  # the code this process loaded, before a checkout can move on
    run_dir = Path(run_dir)
    with run_lock(run_dir):  # a second process on the same run is refused
        return _train(cfg, run_dir, code=code, overwrite=overwrite, resume=resume, progress=progress)


def _train(cfg: TrainConfig, run_dir: Path, *, code: dict, overwrite: bool, resume: bool, progress: bool) -> Path:
    """:func:`train`'s body, with ``run_dir`` held by this process."""
    if resume:
        state = load_run_checkpoint(run_dir, cfg)
    else:
        state = None
        check_run_dir(run_dir, overwrite=overwrite)
    spec = get_maze(cfg.maze)
    seed_run(cfg.seed)
    device = resolve_device(cfg.device)  # networks, buffers, AIM and Palette; the envs stay on the CPU

    # the order of construction is the order of the random draws: kept, so a seed gives the same run
    env, eval_env = make_run_envs(cfg, spec)
    agent = make_sac_agent(env, spec, cfg.agent, device=device)
    aim_loss, aim_optim, aim_buffer = make_aim(spec, cfg.aim, cfg.agent, device=device)
    replay = make_her_replay_buffer(spec, cfg.agent, device=device)
    walk_buffer = make_her_replay_buffer(spec, cfg.agent, device=device) if cfg.random_walk_buffer > 0 else None
    # each curriculum takes its own section of the config (CURRICULA), by name
    curriculum = make_curriculum(cfg.curriculum, spec, seed=cfg.seed, device=device, **cfg.sections())
    networks = AgentNetworks(sac_loss=agent.loss, aim_loss=aim_loss)
    goal_transform = make_curriculum_goal(cfg, spec, curriculum)
    env.append_transform(goal_transform)
    parts = RunParts(agent=agent, aim_loss=aim_loss, aim_optim=aim_optim, replay=replay, walk_buffer=walk_buffer,
                      aim_buffer=aim_buffer,
                      curriculum=curriculum, goal_transform=goal_transform, env=env, eval_env=eval_env)

    collected = state["step"] if state else 0
    collector = make_run_collector(cfg, spec, env, agent.policy, collected=collected, device=device)

    # Everything is built: only now does the run write its files.
    eval_path, goals_path = run_dir / "eval.csv", run_dir / "curriculum.csv"
    if state:
        cfg.save(run_dir / "config.json")
        truncate_after(run_dir, collected)
        (run_dir / "summary.json").unlink(missing_ok=True)  # a finished run extended: it is running again
    else:
        prepare_run_dir(run_dir, cfg, overwrite=overwrite)
        append_rows(eval_path, [EVAL_COLUMNS], mode="w")
        append_rows(goals_path, [CURRICULUM_COLUMNS], mode="w")
    recorder = None
    if cfg.record:
        recorder = TrajectoryRecorder(run_dir / "dataset", maze=spec.name, seed=cfg.seed, horizon=spec.horizon)
        recorder.truncate_after(collected)
    logger = get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs")
    counters = {"next_eval": cfg.eval_every, "next_aim": cfg.aim.every_frames, "curriculum_time": 0.0,
                "eval_time": 0.0, "elapsed": 0.0, "last_success": float("nan"), "solved_streak": 0}
    if state:
        # after every constructor has drawn its random numbers: the generators continue
        # exactly where the checkpointed run left them
        parts.load_state_dict(state)
        counters.update(state["counters"])
    # each stretch of the run, resumed or not, and the code that trained it
    # (a checkpoint from before pidcrl kept this record: its earlier stretches' code is unknown)
    earlier = counters.get("code") or ([{"from_step": 0, "pidcrl_commit": None, "pidcrl_modified": None}]
                                       if collected else [])
    counters["code"] = [*earlier, {"from_step": collected, **code}]
    next_ckpt = (collected // cfg.checkpoint_every + 1) * cfg.checkpoint_every if cfg.checkpoint_every else None

    saved_step = collected if state else -1
    start = time.perf_counter() - counters["elapsed"]
    bar = tqdm(total=cfg.total_steps, initial=collected, disable=not progress, unit="step",
               desc=f"{spec.name} seed {cfg.seed}")
    # overlap_curriculum: one worker thread for the curriculum's network-free work
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="curriculum") if cfg.overlap_curriculum else None

    def solved() -> bool:
        return 0 < cfg.stop_after_solved <= counters["solved_streak"]

    for data in (collector if collected < cfg.total_steps and not solved() else ()):
        if walk_buffer is None:
            episodes = data.select(*STORED_KEYS).reshape(-1)  # env-major: whole episodes, in order
            replay.extend(episodes)
            aim_buffer.extend(episodes)
        else:  # random-walk transitions in their own buffer, and out of AIM's
            episodes, walks = split_random_walk(data.select(*STORED_KEYS))
            replay.extend(episodes)
            aim_buffer.extend(episodes)
            if walks.shape[0]:  # (TensorDict.numel() of an empty batch is 1)
                walk_buffer.extend(walks)
        collected += data.numel()
        goals, episode_success = episode_outcomes(data)

        def adopt(next_goals):
            """The next episodes' goals reach the env; the curriculum and dataset rows are written."""
            goal_transform.set_goals(next_goals, curriculum.walk_anchors() if cfg.random_walk_anchor == "candidates" else None)
            append_rows(goals_path, curriculum_rows(collected, goals, episode_success))
            if recorder is not None:
                recorder.append(positions=episode_positions(data), goals=goals, next_goals=next_goals, step=collected)

        if pool is None:
            t0 = time.perf_counter()
            torch.set_num_threads(cfg.num_threads)  # PIDCRL's inpainting is a batch of k images: 2 threads help
            next_goals = curriculum.next_goals(data, networks)
            torch.set_num_threads(1)
            counters["curriculum_time"] += time.perf_counter() - t0
            adopt(next_goals)
        else:  # the network-free part of the proposal on its own thread (and core) during the updates
            pending = pool.submit(curriculum.prepare, data)

        if collected >= counters["next_aim"]:
            counters["next_aim"] += cfg.aim.every_frames
            train_aim(aim_loss, aim_optim, aim_buffer, updates=cfg.aim.updates, batch_size=cfg.aim.batch_size,
                      check=lambda loss: _check_finite({"loss_aim": loss}, run_dir, collected))

        if collected >= cfg.agent.init_random_frames:
            torch.set_num_threads(cfg.num_threads if pool is None else 1)
            metrics = {}
            batches = training_batches(replay, int(data.numel() * cfg.agent.utd_ratio), batch_size=cfg.agent.batch_size,
                                       aim_loss=aim_loss,
                                       success_threshold=spec.distance_threshold if cfg.agent.terminal_on_success else None,
                                       walk_buffer=walk_buffer, walk_share=cfg.random_walk_buffer)
            for batch in batches:
                metrics.update(agent.update(batch))
                metrics.update(curriculum.learn(batch, networks))  # VDS's Q ensemble trains on the same batches
            _check_finite(metrics, run_dir, collected)
            for key, value in metrics.items():  # the last value of each, critic and actor steps alike
                logger.log_scalar(f"train/{key}", float(value), step=collected)
            torch.set_num_threads(1)  # acting is batch-1 inference: one thread is fastest

        if pool is not None:  # join: only the wait (and the selection) holds the loop up
            t0 = time.perf_counter()
            next_goals = curriculum.next_goals(data, networks, prepared=pending.result())
            counters["curriculum_time"] += time.perf_counter() - t0
            adopt(next_goals)

        while collected >= counters["next_eval"]:
            t0 = time.perf_counter()
            result = evaluate(eval_env, agent.policy, max_steps=spec.horizon, policy_device=device)
            counters["eval_time"] += time.perf_counter() - t0
            counters["last_success"] = result["success_rate"]
            counters["solved_streak"] = counters["solved_streak"] + 1 if result["success_rate"] >= 1.0 else 0
            append_rows(eval_path, [eval_row(counters["next_eval"], result,
                                             train_success=episode_success.float().mean().item(),
                                             wall_time_s=time.perf_counter() - start)])
            for key in ("success_rate", "final_distance"):
                logger.log_scalar(f"eval/{key}", result[key], step=counters["next_eval"])
            counters["next_eval"] += cfg.eval_every

        if next_ckpt is not None and collected >= next_ckpt:
            next_ckpt += cfg.checkpoint_every
            counters["elapsed"] = time.perf_counter() - start
            save_run(run_dir, cfg, parts, collected, counters)
            saved_step = collected
        bar.update(data.numel())
        bar.set_postfix(success=f"{counters['last_success']:.2f}", fps=f"{collected / (time.perf_counter() - start):.0f}")
        if solved():
            break
    bar.close()
    if pool is not None:
        pool.shutdown()
    collector.shutdown()
    if recorder is not None:
        recorder.close()
    counters["elapsed"] = time.perf_counter() - start
    if saved_step != collected:
        save_run(run_dir, cfg, parts, collected, counters)
    finish_run(run_dir, cfg, {
        "steps": collected, "wall_time_s": round(counters["elapsed"], 3),
        "stopped": solved_reason(cfg.stop_after_solved) if solved() else "step budget",
        "curriculum_time_s": round(counters["curriculum_time"], 3),
        "eval_time_s": round(counters.get("eval_time", 0.0), 3),
        "overlap_curriculum": cfg.overlap_curriculum, "code": counters["code"]}, curriculum=curriculum)
    return eval_path


def _check_finite(metrics: dict, run_dir: Path, step: int) -> None:
    bad = [k for k, v in metrics.items() if not torch.isfinite(torch.as_tensor(v)).all()]
    if bad:
        raise TrainingDivergedError(
            f"non-finite {', '.join(bad)} at step {step}; training stopped before writing a checkpoint, so "
            f"{run_dir / 'checkpoint.pt'} is the last good state. Lower agent.lr (or aim.lr) and continue with "
            "--resume, or start again with --overwrite")
