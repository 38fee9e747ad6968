"""Candidate quality of a Palette model on held-out recorded episodes (``pidcrl palette eval``).

For each held-out episode ``i`` the heatmap of its trajectory (no marker) is inpainted ``k``
times and the candidate goals are compared with the teacher's goal of episode ``i + 1``:

* ``valid_fraction``: candidates with exactly one marker, in bounds and in free space;
* ``distance_mean`` / ``distance_min``: distance from the teacher's next goal, mean over valid
  candidates and best valid candidate per episode, averaged over episodes;
* ``diversity``: mean pairwise distance between an episode's valid candidates;
* ``goal_in_mask``: share of the inference masks that hold the teacher's next goal (its pixel);
  the sampler keeps every unmasked pixel, so a goal outside the mask cannot be drawn;
* ``valid_off_path``: share of the valid candidates whose pixel is not on the episode's path
  (the undilated heatmap's non-white pixels: where the agent has not been);
* ``valid_new_cell``: share of the valid candidates in a maze cell the episode never entered;
* ``progress_*``: how far along the maze from the start to the final goal
  (:meth:`~pidcrl.mazes.MazeSpec.path_progress`, 0 in the start's cell, 1 in the goal's), mean over
  episodes, of the teacher's next goal (``progress_next_goal``), of the farthest point the
  episode reached (``progress_frontier``), of the valid candidates (``progress_candidates``), of
  the farthest valid candidate (``progress_best_candidate``) and of their mean, moved to the
  nearest free point where it falls in a wall (``progress_average``: the averaging selector's goal),
  and of the valid candidate farthest from the episode's heatmap (``progress_novelty``: the
  novelty selector's goal at temperature 0);
* ``latency_ms``: wall time of one call (``k`` candidates of one heatmap), median over calls;
* ``status_*``: fraction of candidates per :class:`~pidcrl.image.MarkerStatus`.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from pidcrl.dataset import load_trajectories
from pidcrl.image import MarkerStatus, distance_to_drawing, non_white, to_uint8
from pidcrl.palette.model import Palette, SamplerConfig, load_palette
from pidcrl.palette.train import select_episodes, split_episodes

__all__ = ["evaluate_palette", "save_palette_grid", "write_palette_eval", "held_out_episodes"]


def evaluate_palette(
    palette: Palette,
    episodes: TensorDict,
    *,
    k: int = 8,
    sampling: SamplerConfig | None = None,
    seed: int = 0,
    progress: bool = False,
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Quality metrics on recorded ``episodes`` ``[N]`` (one :meth:`Palette.propose` call each, as in the
    curriculum loop).

    Returns:
        ``(metrics, per_episode)``: the figures above, and arrays ``goals`` ``[N, k, 2]``,
        ``valid`` ``[N, k]``, ``status`` ``[N, k]``, ``target`` ``[N, 2]``.
    """
    gen = torch.Generator().manual_seed(seed)
    heat = palette.heatmaps(episodes["positions"])
    target = episodes["next_goal"].float()
    goals, valid, status, times, in_mask = [], [], [], [], []
    t_idx, _ = palette.geometry.pixel_index(target)  # [N, 2]
    it = range(episodes.shape[0])
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="Palette eval", unit="episode")
    for i in it:
        t0 = time.perf_counter()
        out = palette.propose(heat[i : i + 1], k=k, generator=gen, sampling=sampling)
        times.append(time.perf_counter() - t0)
        goals.append(out["goals"][0])
        valid.append(out["valid"][0])
        status.append(out["status"][0])
        in_mask.append(out["masks"][0, :, 0, t_idx[i, 0], t_idx[i, 1]])
    goals, valid, status = torch.stack(goals), torch.stack(valid), torch.stack(status)
    # where the agent has been: the undilated path's pixels, and the maze cells it entered
    g_idx, _ = palette.geometry.pixel_index(goals.nan_to_num(0.0))  # [N, k, 2]
    path = non_white(heat)  # [N, H, W]
    on_path = path[torch.arange(len(goals))[:, None], g_idx[..., 0], g_idx[..., 1]]
    spec = palette.spec
    rows, cols = spec.shape
    cr, cc = spec.cell_of(episodes["positions"].numpy())
    visited = np.zeros((len(goals), rows, cols), dtype=bool)
    ok = (cr >= 0) & (cr < rows) & (cc >= 0) & (cc < cols)
    visited[np.nonzero(ok)[0], cr[ok], cc[ok]] = True
    gr, gc = spec.cell_of(goals.nan_to_num(0.0).numpy())
    gr, gc = np.clip(gr, 0, rows - 1), np.clip(gc, 0, cols - 1)
    new_cell = torch.as_tensor(~visited[np.arange(len(goals))[:, None], gr, gc])
    dist = (goals - target[:, None]).norm(dim=-1)  # [N, k]
    dist_valid = torch.where(valid, dist, torch.nan)
    has = valid.any(1)
    pair = (goals[:, :, None] - goals[:, None]).norm(dim=-1)  # [N, k, k]
    both = valid[:, :, None] & valid[:, None] & ~torch.eye(k, dtype=torch.bool)
    div = torch.where(both, pair, 0.0).sum((1, 2)) / both.sum((1, 2)).clamp_min(1)
    # how far along the maze: the teacher's next goal, the episode's frontier, the candidates, their mean
    prog_target = spec.path_progress(target.numpy())
    prog_frontier = np.nanmax(spec.path_progress(episodes["positions"].numpy()), axis=1)
    prog = np.where(valid.numpy(), spec.path_progress(goals.nan_to_num(0.0).numpy()), np.nan)  # [N, k]
    w = valid.to(goals.dtype)[..., None]
    mean = ((goals.nan_to_num(0.0) * w).sum(1) / w.sum(1).clamp_min(1)).double().numpy()[has.numpy()]
    mean = np.where(spec.is_free(mean)[:, None], mean, spec.nearest_free(mean, margin=spec.agent_radius))
    h = has.numpy()
    novel = torch.where(valid, distance_to_drawing(heat, goals.nan_to_num(0.0), palette.geometry), -1.0).argmax(1)
    prog_novel = prog[np.arange(len(goals)), novel.numpy()]
    metrics = {
        "episodes": float(episodes.shape[0]),
        "k": float(k),
        "valid_fraction": valid.float().mean().item(),
        "episodes_with_valid": has.float().mean().item(),
        "distance_mean": dist_valid[has].nanmean(1).mean().item() if has.any() else float("nan"),
        "distance_min": dist_valid[has].nan_to_num(float("inf")).amin(1).mean().item() if has.any() else float("nan"),
        "diversity": div[both.sum((1, 2)) > 0].mean().item() if (both.sum((1, 2)) > 0).any() else float("nan"),
        "goal_in_mask": torch.stack(in_mask).float().mean().item(),
        "valid_off_path": (~on_path & valid).sum().item() / max(1, int(valid.sum())),
        "valid_new_cell": (new_cell & valid).sum().item() / max(1, int(valid.sum())),
        "progress_next_goal": float(np.nanmean(prog_target)),
        "progress_frontier": float(np.nanmean(prog_frontier)),
        "progress_candidates": float(np.nanmean(prog)) if h.any() else float("nan"),
        "progress_best_candidate": float(np.nanmean(np.nanmax(prog[h], axis=1))) if h.any() else float("nan"),
        "progress_average": float(np.nanmean(spec.path_progress(mean))) if h.any() else float("nan"),
        "progress_novelty": float(np.nanmean(prog_novel[h])) if h.any() else float("nan"),
        "latency_ms": 1000 * statistics.median(times),
    }
    for s in MarkerStatus:
        metrics[f"status_{s.name.lower()}"] = (status == int(s)).float().mean().item()
    per_episode = {"goals": goals.numpy(), "valid": valid.numpy(), "status": status.numpy(), "target": target.numpy()}
    return metrics, per_episode


