"""Throughput of the maze envs and of the SAC + HER + AIM learner.

Prints, in one run:
  * env steps/s: pidcrl's maze (raw gymnasium, native vector env, TorchRL stack with a policy)
    beside gymnasium-robotics' PointMaze_UMaze-v3 (raw and through the same TorchRL stack);
  * SAC updates/s at the default and the paper sizes, with 1 and 2 threads, of: the plain
    torchrl pattern (one buffer sample and the full SACLoss every update, per-tensor Adam);
    pidcrl's plain path (``SACConfig(update="plain")``: one buffer call and one reward pass for
    many batches (``pidcrl.train.training_batches``), critic-only steps between actor steps,
    fused Adam, denormals flushed, SACLoss on the batch TensorDict); and the same schedule
    through ``FastSACUpdate`` (``update="fast"``), in fp32 and with ``bf16=True``. Ratios are
    against pidcrl's plain path. The four are measured interleaved, in rounds, in one process
    (the median round is reported), so that a noisy, shared machine slows them alike;
  * env steps/s of whole short training runs (``pidcrl.train.train``, plain / fast / fast bf16,
    1 and 2 learner threads; the fast path also acts with ``FastActor``), over the whole run and
    after its random steps (the loop at one update per step, from ``eval.csv``).

Run: ``python benchmarks/throughput.py [--quick] [--skip-env] [--skip-updates] [--skip-train]``.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

import pidcrl  # noqa: F401
from pidcrl.agent import SACConfig, make_aim, make_her_replay_buffer, make_sac_agent
from pidcrl.config import TrainConfig
from pidcrl.envs import PointMazeVectorEnv
from pidcrl.envs.torchrl_env import make_env
from pidcrl.mazes import get_maze
from pidcrl.train import STORED_KEYS, train, training_batches
from pidcrl.hardware import describe


def timed(fn, n):
    fn(max(1, n // 10))  # warm-up
    t = time.perf_counter()
    fn(n)
    return n / (time.perf_counter() - t)


def raw_gym_steps(env_id, n, **kw):
    env = gym.make(env_id, **kw)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (n, 2)).astype(np.float32)

    def run(m):
        for i in range(m):
            _, _, term, trunc, _ = env.step(acts[i % n])
            if term or trunc:
                env.reset()
    return timed(run, n)


def vector_steps(num_envs, n):
    env = PointMazeVectorEnv("PointUMaze", num_envs=num_envs)
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (64, num_envs, 2))

    def run(m):
        for i in range(m):
            _, _, _, trunc, _ = env.step(acts[i % 64])
            if trunc.any():
                env.reset(options={"reset_mask": trunc})
    return timed(run, n // num_envs) * num_envs


def torchrl_steps(env, n, policy=None):
    steps = max(1, n // env.batch_size.numel())

    def run(m):
        with torch.no_grad():
            env.rollout(m, policy, break_when_any_done=False)
    return timed(run, steps) * env.batch_size.numel()


def gymnasium_robotics_torchrl_env():
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, InitTracker, RewardSum, StepCounter, TransformedEnv

    return TransformedEnv(GymEnv("PointMaze_UMaze-v3"), Compose(DoubleToFloat(), StepCounter(), RewardSum(), InitTracker()))


def learner(cfg: SACConfig, spec):
    torch.manual_seed(0)
    env = make_env(spec, num_envs=10, seed=0)
    agent = make_sac_agent(env, spec, cfg)
    with torch.no_grad():
        data = env.rollout(spec.horizon, agent.actor, break_when_any_done=False)
    rb = make_her_replay_buffer(spec, cfg)
    rb.extend(data.select(*STORED_KEYS).reshape(-1))
    aim, _, _ = make_aim(spec)
    return agent, rb, aim


def torchrl_pattern(cfg, spec):
    """torchrl's documented pattern: sample, full loss, one backward, three optimiser steps."""
    agent, rb, aim = learner(cfg, spec)
    loss = agent.loss
    optims = [torch.optim.Adam(list(p.flatten_keys().values()), lr=cfg.lr)
              for p in (loss.actor_network_params, loss.qvalue_network_params)]
    optims.append(torch.optim.Adam([loss.log_alpha], lr=cfg.lr))

    def run(m):
        for _ in range(m):
            batch = aim.reward(rb.sample(cfg.batch_size))
            td = loss(batch)
            for o in optims:
                o.zero_grad()
            (td["loss_qvalue"] + td["loss_actor"] + td["loss_alpha"]).backward()
            for o in optims:
                o.step()
            agent.target_updater.step()
    return run


