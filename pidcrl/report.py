"""Results from run directories: the report (table, statistics, curves over seeds, goal pictures).

The per-run pictures (`success.png`, `curriculum.png`) are drawn by :mod:`pidcrl.plotting`, which
the training loop uses as well; this module sits above the loop and reads its run directories."""

from __future__ import annotations

import glob
import itertools
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from pidcrl.mazes import get_maze
from pidcrl.plotting import (plot_curriculum_goals, plot_solved_share, plot_success_curves, read_csv_columns,
                             run_budget)

__all__ = ["read_csv_columns", "plot_success_curves", "plot_curriculum_goals", "steps_to_success", "last_step",
           "unfinished", "seed_cell", "find_runs", "bootstrap_ci", "rank_test", "censored_steps", "logrank_test",
           "solved_share", "goal_window_table", "write_report", "report_tables"]

GOALS_CAPTION = "Curriculum goals over the run (first seed of each method):"
CURVES_CAPTION = ("Curves: the mean over a method's seeds, +- std; dotted where some of its seeds have no evaluation "
                  "(unfinished or shorter runs); a seed ended by the early stop is held at its last values "
                  "(success 1.0) up to its budget or the longest run of the figure. Share of seeds at success "
                  "1.0: Kaplan-Meier, with 95 % bands, a seed without a success counting up to its last evaluation.")
# widths of the goal table's step windows, the narrowest that gives at most MAX_GOAL_WINDOWS is chosen
GOAL_WINDOWS = (1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000)
MAX_GOAL_WINDOWS = 8


def steps_to_success(eval_csv: str | Path, *, level: float = 1.0) -> float | None:
    """The first evaluation step whose success rate is ``>= level`` (``None`` if never)."""
    cols = read_csv_columns(eval_csv)
    if not cols:
        return None
    hit = np.nonzero(cols["success_rate"] >= level - 1e-9)[0]
    return float(cols["step"][hit[0]]) if len(hit) else None


def last_step(eval_csv: str | Path) -> float:
    """The step of a run's last evaluation (0 for an empty curve)."""
    cols = read_csv_columns(eval_csv)
    return float(cols["step"][-1]) if cols and len(cols.get("step", ())) else 0.0


def unfinished(eval_csv: str | Path) -> tuple[float, float] | None:
    """``(last evaluated step, step budget)`` of a run that has not finished: its directory holds
    a ``config.json`` but no ``summary.json`` (the loop writes it when a run ends) and its curve
    stops short of the budget; ``None`` for a finished run, or a curve of another source."""
    if (Path(eval_csv).parent / "summary.json").is_file():
        return None
    budget = run_budget(eval_csv)
    last = last_step(eval_csv)
    return (last, float(budget)) if budget and last < budget else None


def seed_cell(eval_csv: str | Path, hit: float | None) -> str:
    """A seed's entry in a steps-to-success column: the steps, "-" for a finished run that never
    got there, "- (unfinished, 165k of 600k)" for one that has not got there yet."""
    if hit is not None:
        return f"{hit:,.0f}"
    left = unfinished(eval_csv)
    return "-" if left is None else f"- (unfinished, {steps_k(left[0])} of {steps_k(left[1])})"


def find_runs(directory: str | Path | Sequence[str | Path]) -> list[Path]:
    """The ``eval.csv`` files of a run directory or of a folder of run directories (seeds), or of
    several such directories (a list, or one string of comma-separated paths), pooled."""
    if isinstance(directory, str) and "," in directory:
        directory = directory.split(",")
    if not isinstance(directory, (str, Path)):
        return [p for d in directory for p in find_runs(d)]
    if any(c in str(directory) for c in "*?["):  # a glob of CSV files (the reference's curves)
        return sorted(Path(p) for p in glob.glob(str(directory)))
    directory = Path(directory)
    if (directory / "eval.csv").is_file():
        return [directory / "eval.csv"]
    return sorted(directory.glob("*/eval.csv"))


