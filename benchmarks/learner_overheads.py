"""The learner's per-update overheads removed at commit 555630b (2026-12-16), each against what it
replaced, in one run. Its figures in ``docs/benchmarks.md`` section 1d were measured on that date
on the 2-core Intel(R) Xeon(R) Processor dev machine (AMX and avx512_bf16: native bf16).

    python benchmarks/learner_overheads.py [--threads 1]

1. Batch preparation: the per-batch loop the training loop ran before (split the sample, then
   per batch: fix the next goal, mark success terminal, the AIM reward) against
   ``pidcrl.train.training_batches`` (the same work once on the whole sample, then split);
   ms per batch, equal results are checked by ``tests/test_agent.py``.
2. The optimiser step: ``torch.optim.Adam(fused=True).step()`` against
   ``pidcrl.objectives.fast_sac._adam_step`` (the same fused kernel without the Python
   wrapper) on the critic's parameters; us per call.
3. Whole updates (``SACAgent.update`` on the fast path, bf16 and fp32, default and paper
   sizes): both of the above before / after. ``_adam_step`` is switched by patching the
   module attribute the update calls, so both variants run the same code otherwise.

Every pair is measured interleaved in rounds in one process (median of the rounds), with
process CPU time at one thread, wall time otherwise, so a noisy machine slows both alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from throughput import interleaved, learner  # noqa: E402

import pidcrl.objectives.fast_sac as fast_sac  # noqa: E402
from pidcrl.agent import SACConfig  # noqa: E402
from pidcrl.mazes import get_maze  # noqa: E402
from pidcrl.train import mark_success_terminal, sample_batches, training_batches  # noqa: E402
from pidcrl.hardware import describe  # noqa: E402

SPEC = get_maze("PointUMaze")


def per_batch_loop(rb, n, batch_size, aim):
    """What the training loop did before ``training_batches``."""
    out = []
    for batch in sample_batches(rb, n, batch_size):
        batch.set_(("next", "desired_goal"), batch["desired_goal"])
        mark_success_terminal(batch, SPEC.distance_threshold)
        out.append(aim.reward(batch))
    return out


def once(rb, n, batch_size, aim):
    return training_batches(rb, n, batch_size=batch_size, aim_loss=aim, success_threshold=SPEC.distance_threshold)


def optimizer_pair(cfg: SACConfig):
    agent, _, _ = learner(cfg, SPEC)
    opt = agent.optim_critic
    params = opt.param_groups[0]["params"]
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()  # creates the state

    def step(k):
        for _ in range(k):
            opt.step()

    def direct(k):
        for _ in range(k):
            fast_sac._adam_step(opt)
    return step, direct


def update_pair(cfg: SACConfig):
    """``(before, after)`` runners of whole updates on two identical learners."""
    direct = fast_sac._adam_step

    def make(prepare, adam):
        agent, rb, aim = learner(cfg, SPEC)

        def run(k):
            fast_sac._adam_step = adam
            torch.set_flush_denormal(True)
            try:
                for batch in prepare(rb, k, cfg.batch_size, aim):
                    agent.update(batch)
            finally:
                fast_sac._adam_step = direct
        return run
    return make(per_batch_loop, lambda opt: opt.step()), make(once, direct)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    print(describe())  # every figure below is of this CPU
    torch.set_num_threads(args.threads)
    clock = time.process_time if args.threads == 1 else time.perf_counter
    print(f"== learner overheads, {args.threads} thread(s), median of {args.rounds} interleaved rounds "
          f"({'CPU' if args.threads == 1 else 'wall'} time) ==")

    _, rb, aim = learner(SACConfig(), SPEC)
    r = interleaved({"per batch": lambda k: [per_batch_loop(rb, 50, 256, aim) for _ in range(k)],
                     "once": lambda k: [once(rb, 50, 256, aim) for _ in range(k)]}, 4 * args.rounds, args.rounds, clock=clock)
    ms = {name: 1e3 / (50 * rate) for name, rate in r.items()}  # per batch of 256
    print(f"  batch preparation (50 batches of 256 per sample): per batch {ms['per batch']:.3f} ms, "
          f"training_batches {ms['once']:.3f} ms ({ms['per batch'] / ms['once']:.2f}x)", flush=True)

    sizes = (("default 2x256, batch 256", dict(), 200), ("paper 3x512, batch 512", dict(hidden=(512, 512, 512), batch_size=512), 30))
    for label, size, _ in sizes:
        step, direct = optimizer_pair(SACConfig(**size))
        r = interleaved({"step": step, "direct": direct}, 200 * args.rounds, args.rounds, clock=clock)
        print(f"  {label}: critic Adam.step() {1e6 / r['step']:.0f} us, _adam_step {1e6 / r['direct']:.0f} us "
              f"({r['direct'] / r['step']:.2f}x)", flush=True)

    for label, size, n in sizes:
        for bf16 in (False, True):
            before, after = update_pair(SACConfig(**size, update="fast", bf16=bf16))
            r = interleaved({"before": before, "after": after}, n * args.rounds, args.rounds, clock=clock)
            print(f"  {label}, fast {'bf16' if bf16 else 'fp32'}: before {r['before']:6.1f} updates/s, "
                  f"after {r['after']:6.1f} updates/s ({r['after'] / r['before']:.2f}x)", flush=True)


if __name__ == "__main__":
    main()
