"""Env steps/s of PIDCRL on PointUMaze through pidcrl's own loop and through torchrl's stock
``SACTrainer`` with pidcrl's hooks, with the same settings (the PointUMaze recipe's PIDCRL run),
in one process, one run after the other:

  * pidcrl's loop as the recipes run it (``pidcrl.train.train``, the fast update path);
  * pidcrl's loop with ``agent.update=plain`` (``SACLoss`` on the batch TensorDict, the loss the
    stock trainer runs);
  * the recipes' ``trainer`` phase (``pidcrl.trainers.train_with_sac_trainer``).

Each is timed over the whole run (start-up, the random steps and the end-of-run pictures
included) and after its random steps (between the first evaluation at or after
``agent.init_random_frames`` and the last one, from ``eval.csv``: one update per env step,
evaluations, AIM and the curriculum included). Ratios are against the fast loop of the same
run. No checkpoints are written.

    python benchmarks/trainer_throughput.py [--steps 10000] [--threads 1] [--seed 0]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(ROOT / "recipes"))
from throughput import steady_rate  # noqa: E402

from point_umaze import RECIPE  # noqa: E402

from pidcrl.hardware import describe  # noqa: E402
from pidcrl.train import train  # noqa: E402
from pidcrl.trainers import train_with_sac_trainer  # noqa: E402

RUNS = (("pidcrl loop, fast update", train, []), ("pidcrl loop, plain SACLoss", train, ["agent.update=plain"]),
        ("torchrl SACTrainer + hooks", train_with_sac_trainer, []))


def _commit() -> str:
    """The commit of the code measured (and whether tracked files differ from it)."""
    try:
        git = ["git", "-C", str(ROOT)]
        head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + (" with uncommitted changes" if dirty else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10_000, help="env steps of each run (default %(default)s)")
    parser.add_argument("--threads", type=int, default=1, help="learner threads, num_threads (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a TrainConfig override for every run (repeatable), e.g. agent.hidden=256,256")
    args = parser.parse_args()
    print(describe())  # every figure below is of this CPU
    print(f"commit {_commit()}; PointUMaze PIDCRL (recipe settings), {args.steps} steps, num_threads={args.threads}, "
          f"seed {args.seed}" + (f", overrides {' '.join(args.set)}" if args.set else ""), flush=True)
    base = None
    for name, run, extra in RUNS:
        cfg = RECIPE.train_config("pidcrl", seed=args.seed, overrides=[
            f"total_steps={args.steps}", f"num_threads={args.threads}", "checkpoint_every=0", *args.set, *extra])
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            run(cfg, Path(tmp) / "run", progress=False)
            rates = args.steps / (time.perf_counter() - t), steady_rate(Path(tmp) / "run", cfg.agent.init_random_frames)
        base = base or rates
        print(f"{name:28s} whole run {rates[0]:6.1f} env steps/s ({rates[0] / base[0]:4.2f}x), "
              f"after the random steps {rates[1]:6.1f} ({rates[1] / base[1]:4.2f}x)", flush=True)


if __name__ == "__main__":
    main()
