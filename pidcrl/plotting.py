"""Pictures and curves (matplotlib, Agg back-end)."""

from __future__ import annotations

import csv
import json
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["save_png", "save_figure", "plot_maze", "save_maze_figure", "read_csv_columns", "stopped_solved",
           "ended_solved", "run_budget", "seed_curves", "partial_mask", "plot_success_curves", "plot_solved_share",
           "plot_curriculum_goals"]


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Saves an ``[H, W, 3]`` uint8 (or float in [0, 1]) image as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, image)
    return path


def save_figure(fig, path: str | Path, **savefig_kwargs) -> Path:
    """Lays out, saves (creating the folder) and closes a matplotlib figure."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, **savefig_kwargs)
    plt.close(fig)
    return path


def _as_hwc(image) -> np.ndarray:
    """``[3, H, W]`` tensor/array in ``[-1, 1]`` (pidcrl's image convention) -> ``[H, W, 3]`` in [0, 1];
    ``[H, W, 3]`` arrays are taken as they are (uint8 or floats in [0, 1])."""
    import torch

    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().float().numpy()
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        return np.clip((np.moveaxis(a, 0, -1) + 1) / 2, 0, 1)
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255
    return np.clip(a, 0, 1)


def plot_maze(
    ax,
    spec,
    *,
    heatmap=None,
    geometry=None,
    mask=None,
    goals=None,
    goal_kwargs: dict | None = None,
    wall_color: str = "0.25",
    wall_alpha: float = 0.75,
    mask_color: tuple[float, float, float] = (0.1, 0.4, 1.0),
    mask_alpha: float = 0.45,
    title: str | None = None,
):
    """Draws a maze in world coordinates: an optional heatmap, an optional mask, walls, goals.

    Args:
        ax: a matplotlib axes.
        spec: the :class:`~pidcrl.mazes.MazeSpec`.
        heatmap: ``[3, H, W]`` image in ``[-1, 1]`` (or ``[H, W, 3]`` uint8 / [0, 1]); placed with
            ``imshow(..., extent=geometry.extent)``.
        geometry: the image's :class:`~pidcrl.geometry.PixelGeometry`; default
            ``PixelGeometry.from_maze(spec)`` at the image's larger side.
        mask: optional ``[H, W]`` (or ``[1, H, W]``) bool overlay, drawn semi-transparent.
        goals: optional ``[N, 2]`` (or ``[2]``) world points drawn as markers.
        goal_kwargs: matplotlib ``scatter`` options of the goal markers.
        wall_color: colour of the walls.
        wall_alpha: opacity of the walls (drawn over the heatmap).
        mask_color: RGB of the mask overlay.
        mask_alpha: opacity of the mask overlay.
        title: axes title.

    Returns:
        The axes.
    """
    from matplotlib.colors import ListedColormap

    from pidcrl.geometry import PixelGeometry

    images = [x for x in (heatmap, mask) if x is not None]
    if images and geometry is None:
        h, w = np.asarray(_as_hwc(heatmap)).shape[:2] if heatmap is not None else np.asarray(mask).shape[-2:]
        geometry = PixelGeometry.from_maze(spec, resolution=int(max(h, w)))
    if heatmap is not None:
        img = _as_hwc(heatmap)
        if img.shape[:2] != geometry.shape:
            raise ValueError(f"heatmap is {img.shape[:2]} but the geometry is {geometry.shape}")
        ax.imshow(img, extent=geometry.extent, origin="upper", interpolation="nearest", zorder=0)
    if mask is not None:
        m = np.asarray(mask.detach().cpu() if hasattr(mask, "detach") else mask).reshape(geometry.shape)
        rgba = np.zeros((*m.shape, 4))
        rgba[..., :3] = mask_color
        rgba[..., 3] = m * mask_alpha
        ax.imshow(rgba, extent=geometry.extent, origin="upper", interpolation="nearest", zorder=1)
    walls = spec.walls.astype(float)
    ax.imshow(
        np.ma.masked_where(walls == 0, walls),
        extent=spec.extent,
        origin="upper",
        cmap=ListedColormap([wall_color]),
        alpha=wall_alpha,
        interpolation="nearest",
        zorder=2,
    )
    if goals is not None:
        g = np.asarray(goals.detach().cpu() if hasattr(goals, "detach") else goals, dtype=float).reshape(-1, 2)
        kw = {"marker": "x", "s": 60, "c": "tab:green", "linewidths": 2, "zorder": 3}
        kw.update(goal_kwargs or {})
        ax.scatter(g[:, 0], g[:, 1], **kw)
    xmin, xmax, ymin, ymax = spec.extent
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    return ax


def save_maze_figure(path: str | Path, spec, *, figsize: tuple[float, float] = (4, 4), dpi: int = 120, **kwargs) -> Path:
    """One :func:`plot_maze` panel saved to ``path`` (PNG, PDF, ...); ``kwargs`` go to it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=figsize)
    plot_maze(ax, spec, **kwargs)
    return save_figure(fig, path, dpi=dpi)