def _summary(paths: Sequence[Path]) -> dict:
    hits = [steps_to_success(p) for p in paths]
    reached = [h for h in hits if h is not None]
    columns = [c for c in map(read_csv_columns, paths) if c]
    final = [c["success_rate"][-1] for c in columns]
    wall = [c["wall_time_s"][-1] for c in columns if "wall_time_s" in c]
    share = []  # fraction of the run's wall time spent in the curriculum (summary.json)
    for p in paths:
        summary = Path(p).parent / "summary.json"
        if summary.is_file():
            d = json.loads(summary.read_text())
            if d.get("wall_time_s"):
                share.append(d.get("curriculum_time_s", 0.0) / d["wall_time_s"])
    return {"hits": hits, "reached": reached, "final": final, "wall": wall, "share": share}


def bootstrap_ci(values: Sequence[float], *, confidence: float = 0.95, seed: int = 0) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean (``scipy.stats.bootstrap``, 10,000 resamples,
    seeded); ``None`` for fewer than two values."""
    from scipy.stats import bootstrap

    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return None
    if np.all(values == values[0]):
        return float(values[0]), float(values[0])
    res = bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=10_000, method="percentile",
                    random_state=np.random.default_rng(seed))
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def censored_steps(eval_csv: str | Path, *, level: float = 1.0) -> tuple[float, bool]:
    """A run's steps to the first success ``>= level`` as survival data: ``(step, True)`` where it
    got there, ``(last evaluated step, False)`` where it has not (right-censored: the run ended, or
    has not ended yet, without it; 0 for an empty curve)."""
    hit = steps_to_success(eval_csv, level=level)
    if hit is not None:
        return hit, True
    return last_step(eval_csv), False


def _censored_data(runs: Sequence[tuple[float, bool]]):
    from scipy.stats import CensoredData

    return CensoredData(uncensored=[s for s, hit in runs if hit], right=[s for s, hit in runs if not hit])


def _logrank_z(steps: np.ndarray, hits: np.ndarray, in_a: np.ndarray) -> np.ndarray:
    """The log-rank statistic of ``scipy.stats.logrank`` (observed minus expected successes of the
    first group over the square root of their variance, summed over the steps where a seed got
    there) for pooled seeds ``steps``/``hits`` ``[n]`` and group memberships ``in_a`` ``[..., n]``
    (1 for the first group), all memberships at once; NaN where the variance is 0."""
    times = np.unique(steps[hits])
    at_risk = (steps[None, :] >= times[:, None]).astype(np.float64)  # [J, n]
    got_there = ((steps[None, :] == times[:, None]) & hits[None, :]).astype(np.float64)
    n, d = at_risk.sum(1), got_there.sum(1)
    share = (in_a @ at_risk.T) / n  # [..., J]: the first group's share of the seeds at risk
    observed = in_a @ got_there.sum(0)
    variance = (d * share * (1 - share) * np.where(n > 1, (n - d) / np.maximum(n - 1, 1), 0.0)).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(variance > 0, (observed - (d * share).sum(-1)) / np.sqrt(variance), np.nan)


def logrank_test(a: Sequence[tuple[float, bool]], b: Sequence[tuple[float, bool]], *,
                 resamples: int = 20_000, seed: int = 0) -> dict[str, float]:
    """Two-sided log-rank test of two methods' steps to the first success 1.0, each seed given as
    :func:`censored_steps`: a seed without a success counts as one that has not got there by its
    last evaluation, so unfinished seeds and runs of different lengths count for the steps they
    ran. ``z`` is ``scipy.stats.logrank``'s statistic (> 0: the first method gets there sooner than
    the pooled rate predicts). ``p`` is a permutation p: the share of the ways of splitting the
    pooled seeds into groups of the two sizes whose statistic is at least as extreme, doubled for
    the smaller side (every split where there are at most ``resamples``, else a seeded random
    sample of that many, the observed split counted once more). The normal approximation of
    ``logrank``'s own p is too optimistic with a handful of seeds a side (0.030 where the exact p
    is 0.056, 5 against 5). The permutation treats the seeds as exchangeable, censoring included.
    ``z`` and ``p`` are NaN where neither method has a success or the statistic has no variance."""
    import warnings
    from math import comb

    from scipy.stats import logrank

    nan = {"z": float("nan"), "p": float("nan"), "n_a": len(a), "n_b": len(b)}
    if not any(hit for _, hit in (*a, *b)) or not a or not b:
        return nan
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # no variance (every success at one tied step): NaN
        z = float(logrank(_censored_data(a), _censored_data(b)).statistic)
    if not np.isfinite(z):
        return nan
    steps = np.array([s for s, _ in (*a, *b)], dtype=np.float64)
    hits = np.array([h for _, h in (*a, *b)], dtype=bool)
    n, k = len(steps), len(a)
    exact = comb(n, k) <= resamples
    if exact:
        splits = np.array(list(itertools.combinations(range(n), k)))
    else:
        splits = np.argsort(np.random.default_rng(seed).random((resamples, n)), axis=1)[:, :k]
    in_a = np.zeros((len(splits), n))
    np.put_along_axis(in_a, splits, 1.0, axis=1)
    zs = np.nan_to_num(_logrank_z(steps, hits, in_a), nan=0.0)
    tol = 1e-9 * max(1.0, abs(z))
    extreme = np.array([(zs >= z - tol).sum(), (zs <= z + tol).sum()], dtype=np.float64)
    p_sides = extreme / len(zs) if exact else (extreme + 1) / (len(zs) + 1)
    return {"z": z, "p": float(min(1.0, 2 * p_sides.min())), "n_a": len(a), "n_b": len(b)}


def solved_share(runs: Sequence[tuple[float, bool]], *, confidence: float = 0.95) -> dict[str, np.ndarray]:
    """The Kaplan-Meier estimate (``scipy.stats.ecdf`` on censored data) of the share of seeds that
    have reached success 1.0 by each step, seeds given as :func:`censored_steps`, with its pointwise
    ``confidence`` interval (log-log; NaN where the estimate has no variance). Returns ``step``,
    ``share``, ``low`` and ``high``: a step function from step 0 (share 0) to the longest seed's
    last evaluation, its value at ``step[i]`` holding until ``step[i + 1]``."""
    import warnings

    from scipy.stats import ecdf

    end = max((s for s, _ in runs), default=0.0)
    if not any(hit for _, hit in runs):
        return {"step": np.array([0.0, end]), "share": np.zeros(2),
                "low": np.full(2, np.nan), "high": np.full(2, np.nan)}
    cdf = ecdf(_censored_data(runs)).cdf
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # "undefined at some observations": NaN there
        ci = cdf.confidence_interval(confidence_level=confidence, method="log-log")
    out = {"step": cdf.quantiles, "share": cdf.probabilities,
           "low": ci.low.probabilities, "high": ci.high.probabilities}
    return {k: np.concatenate([[0.0], v]).astype(np.float64) for k, v in out.items()}


def rank_test(a: Sequence[float | None], b: Sequence[float | None]) -> dict[str, float]:
    """Two-sided Mann-Whitney U test (``scipy.stats.mannwhitneyu``) of two methods' steps to the
    first success 1.0 over independent seeds; a seed that never gets there (``None``) ranks after
    every seed that does (as infinitely many steps)."""
    from scipy.stats import mannwhitneyu

    x = [np.inf if v is None else v for v in a]
    y = [np.inf if v is None else v for v in b]
    res = mannwhitneyu(x, y, alternative="two-sided")
    return {"u": float(res.statistic), "p": float(res.pvalue), "n_a": len(x), "n_b": len(y)}


def _p(p: float) -> str:
    return f"{p:.3f}" if p >= 0.001 else "< 0.001"


def steps_k(step: float) -> str:
    """A step count as the tables write it: ``0``, ``165k``, ``1.2M``."""
    return "0" if step == 0 else (f"{step / 1e6:g}M" if step >= 1e6 else f"{step / 1000:g}k")


def read_curriculum_goals(run: Path) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
    """A run directory's ``curriculum.csv`` columns and each goal's progress along its maze
    (:meth:`pidcrl.mazes.MazeSpec.path_progress`, the maze named by its ``config.json``).

    Args:
        run: the run directory.

    Returns:
        ``(columns, progress)``, or ``None`` when the run has no ``curriculum.csv`` rows or no
        ``config.json``.
    """
    run = Path(run)
    if not (run / "curriculum.csv").is_file() or not (run / "config.json").is_file():
        return None
    cols = read_csv_columns(run / "curriculum.csv")
    if not cols or not len(cols["step"]):
        return None
    spec = get_maze(json.loads((run / "config.json").read_text())["maze"])
    return cols, spec.path_progress(np.stack([cols["goal_x"], cols["goal_y"]], -1))


def goal_window_table(runs: dict[str, Sequence[Path]], *, window: int | None = None) -> list[str]:
    """Where each method's curriculum put its goals and how many its agent reached, per window of
    steps: from the ``curriculum.csv`` beside each ``eval.csv`` (runs without one are left out),
    for each window the share of that window's episode goals the agent reached and the mean
    progress of those goals towards the maze's final goal, each averaged over the seeds whose run lasts
    into the window. Progress is :meth:`pidcrl.mazes.MazeSpec.path_progress`: how far along the
    maze from the start to the final goal a goal lies, 0 % at the start and 100 % at the goal.

    Args:
        runs: label -> the ``eval.csv`` files of its seeds (:func:`find_runs`).
        window: the window's width in steps; ``None`` takes the narrowest of :data:`GOAL_WINDOWS`
            that covers the longest run in at most :data:`MAX_GOAL_WINDOWS` windows.

    Returns:
        Markdown lines (a caption and a table), empty when no run has a ``curriculum.csv``.
    """
    if window is not None and window <= 0:
        raise ValueError(f"the goal window must be a positive number of steps, not {window}")
    per_label: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for label, paths in runs.items():
        for p in paths:
            goals = read_curriculum_goals(Path(p).parent)
            if goals is None:
                continue
            cols, progress = goals
            per_label.setdefault(label, []).append((cols["step"], cols["reached"], progress))
    if not per_label:
        return []
    longest = max(steps.max() for seeds in per_label.values() for steps, _, _ in seeds)
    if window is None:
        window = next((w for w in GOAL_WINDOWS if np.ceil(longest / w) <= MAX_GOAL_WINDOWS), GOAL_WINDOWS[-1])
    n = int(np.ceil(longest / window))
    edges = [k * window for k in range(n + 1)]
    lines = ["", f"Curriculum goals per {window:,}-step window (from each run's `curriculum.csv`, mean over the seeds): "
             "the share of the episodes' goals the agent reached / how far along the maze from the start to the final "
             "goal they lie on average (0 % in the start's cell, 100 % in the goal's); "
             "in brackets the number of seeds where not all of them last into the window:", "",
             "| method | " + " | ".join(f"{steps_k(a)}-{steps_k(b)}" for a, b in itertools.pairwise(edges)) + " |",
             "|---|" + "---|" * n]
    for label, seeds in per_label.items():
        cells = []
        for a, b in itertools.pairwise(edges):
            reached, progress = [], []
            for steps, hit, p in seeds:
                sel = (steps > a) & (steps <= b)
                if sel.any():
                    reached.append(hit[sel].mean())
                    progress.append(np.nanmean(p[sel]) if np.isfinite(p[sel]).any() else np.nan)
            cell = f"{100 * np.mean(reached):.0f} % / {100 * np.nanmean(progress):.0f} %" if reached else "-"
            cells.append(cell + (f" ({len(reached)})" if reached and len(reached) < len(seeds) else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def write_report(groups: dict[str, str | Path | Sequence[str | Path]], out: str | Path, *, title: str = "",
                 references: dict[str, str | Path | Sequence[str | Path]] | None = None,
                 compare: Sequence[tuple[str, str]] = (), goal_window: int | None = None) -> Path:
    """From run directories alone: ``success.png`` and ``final_distance.png`` (mean +- std over
    seeds per group; the distance to the goal at the end of the test episodes), ``solved.png``
    (the share of seeds at success 1.0 by each step, Kaplan-Meier with 95 % bands:
    :func:`solved_share`), ``goals_<method>.png`` (the curriculum goals of each method's first
    seed on the maze, the paper's Fig. 5) and ``report.md`` (steps to success 1.0 per seed and
    mean +- std, "-" where a seed never gets there, as in the paper's Table I; final success; wall
    time; the share of it spent in the curriculum). ``references`` (label -> CSV files or a glob
    of them, for example the reference implementation's evaluation curves) are drawn dashed on the
    same axes, up to the longest of this project's runs, and get rows of their own in the table.
    Each method's row has a 95 % bootstrap interval of its mean steps (:func:`bootstrap_ci`, over
    the seeds that reach 1.0), and each ``(a, b)`` pair of labels in ``compare`` rank tests
    (:func:`rank_test`, left out while a seed without a success is unfinished, and
    :func:`logrank_test`); a table of the curriculum goals per window of ``goal_window`` steps
    follows (:func:`goal_window_table`).
    Returns ``report.md``'s path. A label whose path holds no runs, or a bad window, raises
    ``ValueError`` before any file is written."""
    runs = {label: find_runs(d) for label, d in groups.items()}
    refs = {f"{label}": find_runs(d) for label, d in (references or {}).items()}
    for given, found in ((groups, runs), (references or {}, refs)):
        for label, paths in found.items():
            if not paths:  # before any file: a mistyped path writes none
                raise ValueError(f"{label!r}: no runs found at {given[label]}; give a run directory (with eval.csv), "
                                 "a folder of run directories (seeds) or a glob of evaluation CSV files")
    goal_lines = goal_window_table(runs, window=goal_window)  # before any file: a bad window writes none
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ours = [c["step"][-1] for paths in runs.values() for c in map(read_csv_columns, paths) if c]
    curves = {**runs, **refs}
    plot_success_curves(curves, out / "success.png", title=title, dashed=list(refs),
                        max_step=max(ours) if ours and refs else None)
    plot_success_curves(runs, out / "final_distance.png", title=title, metric="final_distance")
    censored = {label: [censored_steps(p) for p in paths] for label, paths in curves.items()}
    plot_solved_share({label: solved_share(c) for label, c in censored.items()}, out / "solved.png", title=title,
                      dashed=list(refs), max_step=max(ours) if ours and refs else None)
    lines = [f"# {title or 'Report'}", "",
             "![success](success.png) ![final distance](final_distance.png) ![seeds at success 1.0](solved.png)", "",
             CURVES_CAPTION, "",
             "| method | seeds | steps to success 1.0 (mean +- std) | 95 % interval of the mean | per seed "
             "| final success | wall time / seed (s) | curriculum share of wall time |",
             "|---|---|---|---|---|---|---|---|"]
    summaries = {label: _summary(paths) for label, paths in curves.items()}
    for label, paths in curves.items():
        s = summaries[label]
        ci = bootstrap_ci(s["reached"])
        interval = "-" if ci is None else f"{ci[0]:,.0f}-{ci[1]:,.0f}"
        if s["reached"] and len(s["reached"]) == len(paths):
            steps = f"{np.mean(s['reached']):,.0f} +- {np.std(s['reached']):,.0f}"
        elif s["reached"]:
            steps = f"- ({len(s['reached'])} of {len(paths)} seeds reach it)"
        else:
            steps = "-"
        per_seed = ", ".join(seed_cell(p, h) for p, h in zip(paths, s["hits"], strict=True))
        final = f"{np.mean(s['final']):.2f}" if s["final"] else "-"
        wall = f"{np.mean(s['wall']):,.0f}" if s["wall"] else "-"
        share = f"{100 * np.mean(s['share']):.1f} %" if s["share"] else "-"
        lines.append(f"| {label} | {len(paths)} | {steps} | {interval} | {per_seed} | {final} | {wall} | {share} |")
    if compare:
        lines += ["", "Rank tests of the steps to the first success 1.0 over independent seeds, two-sided: "
                  "Mann-Whitney U (a seed that never gets there ranks last; \"-\" where a seed without a success "
                  "has not finished, which it would count as never) and the log-rank test (a seed without a "
                  "success counts as not there by its last evaluation; z > 0: the first method gets there sooner; "
                  "p by permutation of the seeds between the two methods):",
                  "", "| methods | seeds | Mann-Whitney U | p | log-rank z | p |", "|---|---|---|---|---|---|"]
        for a, b in compare:
            missing = [x for x in (a, b) if x not in summaries]
            if missing:
                raise ValueError(f"--compare names {missing[0]!r}, which is not a label of this report "
                                 f"({', '.join(summaries)})")
            pending = any(h is None and unfinished(p) is not None
                          for x in (a, b) for p, h in zip(curves[x], summaries[x]["hits"], strict=True))
            t = rank_test(summaries[a]["hits"], summaries[b]["hits"])
            mw = "- | -" if pending else f"{t['u']:.1f} | {_p(t['p'])}"
            lr = logrank_test(censored[a], censored[b])
            lrs = "- | -" if np.isnan(lr["p"]) else f"{lr['z']:+.2f} | {_p(lr['p'])}"
            lines.append(f"| {a} vs {b} | {t['n_a']} vs {t['n_b']} | {mw} | {lrs} |")
    if refs:
        lines += ["", f"Dashed, and rows {', '.join(refs)}: curves given with `--reference` (each run's evaluation "
                  "file as it was shipped, its whole length in the table, drawn up to this report's longest run)."]
    lines += goal_lines
    pictures = []
    for label, paths in runs.items():  # the curriculum goals of each method's first seed (paper Fig. 5)
        run = Path(paths[0]).parent if paths else None
        if run is None or not (run / "curriculum.csv").is_file() or not (run / "config.json").is_file():
            continue
        spec = get_maze(json.loads((run / "config.json").read_text())["maze"])
        name = "goals_" + "".join(c if c.isalnum() else "_" for c in label) + ".png"
        plot_curriculum_goals(run / "curriculum.csv", spec, out / name, title=f"{label}: curriculum goals ({run.name})")
        pictures.append(f"![{label} curriculum goals]({name})")
    if pictures:
        lines += ["", GOALS_CAPTION, ""] + pictures
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return out / "report.md"


def report_tables(report_md: str | Path) -> str:
    """The tables and statistics of a ``report.md`` that :func:`write_report` wrote: its text without
    the heading, the figure lines and the goal pictures' caption (for pasting into other documents,
    as ``pidcrl results`` does)."""
    text = Path(report_md).read_text() if isinstance(report_md, Path) else report_md
    kept = [line for line in text.splitlines()
            if not line.startswith(("#", "![")) and line != GOALS_CAPTION]
    out: list[str] = []
    for line in kept:  # no leading, trailing or repeated blank lines
        if line.strip() or (out and out[-1].strip()):
            out.append(line)
    while out and not out[-1].strip():
        out.pop()
    return "\n".join(out)
