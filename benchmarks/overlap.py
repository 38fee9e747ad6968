"""The curriculum beside the learner: PIDCRL runs with and without ``overlap_curriculum``, side by side.

    python benchmarks/overlap.py [--steps 6000] [--recipe point_umaze] [--checkpoint PATH] [--set KEY=VALUE ...]

Each run is the recipe's PIDCRL run (``recipes/<recipe>.py``: its agent, AIM and evaluation every
1,000 steps) with the average selector, the maze's shipped Palette model unless ``--checkpoint``
and no checkpoints, the same seed, in this
process one after the other. For each: the wall time, env steps/s, the time the loop *waited* for
the curriculum (the summary's ``curriculum_time_s``) as a share of the wall time, and the total
time PIDCRL spent proposing goals (``curriculum_stats.time_s``: on its own thread when overlapped).
Without overlap the learner and the inpainting each use ``--threads`` threads in turn; with overlap
each gets one (the two run at the same time on two cores). The average selector must give the same
curve both ways: the script checks that the two ``eval.csv`` files agree (wall-time column aside).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import sys
import tempfile
import time
from pathlib import Path

from pidcrl.hardware import describe

sys.path.insert(0, str(Path(__file__).parents[1] / "recipes"))


def _curve(run_dir: Path) -> list[list[str]]:
    with open(run_dir / "eval.csv") as f:
        rows = list(csv.reader(f))
    drop = rows[0].index("wall_time_s")
    return [[v for i, v in enumerate(r) if i != drop] for r in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--recipe", default="point_umaze", help="a recipe of recipes/ (default %(default)s)")
    parser.add_argument("--checkpoint", default="", help="Palette checkpoint (default: the maze's shipped one)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the run without overlap")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a TrainConfig override for both runs (repeatable), e.g. agent.hidden=256,256")
    args = parser.parse_args()
    from pidcrl.train import train  # after argparse: --help stays fast

    recipe = importlib.import_module(args.recipe).RECIPE

    print(describe())  # every figure below is of this CPU
    curves = {}
    for overlap in (False, True):
        cfg = recipe.train_config("pidcrl", seed=args.seed, checkpoint=args.checkpoint, overrides=[
            f"total_steps={args.steps}", f"num_threads={args.threads}", "checkpoint_every=0",
            "pidcrl.selector=average", f"overlap_curriculum={str(overlap).lower()}", *args.set])
        with tempfile.TemporaryDirectory() as tmp:
            run_dir = Path(tmp) / "run"
            t0 = time.perf_counter()
            train(cfg, run_dir, progress=False)
            wall = time.perf_counter() - t0
            summary = json.loads((run_dir / "summary.json").read_text())
            curves[overlap] = _curve(run_dir)
        waited, total = summary["curriculum_time_s"], summary["curriculum_stats"]["time_s"]
        calls = summary["curriculum_stats"]["calls"]
        print(f"overlap {'on ' if overlap else 'off'}: wall {wall:7.1f} s, {args.steps / wall:6.1f} env steps/s, "
              f"waited for the curriculum {waited:6.1f} s = {100 * waited / wall:4.1f} % of the wall time, "
              f"curriculum total {total:6.1f} s ({calls} calls, {1000 * total / max(calls, 1):5.1f} ms each)", flush=True)
    same = curves[False] == curves[True]
    print(f"eval.csv the same with and without overlap (wall-time column aside): {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