# --------------------------------------------------------------- run curves
def read_csv_columns(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a numeric CSV with a header (``eval.csv``, ``curriculum.csv``) as float arrays.

    The reference implementation's evaluation files (``shared/reference-results``: columns
    ``episode, episode_reward, episode_success_rate, step``) read as well: their
    ``episode_success_rate`` is this project's ``success_rate``."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    cols = {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}
    if "success_rate" not in cols and "episode_success_rate" in cols:
        cols["success_rate"] = cols["episode_success_rate"]
    return cols



def stopped_solved(summary: dict) -> bool:
    """Whether a run's ``summary.json`` (as a dict) says the early stop ended it
    (``stop_after_solved``: ``"stopped": "solved: ..."``, :func:`pidcrl.run_state.solved_reason`)."""
    return str(summary.get("stopped", "")).startswith("solved")


def ended_solved(eval_csv: str | Path) -> bool:
    """Whether the run of ``eval_csv`` was ended by the early stop (:func:`stopped_solved` of the
    ``summary.json`` beside it), that is, it held success 1.0 at its end."""
    try:
        summary = json.loads((Path(eval_csv).parent / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and stopped_solved(summary)


def run_budget(eval_csv: str | Path) -> float | None:
    """The step budget (``total_steps`` of the ``config.json`` beside ``eval_csv``), ``None`` where
    there is none (for example the reference implementation's curves)."""
    config = Path(eval_csv).parent / "config.json"
    budget = json.loads(config.read_text()).get("total_steps") if config.is_file() else None
    return float(budget) if budget else None


def seed_curves(paths: Sequence[str | Path], metric: str = "success_rate", *,
                until: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``metric`` of several runs on one step grid (every step any of them evaluated):
    ``(steps [T], values [runs, T])``, each run interpolated linearly between its own evaluations.
    A run ended by the early stop (:func:`ended_solved`) keeps its last value up to its budget
    (:func:`run_budget`) or ``until``, whichever is sooner, on the grid's steps and at that step;
    any other run is NaN outside its evaluations (after its end: unfinished, or shorter)."""
    runs = [(p, c) for p in paths if (c := read_csv_columns(p)) and metric in c]
    if not runs:
        return np.zeros(0), np.zeros((0, 0))
    held = {}
    for n, (p, c) in enumerate(runs):  # how far an early-stopped run is held
        if ended_solved(p):
            ends = [x for x in (run_budget(p), until) if x is not None]
            held[n] = max(min(ends), c["step"][-1]) if ends else c["step"][-1]
    steps = np.unique(np.concatenate([c["step"] for _, c in runs] + [list(held.values())]))
    values = np.full((len(runs), len(steps)), np.nan)
    for n, (_, c) in enumerate(runs):
        values[n] = np.interp(steps, c["step"], c[metric], left=np.nan, right=np.nan)
        if n in held:
            values[n, (steps > c["step"][-1]) & (steps <= held[n])] = c[metric][-1]
    return steps, values


def partial_mask(have: np.ndarray, runs: int) -> np.ndarray:
    """Where a mean curve is drawn dotted: the steps where some but not all of ``runs`` runs have a
    value (``have`` ``[T]``, how many do), and the full steps next to them, so that the dotted
    line joins the solid one on either side."""
    every = have == runs
    some = (have > 0) & ~every
    join = some.copy()
    join[:-1] |= some[1:] & every[:-1]
    join[1:] |= some[:-1] & every[1:]
    return join


def _step_axes(ax, *, ylabel: str, share: bool, max_step: float | None, title: str) -> None:
    """The axes of a curve over environment steps: labels, grid, title; ``share``: a 0-1 y axis;
    ``max_step``: the x axis ends there."""
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    if share:
        ax.set_ylim(-0.02, 1.02)
    if max_step:
        ax.set_xlim(0, max_step)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)


def _legend_below(fig, ax, out: str | Path) -> Path:
    """Saves the figure with its legend under the axis label, outside tight_layout's box, where
    it hides no curve."""
    legend = ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), fontsize=7, frameon=False)
    legend.set_in_layout(False)
    return save_figure(fig, out, bbox_inches="tight", bbox_extra_artists=[legend])


def plot_success_curves(groups: dict[str, Sequence[str | Path]], out: str | Path, *, title: str = "",
                        metric: str = "success_rate", dashed: Sequence[str] = (), max_step: float | None = None) -> Path:
    """Plots an ``eval.csv`` column (the success rate by default) against steps, one line per
    group: the mean over its runs (:func:`seed_curves`: a run the early stop ended held at its last
    value up to its budget or the longest run of the figure), with a +-std band where a group has
    several. Where some of a group's runs have no evaluation (unfinished or shorter), the mean over
    the others goes on dotted. Groups named in ``dashed`` (the reference implementation's curves) are
    drawn dashed; ``max_step`` limits the x axis. With more than two groups the legend goes below
    the axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    longest = [read_csv_columns(p) for paths in groups.values() for p in paths]
    until = max((c["step"][-1] for c in longest if c and metric in c), default=None)
    if max_step is not None and until is not None:
        until = min(until, max_step)
    for label, paths in groups.items():
        steps, values = seed_curves(paths, metric, until=until)
        if not len(values):
            continue
        have = np.isfinite(values).sum(0)
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # steps without any run: NaN
            mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
        n = len(values)
        every = have == n
        line, = ax.plot(steps, np.where(every, mean, np.nan), label=f"{label} ({n} run{'s' if n > 1 else ''})",
                        linestyle="--" if label in dashed else "-")
        if not every.all():  # the mean over the runs that have an evaluation, joined to the full one
            ax.plot(steps, np.where(partial_mask(have, n), mean, np.nan), linestyle=":", color=line.get_color())
        if n > 1:
            lo, hi = (np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1)) if metric == "success_rate" else (mean - std, mean + std)
            ax.fill_between(steps, lo, hi, alpha=0.12 if label in dashed else 0.25, color=line.get_color())
    _step_axes(ax, ylabel=metric.replace("_", " "), share=metric == "success_rate", max_step=max_step, title=title)
    if not ax.lines:
        return save_figure(fig, out)
    if len(groups) > 2:
        return _legend_below(fig, ax, out)
    ax.legend(loc="upper left", fontsize=8)
    return save_figure(fig, out)


def plot_solved_share(curves: dict[str, dict[str, np.ndarray]], out: str | Path, *, title: str = "",
                      dashed: Sequence[str] = (), max_step: float | None = None) -> Path:
    """Step curves of the share of seeds that have reached success 1.0 by each step, one per group
    (``step``, ``share`` and, where finite, a ``low``-``high`` band: what
    :func:`pidcrl.report.solved_share` gives). Groups named in ``dashed`` are drawn dashed;
    ``max_step`` limits the x axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for label, c in curves.items():
        line, = ax.step(c["step"], c["share"], where="post", label=label, linestyle="--" if label in dashed else "-")
        band = np.isfinite(c["low"]) & np.isfinite(c["high"])  # no interval (no variance): no width there
        if band.any():
            ax.fill_between(c["step"], np.where(band, c["low"], c["share"]), np.where(band, c["high"], c["share"]),
                            step="post", alpha=0.12 if label in dashed else 0.2, color=line.get_color())
    _step_axes(ax, ylabel="share of seeds at success 1.0", share=True, max_step=max_step, title=title)
    return _legend_below(fig, ax, out) if ax.lines else save_figure(fig, out)  # the curves rise across the plot


def plot_curriculum_goals(curriculum_csv: str | Path, spec, out: str | Path, *, panels: int = 4,
                          title: str = "") -> Path:
    """The curriculum goals of a run on the maze (the paper's Fig. 5): ``panels`` maze panels,
    one per equal slice of the run's steps, each goal coloured by the step it was set at, the
    final goal as a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = read_csv_columns(curriculum_csv)
    steps = cols.get("step", np.zeros(0))
    goals = np.stack([cols["goal_x"], cols["goal_y"]], -1) if len(steps) else np.zeros((0, 2))
    edges = np.linspace(0, steps.max() if len(steps) else 1, panels + 1)
    xmin, xmax, ymin, ymax = spec.extent
    fig, axes = plt.subplots(1, panels, figsize=(2.6 * panels, 2.6 * (ymax - ymin) / (xmax - xmin) + 0.6), dpi=120,
                             squeeze=False)
    norm = matplotlib.colors.Normalize(vmin=0, vmax=max(edges[-1], 1))
    for k, ax in enumerate(axes[0]):
        sel = (steps > edges[k]) & (steps <= edges[k + 1]) if k else (steps <= edges[1])
        plot_maze(ax, spec, goals=goals[sel], goal_kwargs={"c": steps[sel], "cmap": "viridis", "norm": norm,
                                                           "marker": "o", "s": 10, "linewidths": 0})
        ax.scatter(*spec.goal, marker="*", s=120, c="tab:red", zorder=4)
        ax.set_title(f"steps {edges[k]:,.0f}-{edges[k + 1]:,.0f}", fontsize=8)
        ax.tick_params(labelsize=6)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, out)
