"""Why a curriculum stands still: a run's goal selector replayed on its own last episodes.

:func:`diagnose_selection` rebuilds a PIDCRL run from its checkpoint (the agent's networks, AIM,
the Palette model, the selector), takes the last finished episodes from the run's replay buffer
and runs the proposal on each of them again: the heatmap, the ``k`` inpainted candidates, their
validity, the selector's scores and probabilities. Each candidate is placed along the maze
(:meth:`~pidcrl.mazes.MazeSpec.path_progress`: 0 in the start's cell, 1 in the final goal's)
beside the episode's frontier (the farthest point it reached), so the summary tells whether
Palette proposed nothing beyond the agent or the selector passed over what it proposed.

The run's own random streams are not touched (the checkpoint is only read), and the proposal
draws its masks and noise from a generator of its own, so the candidates are a fresh sample of
what the run's model and selector do, not the very ones the run drew.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from pidcrl.agent import make_aim, make_sac_agent
from pidcrl.checkpoint import CheckpointError
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.curricula import AgentNetworks, make_curriculum
from pidcrl.mazes import get_maze
from pidcrl.run_state import load_run_checkpoint
from pidcrl.train import make_run_envs
from pidcrl.transforms.goal_selection import ScoreSelection

__all__ = ["SelectionDiagnosis", "diagnose_selection", "last_episodes", "write_selection_diagnosis"]

CANDIDATE_COLUMNS = ["episode", "candidate", "valid", "goal_x", "goal_y", "progress", "score", "prob"]


@dataclass
class SelectionDiagnosis:
    """The proposals of a run's curriculum on its last episodes.

    Attributes:
        maze, selector, temperature, step: the run's maze, selector, softmax temperature and the
            checkpoint's step.
        frontier: ``[E]`` path progress of each episode's farthest point.
        episode_goal: ``[E]`` path progress of each episode's own curriculum goal.
        goals: ``[E, k, 2]`` the candidates (NaN where invalid).
        valid: ``[E, k]`` bool.
        progress: ``[E, k]`` path progress of the candidates (NaN where invalid or in a wall).
        scores: ``[E, k]`` the selector's scores (NaN for a selector without scores, and where invalid).
        probs: ``[E, k]`` the selection probabilities (for averaging: NaN).
        chosen_progress: ``[E]`` path progress of the goal the proposal chose.
        chosen_goal: ``[E, 2]`` that goal.
        positions: ``[E, T, 2]`` the episodes' achieved positions.
    """

    maze: str
    selector: str
    temperature: float
    step: int
    frontier: np.ndarray
    episode_goal: np.ndarray
    goals: np.ndarray
    valid: np.ndarray
    progress: np.ndarray
    scores: np.ndarray
    probs: np.ndarray
    chosen_progress: np.ndarray
    chosen_goal: np.ndarray
    positions: np.ndarray

    def summary(self) -> dict[str, float]:
        """Means over the episodes (figures of path progress are fractions of the way)."""
        valid = self.valid & np.isfinite(self.progress)
        ahead = valid & (self.progress > self.frontier[:, None])
        has_valid = valid.any(1)
        farthest = np.where(valid, self.progress, -np.inf).max(1)
        out = {
            "episodes": int(len(self.frontier)),
            "valid_fraction": float(self.valid.mean()) if self.valid.size else float("nan"),
            "frontier": _mean(self.frontier),
            "episode_goal": _mean(self.episode_goal),
            "candidates": _mean(self.progress[valid]),
            "farthest_candidate": _mean(farthest[has_valid]),
            "chosen": _mean(self.chosen_progress),
            "candidates_beyond_frontier": float(ahead.sum() / max(1, valid.sum())),
            "episodes_with_a_candidate_beyond": float(ahead.any(1)[has_valid].mean()) if has_valid.any() else float("nan"),
        }
        if np.isfinite(self.probs).any():
            probs = np.where(valid, np.nan_to_num(self.probs), 0.0)
            mass = probs.sum(1)
            keep = mass > 0
            out["probability_beyond_frontier"] = _mean((probs * ahead).sum(1)[keep] / mass[keep])
            out["largest_probability"] = _mean(probs.max(1)[keep])
            out["score_progress_rank_correlation"] = _rank_correlation(self.scores, self.progress, valid)
        return out


def _mean(x) -> float:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def _rank_correlation(scores: np.ndarray, progress: np.ndarray, valid: np.ndarray) -> float:
    """Mean over episodes (with 3 or more valid candidates of distinct progress) of Spearman's
    rank correlation between the scores and the path progress of the valid candidates."""
    from scipy.stats import spearmanr

    rhos = []
    for s, p, v in zip(scores, progress, valid, strict=True):
        v = v & np.isfinite(s)
        if v.sum() >= 3 and np.ptp(p[v]) > 0 and np.ptp(s[v]) > 0:
            rhos.append(spearmanr(s[v], p[v]).statistic)
    return _mean(rhos)


def last_episodes(data: TensorDictBase, *, cursor: int, capacity: int, horizon: int, count: int) -> TensorDictBase:
    """The ``count`` most recently written whole episodes ``[count, horizon]`` of a replay
    buffer's storage ``data`` (rows by position; ``cursor`` the next write's position)."""
    n = data.shape[0]
    if n < horizon:
        raise CheckpointError(f"the checkpoint's replay buffer holds {n} transitions, less than one episode "
                              f"({horizon}); let the run go further first")
    count = min(count, n // horizon)
    end = cursor if n >= capacity else n  # wrapped: the newest rows end just before the cursor
    index = torch.arange(end - count * horizon, end) % n
    return data[index].reshape(count, horizon)


def diagnose_selection(run_dir: str | Path, *, episodes: int = 50, seed: int = 0,
                       overrides: Sequence[str] = (), progress: bool = False) -> SelectionDiagnosis:
    """Replays a PIDCRL run's proposal on its last ``episodes`` episodes (see the module docstring).

    Args:
        run_dir: a PIDCRL run directory with a checkpoint.
        episodes: how many of the last finished episodes to propose from.
        seed: seed of the proposal's masks, sampling noise and softmax draw.
        overrides: ``pidcrl.KEY=VALUE`` changes to the run's curriculum settings, to ask what
            another selector or temperature would choose on the same episodes and networks
            (for example ``["pidcrl.selector=novelty"]``).
        progress: show a progress bar over the episodes.

    Raises:
        ConfigError: the run is not a PIDCRL run, its replay buffer holds cut episodes
            (``random_walk_buffer > 0``), or an override is not a ``pidcrl.`` key.
        CheckpointError: ``run_dir`` is not a run directory, or holds no readable checkpoint.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise CheckpointError(f"{run_dir} is not a run directory (no config.json); give the folder of one PIDCRL "
                              "seed, for example runs/PointUMaze/pidcrl-average/seed0")
    state = load_run_checkpoint(run_dir)
    cfg = TrainConfig.from_dict(state["config"])
    if cfg.curriculum != "pidcrl":
        raise ConfigError(f"{run_dir} is a {cfg.curriculum!r} run; the selection diagnosis replays PIDCRL's "
                          "proposals, so give it a PIDCRL run directory")
    if cfg.random_walk_buffer > 0:
        raise ConfigError(f"{run_dir} kept its random-walk transitions apart (random_walk_buffer="
                          f"{cfg.random_walk_buffer:g}), so its replay buffer holds cut episodes; the selection "
                          "diagnosis needs whole ones, from a run with random_walk_buffer=0")
    foreign = [o for o in overrides if not o.strip().startswith("pidcrl.")]
    if foreign:
        raise ConfigError(f"{', '.join(foreign)}: only the curriculum's settings (pidcrl.KEY=VALUE) can change "
                          "here; the networks are the checkpoint's")
    cfg = apply_overrides(cfg, overrides).validate()
    spec = get_maze(cfg.maze)
    env, _ = make_run_envs(cfg, spec)
    agent = make_sac_agent(env, spec, cfg.agent)
    aim_loss, _, _ = make_aim(spec, cfg.aim, cfg.agent)
    agent.loss.load_state_dict(state["sac_loss"])
    aim_loss.load_state_dict(state["aim_loss"])
    curriculum = make_curriculum("pidcrl", spec, seed=seed, **cfg.sections())
    networks = AgentNetworks(sac_loss=agent.loss, aim_loss=aim_loss)
    replay = state["replay"]
    if replay["data"] is None:
        raise CheckpointError(f"{run_dir}'s checkpoint holds no transitions yet; let the run go further first")
    eps = last_episodes(replay["data"], cursor=replay["cursor"], capacity=cfg.agent.buffer_size,
                        horizon=spec.horizon, count=episodes)
    rows = []
    with torch.no_grad():
        for i in tqdm(range(eps.shape[0]), disable=not progress, unit="episode", desc="proposals"):
            ep = eps[i:i + 1]
            td = curriculum.propose(ep, networks)
            selector = curriculum.selector
            goals = td["candidate_goals"][0].float()
            valid = td["candidate_valid"][0].bool()
            if isinstance(selector, ScoreSelection):
                scores = torch.where(valid, selector.scores(td, goals[None])[0].float(), torch.nan)
                probs = td[selector.probs_key][0].float()
            else:
                scores = probs = torch.full(valid.shape, torch.nan)
            rows.append((torch.where(valid[:, None], goals, torch.nan).numpy(), valid.numpy(), scores.numpy(),
                         probs.numpy(), td["curriculum_goal"][0].double().numpy()))
    goals, valid, scores, probs, chosen = (np.stack(c) for c in zip(*rows, strict=True))
    positions = eps["next", "achieved_goal"].double().numpy()  # [E, T, 2]
    episode_goals = eps["desired_goal"][:, 0].double().numpy()  # the curriculum goal each episode began with
    progress = np.where(valid, spec.path_progress(np.nan_to_num(goals).astype(np.float64)), np.nan)
    return SelectionDiagnosis(maze=spec.name, selector=cfg.pidcrl.selector, temperature=cfg.pidcrl.temperature,
                              step=int(state["step"]), frontier=np.nanmax(spec.path_progress(positions), axis=1),
                              episode_goal=spec.path_progress(episode_goals), goals=goals, valid=valid,
                              progress=progress, scores=scores, probs=probs,
                              chosen_progress=spec.path_progress(chosen), chosen_goal=chosen, positions=positions)


