"""What each stretch of some runs showed: a Markdown table with a row per stretch of steps and, per
run, the best evaluation success, the range of the test episodes' final distances to the goal, the
range over the stretch's 5k-step windows of the training goals' mean progress along the maze
(:meth:`pidcrl.mazes.MazeSpec.path_progress`: 0 % in the start's cell, 100 % in the goal's) and
the training goals the agent reached (in brackets the range of the per-window shares). It reads
only a run directory's ``eval.csv``, ``curriculum.csv`` and ``config.json``, so it runs on the
copies under ``docs/results/`` as on a run in progress.

For example the first rows of docs/results.md's table of the PointSpiralMaze fp32 seeds 1 (edges
in thousands of steps; the command beside that table names all of its edges):

    .venv/bin/python benchmarks/run_stretches.py --edges 0 25 40 70 100 120 145 \\
        --run "PIDCRL(Q)=docs/results/spiral/runs/pidcrl-q-fp32/seed1" \\
        --run "OUTPACE=docs/results/spiral/runs/outpace-fp32/seed1"
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from pidcrl.report import read_csv_columns, read_curriculum_goals


def _span(values: list[float], fmt: str = "{:.0f} %") -> str:
    lo, hi = fmt.format(min(values)), fmt.format(max(values))
    return lo if lo == hi else f"{lo.removesuffix(' %')}-{hi}"


def load_run(run: Path) -> tuple[dict, dict, np.ndarray]:
    """A run directory's evaluation and curriculum columns, and each curriculum goal's progress."""
    goals = read_curriculum_goals(run)
    if goals is None:
        raise SystemExit(f"{run} has no curriculum.csv rows or no config.json: pass a run directory of `pidcrl train`")
    return read_csv_columns(run / "eval.csv"), *goals


def stretch_cells(ev: dict, cu: dict, progress: np.ndarray, start: int, end: int, *, window: int = 5000) -> list[str]:
    """The four cells of a run (:func:`load_run`) for the steps in ``(start, end]``; ``-`` where it
    has no evaluation there.

    Args:
        ev: the run's ``eval.csv`` columns.
        cu: its ``curriculum.csv`` columns.
        progress: the progress of each of its curriculum goals.
        start: the stretch's first step (exclusive).
        end: its last step (inclusive).
        window: the width of the windows over which the goals' progress and reached share are taken.
    """
    rows = (ev["step"] > start) & (ev["step"] <= end)
    if not rows.any():
        return ["-"] * 4
    along, reached = [], []
    for lo in range(start, end, window):
        sel = (cu["step"] > lo) & (cu["step"] <= lo + window)
        if sel.any():
            along.append(100 * float(np.nanmean(progress[sel])))
            reached.append(100 * float(cu["reached"][sel].mean()))
    goals = (cu["step"] > start) & (cu["step"] <= end)
    best = float(ev["success_rate"][rows].max())
    return [f"{best:.1f}" if best else "0",
            _span(list(ev["final_distance"][rows]), "{:.1f}"),
            _span(along) if along else "-",
            f"{int(cu['reached'][goals].sum())} of {int(goals.sum())} ({_span(reached)})" if reached else "-"]


def stretch_table(runs: dict[str, Path], edges: list[int], *, window: int = 5000) -> list[str]:
    """Markdown lines: a header and a row per stretch between consecutive ``edges`` (steps)."""
    head = ["Steps"]
    for label in runs:
        head += [f"{label}: best success", "final distance", "goals along the maze", "goals reached"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    loaded = [load_run(run) for run in runs.values()]
    for a, b in itertools.pairwise(edges):
        cells = [f"{a // 1000}k-{b // 1000}k"]
        for ev, cu, progress in loaded:
            cells += stretch_cells(ev, cu, progress, a, b, window=window)
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=DIR", help="a run directory (repeatable)")
    parser.add_argument("--edges", type=int, nargs="+", required=True, help="stretch edges in thousands of steps")
    parser.add_argument("--window", type=int, default=5000, help="window for the goal columns, in steps")
    args = parser.parse_args()
    runs = {}
    for item in args.run:
        label, sep, path = item.partition("=")
        if not sep or not (Path(path) / "eval.csv").is_file():
            parser.error(f"--run takes LABEL=DIR with DIR a run directory (holding eval.csv), not {item!r}")
        runs[label] = Path(path)
    if len(args.edges) < 2 or args.edges != sorted(args.edges):
        parser.error("--edges takes two or more increasing step counts in thousands, e.g. 0 25 40")
    print("\n".join(stretch_table(runs, [k * 1000 for k in args.edges], window=args.window)))


if __name__ == "__main__":
    main()
