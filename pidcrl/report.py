"""Results from run directories: the report (table, statistics, curves over seeds, goal pictures).

The per-run pictures (`success.png`, `curriculum.png`) are drawn by :mod:`pidcrl.plotting`, which
the training loop uses as well; this module sits above the loop and reads its run directories."""

from __future__ import annotations

import glob
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from pidcrl.mazes import get_maze
from pidcrl.plotting import plot_curriculum_goals, plot_success_curves, read_csv_columns

__all__ = ["read_csv_columns", "plot_success_curves", "plot_curriculum_goals",
           "steps_to_success", "find_runs", "bootstrap_ci", "rank_test", "write_report", "report_tables"]

GOALS_CAPTION = "Curriculum goals over the run (first seed of each method):"


def steps_to_success(eval_csv: str | Path, *, level: float = 1.0) -> float | None:
    """The first evaluation step whose success rate is ``>= level`` (``None`` if never)."""
    cols = read_csv_columns(eval_csv)
    if not cols:
        return None
    hit = np.nonzero(cols["success_rate"] >= level - 1e-9)[0]
    return float(cols["step"][hit[0]]) if len(hit) else None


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


def rank_test(a: Sequence[float | None], b: Sequence[float | None]) -> dict[str, float]:
    """Two-sided Mann-Whitney U test (``scipy.stats.mannwhitneyu``) of two methods' steps to the
    first success 1.0 over independent seeds; a seed that never gets there (``None``) ranks after
    every seed that does (as infinitely many steps)."""
    from scipy.stats import mannwhitneyu

    x = [np.inf if v is None else v for v in a]
    y = [np.inf if v is None else v for v in b]
    res = mannwhitneyu(x, y, alternative="two-sided")
    return {"u": float(res.statistic), "p": float(res.pvalue), "n_a": len(x), "n_b": len(y)}


def write_report(groups: dict[str, str | Path | Sequence[str | Path]], out: str | Path, *, title: str = "",
                 references: dict[str, str | Path | Sequence[str | Path]] | None = None,
                 compare: Sequence[tuple[str, str]] = ()) -> Path:
    """From run directories alone: ``success.png`` and ``final_distance.png`` (mean +- std over
    seeds per group; the distance to the goal at the end of the test episodes), ``goals_<method>.png``
    (the curriculum goals of each method's first seed on the maze, the paper's Fig. 5) and
    ``report.md`` (steps to success 1.0 per seed and mean +- std, "-" where a seed never gets
    there, as in the paper's Table I; final success; wall time; the share of it spent in the
    curriculum). ``references`` (label -> CSV files or a glob of them, for example the reference
    implementation's evaluation curves) are drawn dashed on the same axes, up to the longest of
    this project's runs, and get rows of their own in the table. Each method's row has a 95 %
    bootstrap interval of its mean steps (:func:`bootstrap_ci`, over the seeds that reach 1.0), and
    each ``(a, b)`` pair of labels in ``compare`` a rank test (:func:`rank_test`). Returns
    ``report.md``'s path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {label: find_runs(d) for label, d in groups.items()}
    ours = [c["step"][-1] for paths in runs.values() for c in map(read_csv_columns, paths) if c]
    refs = {f"{label}": find_runs(d) for label, d in (references or {}).items()}
    curves = {**runs, **refs}
    plot_success_curves(curves, out / "success.png", title=title, dashed=list(refs),
                        max_step=max(ours) if ours and refs else None)
    plot_success_curves(runs, out / "final_distance.png", title=title, metric="final_distance")
    lines = [f"# {title or 'Report'}", "", "![success](success.png) ![final distance](final_distance.png)", "",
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
        per_seed = ", ".join("-" if h is None else f"{h:,.0f}" for h in s["hits"])
        final = f"{np.mean(s['final']):.2f}" if s["final"] else "-"
        wall = f"{np.mean(s['wall']):,.0f}" if s["wall"] else "-"
        share = f"{100 * np.mean(s['share']):.1f} %" if s["share"] else "-"
        lines.append(f"| {label} | {len(paths)} | {steps} | {interval} | {per_seed} | {final} | {wall} | {share} |")
    if compare:
        lines += ["", "Rank tests of the steps to the first success 1.0 (two-sided Mann-Whitney U over independent "
                  "seeds; a seed that never gets there ranks last):", "", "| methods | seeds | U | p |", "|---|---|---|---|"]
        for a, b in compare:
            missing = [x for x in (a, b) if x not in summaries]
            if missing:
                raise ValueError(f"--compare names {missing[0]!r}, which is not a label of this report "
                                 f"({', '.join(summaries)})")
            t = rank_test(summaries[a]["hits"], summaries[b]["hits"])
            lines.append(f"| {a} vs {b} | {t['n_a']} vs {t['n_b']} | {t['u']:.1f} | {t['p']:.3f} |")
    if refs:
        lines += ["", f"Dashed, and rows {', '.join(refs)}: curves given with `--reference` (each run's evaluation "
                  "file as it was shipped, its whole length in the table, drawn up to this report's longest run)."]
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
