"""The training loop: SAC + HER + AIM on a point maze, evaluated on the final goal.

A plain loop in the style of torchrl's sota-implementations: a ``Collector`` gathers one
episode from every env copy per batch (episodes stay aligned, so the HER buffer receives whole
episodes), then the learner does ``utd_ratio`` SAC updates per collected step on HER batches
whose reward is recomputed by the current AIM potential, and trains AIM ``aim.updates`` times
every ``aim.every_frames`` steps.
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm
from torchrl.collectors import Collector
from torchrl.record.loggers import get_logger

from pidcrl.agent import make_aim, make_her_replay_buffer, make_sac_agent
from pidcrl.checkpoint import save_checkpoint
from pidcrl.config import ConfigError, TrainConfig
from pidcrl.curricula import AgentNetworks, episode_positions, make_curriculum
from pidcrl.dataset import TrajectoryRecorder
from pidcrl.envs.torchrl_env import make_env
from pidcrl.evaluation import evaluate
from pidcrl.mazes import get_maze
from pidcrl.report import plot_curriculum_goals, plot_success_curves
from pidcrl.transforms import CurriculumGoal

__all__ = ["train", "prepare_run_dir", "sample_batches", "STORED_KEYS", "EVAL_COLUMNS"]

# What the replay buffers keep of each transition (the policy's loc/scale/log-prob are dropped).
STORED_KEYS = [
    "observation", "achieved_goal", "desired_goal", "action",
    ("next", "observation"), ("next", "achieved_goal"), ("next", "desired_goal"), ("next", "reward"),
    ("next", "done"), ("next", "terminated"), ("next", "truncated"), ("next", "is_success"),
]
CURRICULUM_COLUMNS = ["step", "env", "goal_x", "goal_y", "reached"]
EVAL_COLUMNS = ["step", "success_rate", "final_distance", "episode_length", "train_success", "wall_time_s"]


def sample_batches(buffer, n: int, batch_size: int):
    """``n`` independent batches from one buffer call: one sample of ``n * batch_size``
    transitions, shuffled (HER relabels the head of a sample) and split."""
    if n <= 0:
        return []
    big = buffer.sample(n * batch_size)
    return big[torch.randperm(len(big))].split(batch_size)


def prepare_run_dir(run_dir: str | Path, cfg: TrainConfig, *, overwrite: bool = False) -> Path:
    """Creates ``run_dir`` and writes ``config.json``.

    Raises:
        ConfigError: when ``run_dir`` already holds a run (pass ``overwrite=True`` to replace it).
    """
    run_dir = Path(run_dir)
    if (run_dir / "config.json").exists() and not overwrite:
        raise ConfigError(f"{run_dir} already holds a run; choose another output directory or pass --overwrite")
    run_dir.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for name in ("eval.csv", "curriculum.csv", "checkpoint.pt", "summary.json", "success.png", "curriculum.png"):
            (run_dir / name).unlink(missing_ok=True)
        shutil.rmtree(run_dir / "dataset", ignore_errors=True)
    cfg.save(run_dir / "config.json")
    return run_dir


def train(cfg: TrainConfig, run_dir: str | Path, *, overwrite: bool = False, progress: bool = True) -> Path:
    """Trains one agent and writes into ``run_dir``: ``config.json``, ``eval.csv`` (the success
    curve), ``curriculum.csv`` (every episode's goal), ``success.png``, ``curriculum.png`` (the
    goals on the maze), ``summary.json``, torchrl logs, ``checkpoint.pt`` and, with
    ``cfg.record``, the trajectory dataset ``dataset/``. Returns the path of ``eval.csv``."""
    cfg.validate()
    run_dir = prepare_run_dir(run_dir, cfg, overwrite=overwrite)
    spec = get_maze(cfg.maze)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.set_num_threads(1)
    # Adam's second moments and small gradients drift into denormal floats, which the CPU
    # handles in slow microcode: flushing them to zero measured ~8% more updates/s.
    torch.set_flush_denormal(True)

    env = make_env(spec, num_envs=cfg.num_envs, seed=cfg.seed)
    eval_env = make_env(spec, num_envs=cfg.eval_episodes, continuing_task=False, seed=cfg.seed + 10_000)
    agent = make_sac_agent(env, spec, cfg.agent)
    aim_loss, aim_optim, aim_buffer = make_aim(spec, cfg.aim, cfg.agent)
    replay = make_her_replay_buffer(spec, cfg.agent)
    curriculum = make_curriculum(cfg.curriculum, spec, seed=cfg.seed, outpace=cfg.outpace, pidcrl=cfg.pidcrl)
    networks = AgentNetworks(sac_loss=agent.loss, aim_loss=aim_loss)
    goal_transform = CurriculumGoal(spec, random_walk=cfg.random_walk, random_walk_every=cfg.random_walk_every,
                                    seed=cfg.seed)
    goal_transform.set_goals(curriculum.initial_goals(cfg.num_envs))
    env.append_transform(goal_transform)
    recorder = (TrajectoryRecorder(run_dir / "dataset", maze=spec.name, seed=cfg.seed, horizon=spec.horizon)
                if cfg.record else None)

    # One batch = one episode of every copy, and every batch starts with a reset, so the goals
    # the curriculum picks after a batch are the goals of the next one.
    frames_per_batch = cfg.num_envs * spec.horizon
    collector = Collector(
        env,
        agent.actor,
        frames_per_batch=frames_per_batch,
        total_frames=cfg.total_steps,
        init_random_frames=cfg.agent.init_random_frames,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    logger = get_logger(cfg.logger, logger_name=str(run_dir), experiment_name="logs")
    eval_path, goals_path = run_dir / "eval.csv", run_dir / "curriculum.csv"
    _write_rows(eval_path, [EVAL_COLUMNS], mode="w")
    _write_rows(goals_path, [CURRICULUM_COLUMNS], mode="w")
    curriculum_time = 0.0

    collected, next_eval, next_aim = 0, cfg.eval_every, cfg.aim.every_frames
    next_ckpt = cfg.checkpoint_every or None
    start = time.perf_counter()
    bar = tqdm(total=cfg.total_steps, disable=not progress, unit="step", desc=f"{spec.name} seed {cfg.seed}")
    last_success = float("nan")
    for data in collector:
        episodes = data.select(*STORED_KEYS).reshape(-1)  # env-major: whole episodes, in order
        replay.extend(episodes)
        aim_buffer.extend(episodes)
        collected += data.numel()
        episode_success = data["next", "is_success"].any(-1)

        t0 = time.perf_counter()
        goals = data["desired_goal"][:, 0]
        torch.set_num_threads(cfg.num_threads)  # PIDCRL's inpainting is a batch of k images: 2 threads help
        next_goals = curriculum.next_goals(data, networks)
        torch.set_num_threads(1)
        goal_transform.set_goals(next_goals)
        curriculum_time += time.perf_counter() - t0
        _write_rows(goals_path, ([collected, i, round(float(g[0]), 4), round(float(g[1]), 4), int(ok)]
                                 for i, (g, ok) in enumerate(zip(goals, episode_success))))
        if recorder is not None:
            recorder.append(positions=episode_positions(data), goals=goals, next_goals=next_goals, step=collected)

        if collected >= next_aim:
            next_aim += cfg.aim.every_frames
            _train_aim(aim_loss, aim_optim, aim_buffer, cfg)

        if collected >= cfg.agent.init_random_frames:
            torch.set_num_threads(cfg.num_threads)
            metrics = {}
            for batch in sample_batches(replay, int(data.numel() * cfg.agent.utd_ratio), cfg.agent.batch_size):
                # one goal per transition: a random-walk switch must not leak into the bootstrap
                batch.set_(("next", "desired_goal"), batch["desired_goal"])
                metrics.update(agent.update(aim_loss.reward(batch)))
            for key, value in metrics.items():  # the last value of each, critic and actor steps alike
                logger.log_scalar(f"train/{key}", float(value), step=collected)
            torch.set_num_threads(1)  # acting is batch-1 inference: one thread is fastest

        while collected >= next_eval:
            result = evaluate(eval_env, agent.actor, max_steps=spec.horizon)
            last_success = result["success_rate"]
            row = {"step": next_eval, **result, "train_success": episode_success.float().mean().item(),
                   "wall_time_s": round(time.perf_counter() - start, 3)}
            _write_rows(eval_path, [[row[c] for c in EVAL_COLUMNS]])
            for key in ("success_rate", "final_distance"):
                logger.log_scalar(f"eval/{key}", result[key], step=next_eval)
            next_eval += cfg.eval_every

        if next_ckpt is not None and collected >= next_ckpt:
            next_ckpt += cfg.checkpoint_every
            _save(run_dir, cfg, agent, aim_loss, curriculum, collected)
        elapsed = time.perf_counter() - start
        bar.update(data.numel())
        bar.set_postfix(success=f"{last_success:.2f}", fps=f"{collected / elapsed:.0f}")
    bar.close()
    collector.shutdown()
    if recorder is not None:
        recorder.close()
    _save(run_dir, cfg, agent, aim_loss, curriculum, collected)
    (run_dir / "summary.json").write_text(json.dumps(
        {"steps": collected, "wall_time_s": round(time.perf_counter() - start, 3),
         "curriculum_time_s": round(curriculum_time, 3),
         **({"curriculum_stats": curriculum.stats()} if hasattr(curriculum, "stats") else {})}, indent=2) + "\n")
    plot_success_curves({f"{spec.name} {cfg.curriculum}": [eval_path]}, run_dir / "success.png",
                        title=f"{spec.name}, curriculum {cfg.curriculum}, seed {cfg.seed}")
    plot_curriculum_goals(goals_path, spec, run_dir / "curriculum.png",
                          title=f"{spec.name}: {cfg.curriculum} curriculum goals, seed {cfg.seed}")
    return eval_path


def _write_rows(path: Path, rows, *, mode: str = "a") -> None:
    """Appends rows to a CSV file (``mode="w"`` starts it), closed after each write so a
    person can open it while the run goes on."""
    with path.open(mode, newline="") as f:
        csv.writer(f).writerows(rows)


def _train_aim(aim_loss, aim_optim, aim_buffer, cfg: TrainConfig) -> None:
    """``aim.updates`` steps of the AIM potential, then its reward normalisation from them."""
    batches = [aim_buffer.sample(cfg.aim.batch_size) for _ in range(cfg.aim.updates)]
    for batch in batches:
        aim_optim.zero_grad(set_to_none=True)
        aim_loss(batch)["loss_aim"].backward()
        aim_optim.step()
    if batches:
        aim_loss.update_reward_normalisation(torch.cat(batches))


def _save(run_dir: Path, cfg: TrainConfig, agent, aim_loss, curriculum, step: int) -> None:
    save_checkpoint(run_dir / "checkpoint.pt", {
        "format": "pidcrl-agent-1",
        "config": cfg.to_dict(),
        "step": step,
        "sac_loss": agent.loss.state_dict(),
        "aim_loss": aim_loss.state_dict(),
        "curriculum": curriculum.state_dict(),
    })
