"""Heatmap and mask throughput on one torch thread, against a naive per-step Python baseline.

Measures, at the default resolution (64) on PointUMaze:

* heatmaps/s: :func:`pidcrl.image.draw_heatmap` on a batch of 64 episodes of 200 steps;
* masks/s: :func:`pidcrl.image.make_masks` with k = 8 masks per heatmap (64 heatmaps), the path
  mask (``mask=path``) and the reference implementation's mask with brush strokes (the default
  of new Palette models), at 64 and at 32 pixels (the shipped models' size);
* markers/s: :func:`pidcrl.image.recover_markers` on the 8 x 64 masked-and-marked images;
* the baseline: the reference's style, a Python loop over steps that stamps the footprint
  pixel by pixel into a numpy image (timed on fewer episodes), and its ratio to the batched code.

    .venv/bin/python benchmarks/heatmaps.py [--episodes 64] [--steps 200] [--repeats 5]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from pidcrl.geometry import PixelGeometry
from pidcrl.hardware import describe
from pidcrl.image import draw_goal, draw_heatmap, make_masks, recover_markers
from pidcrl.mazes import MAZES
from pidcrl.palette.model import MaskConfig


def naive_heatmap(positions: np.ndarray, geometry: PixelGeometry, footprint: float = 1.0) -> np.ndarray:
    """One episode ``[T, 2]`` -> ``[3, H, W]``, the way the reference did it: Python loops."""
    H, W = geometry.shape
    counts = np.zeros((H, W))
    r = footprint / 2 / geometry.pixel_size
    R = int(math.floor(r + 1e-9))
    for x, y in positions:
        row = int((geometry.y_max - y) / geometry.pixel_size)
        col = int((x - geometry.x_min) / geometry.pixel_size)
        for di in range(-R, R + 1):
            for dj in range(-R, R + 1):
                if di * di + dj * dj <= r * r + 1e-9 and 0 <= row + di < H and 0 <= col + dj < W:
                    counts[row + di, col + dj] += 1
    v = counts / max(counts.max(), 1e-12)
    return np.stack([np.ones_like(v), 1 - 2 * v, 1 - 2 * v])


def best_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--baseline-episodes", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    spec = MAZES["PointUMaze"]
    geometry = PixelGeometry.from_maze(spec)
    gen = torch.Generator().manual_seed(0)
    lo, hi = torch.tensor(spec.goal_low), torch.tensor(spec.goal_high)
    steps = torch.randn(args.episodes, args.steps, 2, generator=gen) * 0.5
    positions = (torch.tensor(spec.start) + steps.cumsum(1)).clamp(lo + 1e-3, hi - 1e-3)

    t_heat = best_time(lambda: draw_heatmap(positions, geometry), args.repeats)
    heat = draw_heatmap(positions, geometry)
    path_kw, ref_kw = MaskConfig.preset("path").kwargs(), MaskConfig.preset("reference").kwargs()
    t_mask = best_time(lambda: make_masks(heat, geometry, k=args.k, generator=gen, **path_kw), args.repeats)
    t_ref = best_time(lambda: make_masks(heat, geometry, k=args.k, generator=gen, **ref_kw), args.repeats)
    g32 = PixelGeometry.from_maze(spec, resolution=32)
    heat32 = draw_heatmap(positions, g32)
    t_ref32 = best_time(lambda: make_masks(heat32, g32, k=args.k, generator=gen, **ref_kw), args.repeats)
    marked = draw_goal(heat[:, None].expand(-1, args.k, -1, -1, -1), positions[:, -1:].expand(-1, args.k, -1), geometry)
    t_rec = best_time(lambda: recover_markers(marked, geometry, spec), args.repeats)
    nb = args.baseline_episodes
    pos_np = positions[:nb].numpy()
    t_naive = best_time(lambda: [naive_heatmap(p, geometry) for p in pos_np], max(1, args.repeats // 2))
    # the baseline computes the same image
    np.testing.assert_allclose(naive_heatmap(pos_np[0], geometry), heat[0].numpy(), atol=1e-5)

    res = {
        "heatmaps_per_s": args.episodes / t_heat,
        "masks_per_s": args.episodes * args.k / t_mask,
        "reference_masks_per_s": args.episodes * args.k / t_ref,
        "reference_masks_32_per_s": args.episodes * args.k / t_ref32,
        "markers_per_s": args.episodes * args.k / t_rec,
        "naive_heatmaps_per_s": nb / t_naive,
    }
    res["speedup_vs_naive"] = res["heatmaps_per_s"] / res["naive_heatmaps_per_s"]
    h, w = geometry.shape
    print(describe())
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, {spec.name} {h}x{w}, "
          f"{args.episodes} episodes x {args.steps} steps, k={args.k}")
    print(f"heatmaps/s (batched)      {res['heatmaps_per_s']:10.0f}   target >= 500")
    print(f"masks/s (k={args.k}, path)      {res['masks_per_s']:10.0f}   target >= 2000")
    print(f"masks/s (k={args.k}, reference) {res['reference_masks_per_s']:10.0f}   target >= 2000 "
          f"({res['reference_masks_per_s'] / res['masks_per_s']:.2f}x the path mask)")
    print(f"masks/s (k={args.k}, reference, 32 px) {res['reference_masks_32_per_s']:7.0f}")
    print(f"marker recoveries/s       {res['markers_per_s']:10.0f}")
    print(f"heatmaps/s (naive loop)   {res['naive_heatmaps_per_s']:10.1f}   ({nb} episodes)")
    print(f"speed-up vs naive         {res['speedup_vs_naive']:10.0f}x")
    return res


if __name__ == "__main__":
    main()
