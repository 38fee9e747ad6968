"""Results from run directories: success curves (mean and std over seeds)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["read_eval_csv", "plot_success_curves"]


def read_eval_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of an ``eval.csv`` as float arrays."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def plot_success_curves(groups: dict[str, Sequence[str | Path]], out: str | Path, *, title: str = "") -> Path:
    """Plots the success rate against steps, one line per group (mean over its ``eval.csv``
    files, with a +-std band where a group has several seeds). Seeds are cut to the shortest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=120)
    for label, paths in groups.items():
        runs = [read_eval_csv(p) for p in paths]
        runs = [r for r in runs if r]
        if not runs:
            continue
        n = min(len(r["step"]) for r in runs)
        steps = runs[0]["step"][:n]
        succ = np.stack([r["success_rate"][:n] for r in runs])
        mean, std = succ.mean(0), succ.std(0)
        ax.plot(steps, mean, label=f"{label} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
        if len(runs) > 1:
            ax.fill_between(steps, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), alpha=0.25)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    if ax.lines:
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