def save_palette_grid(
    path: str | Path,
    palette: Palette,
    episodes: TensorDict,
    *,
    k: int = 8,
    sampling: SamplerConfig | None = None,
    seed: int = 0,
) -> Path:
    """The paper's Fig. 2 as a PNG: per episode (rows) the input heatmap, one mask, the ``k``
    inpainted images, and the maze with the recovered candidates (valid: blue, invalid: grey
    crosses) and the teacher's next goal (green star)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pidcrl.plotting import plot_maze, save_figure

    gen = torch.Generator().manual_seed(seed)
    heat = palette.heatmaps(episodes["positions"])
    n = episodes.shape[0]
    fig, axes = plt.subplots(n, k + 3, figsize=(1.3 * (k + 3), 1.4 * n), squeeze=False)
    for i in range(n):
        out = palette.propose(heat[i : i + 1], k=k, generator=gen, sampling=sampling)
        row = axes[i]
        row[0].imshow(to_uint8(heat[i]))
        row[1].imshow(out["masks"][0, 0, 0].numpy(), cmap="gray_r")
        for j in range(k):
            row[2 + j].imshow(to_uint8(out["images"][0, j]))
            row[2 + j].set_title("ok" if out["valid"][0, j] else MarkerStatus(int(out["status"][0, j])).name.lower(),
                                 fontsize=6, pad=2)
        ax = row[-1]
        plot_maze(ax, palette.spec)
        g, v = out["goals"][0].numpy(), out["valid"][0].numpy()
        ax.scatter(*g[v].T, s=12, c="tab:blue", zorder=3)
        ax.scatter(*np.nan_to_num(g[~v], nan=-1e3).T, s=12, c="grey", marker="x", zorder=3)
        ax.scatter(*episodes["next_goal"][i].numpy(), s=40, c="tab:green", marker="*", zorder=4)
        for a in row:
            a.set_xticks([])
            a.set_yticks([])
    for a, title in zip(axes[0], ["input", "mask"] + [f"out {j}" for j in range(k)] + ["candidates"], strict=True):
        a.set_title(title, fontsize=7) if a.get_title() == "" else a.set_title(f"{title}\n{a.get_title()}", fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def held_out_episodes(palette: Palette, data: str | Path) -> TensorDict:
    """The recorded episodes a model was not trained on (its config's ``holdout_fraction``)."""
    dataset = load_trajectories(data)
    if dataset["meta"]["maze"] != palette.spec.name:
        raise ValueError(f"{data} is a {dataset['meta']['maze']} recording, the model is for {palette.spec.name}")
    dataset = select_episodes(dataset, palette.config.max_step)  # the held-out episodes of its training
    _, held = split_episodes(dataset.shape[0], palette.config.holdout_fraction)
    if len(held) == 0:
        raise ValueError(f"the model was trained on every episode of {data} (holdout_fraction=0): nothing held out")
    return dataset[held]


def write_palette_eval(
    checkpoint: str | Path,
    data: str | Path,
    out: str | Path,
    *,
    k: int = 8,
    sampler: str | None = None,
    steps: int | None = None,
    episodes: int | None = None,
    seed: int = 0,
) -> Path:
    """``pidcrl palette eval``: ``metrics.json``, ``metrics.md`` and ``grid.png`` in ``out``."""
    import json

    palette = load_palette(checkpoint)
    held = held_out_episodes(palette, data)
    if episodes is not None:
        held = held[: int(episodes)]
    sampling = palette.config.sampling.with_overrides(sampler=sampler, steps=steps)
    metrics, _ = evaluate_palette(palette, held, k=k, sampling=sampling, seed=seed, progress=True)
    metrics["sampler"] = sampling.sampler
    metrics["steps"] = sampling.steps
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    lines = ["| metric | value |", "|---|---|"] + [
        f"| {key} | {value:.4g} |" if isinstance(value, float) else f"| {key} | {value} |" for key, value in metrics.items()]
    (out / "metrics.md").write_text(f"# Palette candidates: {checkpoint}\n\n" + "\n".join(lines) + "\n")
    save_palette_grid(out / "grid.png", palette, held[:: max(1, len(held) // 8)][:8], k=k, sampling=sampling, seed=seed)
    return out / "metrics.md"