def pidcrl_updates(cfg, spec):
    """``SACAgent.update`` as the training loop runs it (one buffer call and one AIM reward pass
    for all the batches, success marked terminal, denormals flushed)."""
    agent, rb, aim = learner(cfg, spec)

    def run(m):
        torch.set_flush_denormal(True)
        try:
            for batch in training_batches(rb, m, batch_size=cfg.batch_size, aim_loss=aim,
                                          success_threshold=spec.distance_threshold):
                agent.update(batch)
        finally:
            torch.set_flush_denormal(False)
    return run


def interleaved(runners, n, rounds=5, *, clock=time.perf_counter):
    """Calls/s (here updates/s) of each runner (``run(k)`` makes ``k`` calls): after a warm-up,
    ``rounds`` rounds of ``n // rounds`` calls each, one runner after the other, timed with
    ``clock``; the median round."""
    per_round = max(1, n // rounds)
    for run in runners.values():
        run(max(2, per_round // 5))
    rates = {name: [] for name in runners}
    for _ in range(rounds):
        for name, run in runners.items():
            t = clock()
            run(per_round)
            rates[name].append(per_round / (clock() - t))
    return {name: statistics.median(r) for name, r in rates.items()}


def steady_rate(run_dir, after_step: int) -> float:
    """Env steps/s between the first evaluation at or after ``after_step`` and the last one, from
    the run's ``eval.csv`` (its ``wall_time_s`` is written after each evaluation): the loop at
    one update per step, evaluations and AIM training included, start-up, the random warm-up
    steps and the end-of-run pictures not."""
    with open(Path(run_dir) / "eval.csv") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) >= after_step]
    if len(rows) < 2:
        return float("nan")
    first, last = rows[0], rows[-1]
    return (int(last["step"]) - int(first["step"])) / (float(last["wall_time_s"]) - float(first["wall_time_s"]))


def training_steps(agent_cfg: SACConfig, total_steps: int, threads: int = 1) -> tuple[float, float]:
    """Env steps/s of a whole ``pidcrl.train.train`` run (collection, AIM, SAC updates, evals),
    with ``threads`` learner threads (``TrainConfig.num_threads``; acting uses one): over the
    whole run, and in its steady state after the random steps (:func:`steady_rate`)."""
    cfg = TrainConfig(total_steps=total_steps, num_threads=threads, checkpoint_every=0,
                      eval_every=max(1, min(1000, total_steps // 3)), agent=agent_cfg)
    with tempfile.TemporaryDirectory() as run_dir:
        t = time.perf_counter()
        train(cfg, run_dir, progress=False)
        overall = total_steps / (time.perf_counter() - t)
        return overall, steady_rate(run_dir, agent_cfg.init_random_frames)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    parser.add_argument("--skip-env", action="store_true", help="skip the env steps/s section")
    parser.add_argument("--skip-updates", action="store_true", help="skip the updates/s section")
    parser.add_argument("--skip-train", action="store_true", help="skip the whole training runs")
    args = parser.parse_args()
    print(describe())  # every figure below is of this CPU
    q = 10 if args.quick else 1
    torch.set_num_threads(1)
    spec = get_maze("PointUMaze")

    if not args.skip_env:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        print("== env steps/s (1 torch thread, random actions unless noted) ==")
        base = raw_gym_steps("PointMaze_UMaze-v3", 20_000 // q)
        rows = [
            ("gymnasium-robotics PointMaze_UMaze-v3, raw gymnasium", base),
            ("pidcrl PointUMaze, raw gymnasium (single env)", raw_gym_steps("pidcrl/PointUMaze-v0", 20_000 // q)),
            ("pidcrl PointUMaze, native vector env x16", vector_steps(16, 200_000 // q)),
            ("gymnasium-robotics PointMaze_UMaze-v3, TorchRL stack", torchrl_steps(gymnasium_robotics_torchrl_env(), 5_000 // q)),
            ("pidcrl PointUMaze, TorchRL stack x1", torchrl_steps(make_env(spec, num_envs=1, seed=0), 5_000 // q)),
        ]
        env16 = make_env(spec, num_envs=16, seed=0)
        actor = make_sac_agent(env16, spec).actor
        rows.append(("pidcrl PointUMaze, TorchRL stack x16 + 256x2 SAC actor", torchrl_steps(env16, 100_000 // q, actor)))
        env1 = make_env(spec, num_envs=1, seed=0)
        agent1 = make_sac_agent(env1, spec)
        rows.append(("pidcrl PointUMaze, TorchRL stack x1 + 256x2 SAC actor",
                     torchrl_steps(env1, 5_000 // q, agent1.actor)))
        rows.append(("pidcrl PointUMaze, TorchRL stack x1 + the same actor as FastActor",
                     torchrl_steps(env1, 5_000 // q, agent1.policy)))
        for name, value in rows:
            print(f"  {name:66s} {value:10.0f}  ({value / base:5.2f}x gymnasium-robotics raw)")
        td = env1.reset()
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):  # as a collector acts
            calls = 2_000 // q
            torchrl_ms, fast_ms = (1e3 / timed(lambda m, p=p: [p(td.clone(False)) for _ in range(m)], calls)
                                   for p in (agent1.actor, agent1.policy))
        print(f"  batch-1 action, RANDOM: torchrl actor {torchrl_ms:.3f} ms, FastActor {fast_ms:.3f} ms "
              f"({torchrl_ms / fast_ms:.2f}x)")

    sizes = () if args.skip_updates else (("default 2x256, batch 256", dict(), 600 // q),
             ("paper 3x512, batch 512", dict(hidden=(512, 512, 512), batch_size=512), 150 // q))
    if sizes:
        print("== SAC + HER + AIM updates/s (twin Q, AIM reward of every transition; interleaved, median of 5 rounds) ==")
    for label, size, n in sizes:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            rates = interleaved({
                "torchrl": torchrl_pattern(SACConfig(**size), spec),
                "plain": pidcrl_updates(SACConfig(**size, update="plain"), spec),
                "fast": pidcrl_updates(SACConfig(**size, update="fast"), spec),
                "fast bf16": pidcrl_updates(SACConfig(**size, update="fast", bf16=True), spec),
            }, n)
            plain = rates["plain"]
            cells = "   ".join(f"{name} {rate:6.1f}/s ({rate / plain:4.2f}x)" for name, rate in rates.items())
            print(f"  {label:26s} threads {threads}: {cells}", flush=True)
    torch.set_num_threads(1)

    if not args.skip_train:
        steps = 3000 // q
        print(f"== whole training runs: env steps/s (pidcrl.train.train, PointUMaze, no curriculum, {steps} steps, "
              f"{min(1000, steps // 3)} random; 1 and 2 learner threads, acting on one) ==")
        for threads in (1, 2):
            rates = {}
            for name, kw in (("plain", dict(update="plain")), ("fast", dict(update="fast")),
                             ("fast bf16", dict(update="fast", bf16=True))):
                rates[name] = training_steps(SACConfig(init_random_frames=min(1000, steps // 3), **kw), steps, threads)
                (whole, steady), (whole0, steady0) = rates[name], rates["plain"]
                print(f"  threads {threads} {name:10s} whole run {whole:7.1f} env steps/s ({whole / whole0:4.2f}x plain), "
                      f"after the random steps {steady:7.1f} ({steady / steady0:4.2f}x)", flush=True)
        torch.set_flush_denormal(False)  # train() turns it on for the process
        torch.set_num_threads(1)


if __name__ == "__main__":
    main()