_LABELS = {
    "frontier": "the episode's frontier (its farthest point)",
    "episode_goal": "the episode's own curriculum goal",
    "candidates": "valid candidates",
    "farthest_candidate": "the farthest valid candidate",
    "chosen": "the goal the selector chose",
}


def write_selection_diagnosis(run_dir: str | Path, out: str | Path, *, episodes: int = 50, seed: int = 0,
                              overrides: Sequence[str] = (), panels: int = 4, progress: bool = False) -> Path:
    """:func:`diagnose_selection` written to ``out``: ``candidates.csv`` (one row per candidate),
    ``selection.md`` (the summary) and ``selection.png`` (``panels`` of the last episodes: the
    episode's path, the candidates sized by their probability, the chosen goal as a cross). Returns the
    Markdown file's path. ``overrides``, ``progress``: see :func:`diagnose_selection`."""
    d = diagnose_selection(run_dir, episodes=episodes, seed=seed, overrides=overrides, progress=progress)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "candidates.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CANDIDATE_COLUMNS)
        for e in range(d.valid.shape[0]):
            for j in range(d.valid.shape[1]):
                w.writerow([e, j, int(d.valid[e, j]), *(_fmt(v) for v in (*d.goals[e, j], d.progress[e, j],
                                                                            d.scores[e, j], d.probs[e, j]))])
    s = d.summary()
    temperature = f" (temperature {d.temperature:g})" if "largest_probability" in s else ""
    lines = [f"# Goal selection of `{run_dir}`", "",
             f"{d.maze}, selector `{d.selector}`{temperature}, the checkpoint at step {d.step:,}: "
             f"the proposal replayed on the run's last {s['episodes']} episodes "
             f"(`pidcrl selection {run_dir} --episodes {s['episodes']}{''.join(' --set ' + o for o in overrides)}`). "
             "Path progress: 0 % in the start's cell, 100 % in the final goal's.", "",
             "| mean path progress of | |", "|---|---|"]
    lines += [f"| {label} | {_pct(s[key])} |" for key, label in _LABELS.items()]
    lines += ["", "| | |", "|---|---|",
              f"| valid candidates | {_pct(s['valid_fraction'])} |",
              f"| valid candidates beyond the frontier | {_pct(s['candidates_beyond_frontier'])} |",
              f"| episodes with a valid candidate beyond the frontier | {_pct(s['episodes_with_a_candidate_beyond'])} |"]
    if "largest_probability" in s:
        lines += [f"| the selector's probability on candidates beyond the frontier | {_pct(s['probability_beyond_frontier'])} |",
                  f"| the largest probability of an episode (1 = an arg-max) | {s['largest_probability']:.2f} |",
                  f"| rank correlation of score and path progress (Spearman, mean over episodes) | "
                  f"{s['score_progress_rank_correlation']:+.2f} |"]
    (out / "selection.md").write_text("\n".join(lines) + "\n")
    _plot(d, out / "selection.png", panels=panels)
    return out / "selection.md"


