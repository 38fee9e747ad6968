"""Makes docs/heatmaps.png: per maze, a trajectory heatmap with its goal marker, one of its
k = 8 path masks, and the goal recovered from the marker.

The trajectory is a noisy scripted walk along the shortest cell path from the start towards
the maze's final goal, stopped at a random fraction of the way (PointMazeVectorEnv, the
pidcrl dynamics); the goal marker sits a few cells further along that path, as a curriculum
goal would.

    .venv/bin/python benchmarks/make_heatmap_figure.py [--out docs/heatmaps.png] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from pidcrl.envs.dynamics import wrap_angle
from pidcrl.envs.point_maze import PointMazeVectorEnv
from pidcrl.geometry import PixelGeometry
from pidcrl.image import MarkerStatus, draw_goal, draw_heatmap, make_masks, recover_markers
from pidcrl.mazes import MAZES, MazeSpec


def scripted_walk(spec: MazeSpec, *, rng: np.random.Generator, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[steps + 1, 2]`` of a noisy walk along the cell path, and a goal ahead of it."""
    waypoints = spec.cell_path()
    stop = int(rng.integers(1, max(2, len(waypoints) - 2)))
    env = PointMazeVectorEnv(spec, num_envs=1)
    obs, _ = env.reset(seed=int(rng.integers(1 << 31)))
    positions, target = [obs["achieved_goal"][0].copy()], 1
    for _ in range(steps):
        x, y, heading = obs["observation"][0, :3]
        wp = waypoints[min(target, stop)]
        if np.hypot(*(wp - (x, y))) < 1.0 and target < stop:
            target += 1
        wp = waypoints[min(target, stop)] + rng.normal(0, 0.8, 2)
        turn = np.clip(wrap_angle(np.arctan2(wp[1] - y, wp[0] - x) - heading) + rng.normal(0, 0.3), -1, 1)
        action = np.array([[rng.uniform(0.2, 1.0), turn]], dtype=np.float32)
        obs, *_ = env.step(action)
        positions.append(obs["achieved_goal"][0].copy())
    env.close()
    goal = waypoints[min(stop + 2, len(waypoints) - 1)] + rng.uniform(-1, 1, 2)
    return np.array(positions), goal


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/heatmaps.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gymnasium_robotics.envs.maze.maps import LARGE_MAZE

    from pidcrl.plotting import plot_maze

    rng = np.random.default_rng(args.seed)
    specs = [MAZES[n] for n in sorted(MAZES)] + [MazeSpec.from_maze_map(LARGE_MAZE, name="gym Large", horizon=300)]
    fig, axes = plt.subplots(3, len(specs), figsize=(3.4 * len(specs), 10))
    for col, spec in enumerate(specs):
        geometry = PixelGeometry.from_maze(spec)
        positions, goal = scripted_walk(spec, rng=rng, steps=spec.horizon)
        goal_t = torch.tensor(goal, dtype=torch.float32)
        img = draw_goal(draw_heatmap(torch.tensor(positions, dtype=torch.float32), geometry), goal_t, geometry)
        masks = make_masks(img, geometry, k=8, generator=torch.Generator().manual_seed(args.seed), box_prob=0.3)
        rec, valid, status = recover_markers(img, geometry, spec)
        err = float((rec - goal_t).norm())
        h, w = geometry.shape
        plot_maze(axes[0, col], spec, heatmap=img, geometry=geometry, title=f"{spec.name}  {h}x{w} px")
        plot_maze(axes[1, col], spec, heatmap=img, geometry=geometry, mask=masks[0, 0], title="mask 1 of k=8")
        plot_maze(
            axes[2, col],
            spec,
            heatmap=img,
            geometry=geometry,
            goals=rec,
            title=f"recovered: {MarkerStatus(int(status)).name}, err {err:.3f}",
        )
    fig.suptitle("Trajectory heatmaps (white = unvisited, dark red = frequent, black = goal marker)")
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
