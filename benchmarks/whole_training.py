"""Env steps/s of whole training runs (``pidcrl.train.train``: collection, AIM, SAC updates,
evaluations) for the plain, fast and fast-bf16 update paths, with 1 and 2 learner threads.

    python benchmarks/whole_training.py [--steps 6000]

Each run is PointUMaze without a curriculum, 1,000 random steps first, evaluations every 2,000
steps, no checkpoints; the ratios are against the plain path of the same thread count, measured
in the same process. Two rates: over the whole run, and after the random steps (between the
evaluations at 2,000 steps and the end, from ``eval.csv``: the loop at one update per step).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from throughput import steady_rate  # noqa: E402

from pidcrl.agent import SACConfig  # noqa: E402
from pidcrl.config import TrainConfig  # noqa: E402
from pidcrl.train import train  # noqa: E402
from pidcrl.hardware import describe

PATHS = (("plain", dict(update="plain")), ("fast", dict(update="fast")), ("fast bf16", dict(update="fast", bf16=True)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=6000)
    args = parser.parse_args()
    print(describe())  # every figure below is of this CPU
    for threads in (1, 2):
        plain = None
        for name, kw in PATHS:
            cfg = TrainConfig(total_steps=args.steps, num_threads=threads, checkpoint_every=0, eval_every=2000,
                              agent=SACConfig(init_random_frames=1000, **kw))
            with tempfile.TemporaryDirectory() as run_dir:
                t = time.perf_counter()
                train(cfg, run_dir, progress=False)
                rate = args.steps / (time.perf_counter() - t), steady_rate(run_dir, cfg.agent.init_random_frames)
            plain = plain or rate
            print(f"threads {threads} {name:10s} whole run {rate[0]:6.1f} env steps/s ({rate[0] / plain[0]:4.2f}x plain), "
                  f"after the random steps {rate[1]:6.1f} ({rate[1] / plain[1]:4.2f}x)", flush=True)


if __name__ == "__main__":
    main()