def _fmt(v: float) -> str:
    return "" if not np.isfinite(v) else f"{v:.4g}"


def _pct(v: float) -> str:
    return "-" if not np.isfinite(v) else f"{100 * v:.0f} %"


def _plot(d: SelectionDiagnosis, path: Path, *, panels: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pidcrl.plotting import plot_maze, save_figure

    spec = get_maze(d.maze)
    n = min(panels, len(d.frontier))
    xmin, xmax, ymin, ymax = spec.extent
    fig, axes = plt.subplots(1, n, figsize=(2.8 * n, 2.8 * (ymax - ymin) / (xmax - xmin) + 0.7), dpi=120, squeeze=False)
    for ax, e in zip(axes[0], range(len(d.frontier) - n, len(d.frontier)), strict=True):
        v = d.valid[e]
        p = np.nan_to_num(d.probs[e], nan=1.0 / max(1, v.sum()))
        plot_maze(ax, spec, goals=d.goals[e][v], goal_kwargs={"c": "tab:blue", "marker": "o",
                                                              "s": 10 + 150 * p[v], "linewidths": 0, "alpha": 0.8})
        ax.plot(*d.positions[e].T, c="0.5", lw=0.8, zorder=3)
        ax.scatter(*spec.goal, marker="*", s=120, c="tab:red", zorder=4)
        ax.scatter(*d.chosen_goal[e], marker="x", s=50, c="k", linewidths=1.5, zorder=5)
        ax.set_title(f"episode -{len(d.frontier) - e}: frontier {_pct(d.frontier[e])},\nchosen {_pct(d.chosen_progress[e])}",
                     fontsize=7)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"{d.maze}, selector {d.selector}, step {d.step:,}: candidates sized by their probability", fontsize=8)
    return save_figure(fig, path)
