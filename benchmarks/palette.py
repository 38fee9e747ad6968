"""Palette sampling: latency of k candidates per call and their quality, DDPM-1000 vs few-step DDIM.

All samplers are measured in the same run, on the same held-out recorded episodes (the
1000-step DDPM on the first ``--ddpm-episodes`` of them, the others on those and on all of them).
Latency is the median wall time of one ``Palette.propose`` call (masks, k images in one batch,
marker recovery), as the curriculum makes it once per episode.

    python benchmarks/palette.py --checkpoint pidcrl/data/palette/PointUMaze.pt \\
        --data data/teacher/PointUMaze-outpace-seed0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from pidcrl.palette import load_palette
from pidcrl.palette.evaluate import evaluate_palette, held_out_episodes
from pidcrl.hardware import describe

COLUMNS = ["valid_fraction", "distance_mean", "distance_min", "diversity", "status_no_marker",
           "status_several_markers"]


def latency_ms(palette, heat, *, k, sampling, repeats, threads) -> float:
    torch.set_num_threads(threads)
    gen = torch.Generator().manual_seed(0)
    palette.propose(heat[:1], k=k, generator=gen, sampling=sampling)  # warm-up
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        palette.propose(heat[i % len(heat)][None], k=k, generator=gen, sampling=sampling)
        times.append(time.perf_counter() - t0)
    return 1000 * sorted(times)[len(times) // 2]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--steps", default="2,4,8,16", help="DDIM step counts to compare")
    p.add_argument("--ddpm-episodes", type=int, default=8, help="held-out episodes for the slow 1000-step DDPM")
    p.add_argument("--repeats", type=int, default=20, help="calls per latency figure")
    p.add_argument("--json", help="also write the figures to this file")
    args = p.parse_args()
    print(describe())  # every figure below is of this CPU

    palette = load_palette(args.checkpoint)
    held = held_out_episodes(palette, args.data)
    sub = held[: args.ddpm_episodes]
    heat = palette.heatmaps(held["positions"])
    base = palette.config.sampling
    configs = [("ddpm", dataclasses.replace(base, sampler="ddpm", steps=palette.schedule.num_timesteps, bf16=False))]
    for s in (int(v) for v in args.steps.split(",")):
        for bf16 in (False, True):
            configs.append((f"ddim-{s}{' bf16' if bf16 else ''}", dataclasses.replace(base, sampler="ddim", steps=s, bf16=bf16)))
    g = palette.geometry
    print(f"# Palette sampling, {palette.spec.name}, {g.height}x{g.width}, k = {args.k}, "
          f"{sum(p.numel() for p in palette.network.parameters()):,} parameters; {len(held)} held-out episodes")
    results = []
    for name, sampling in configs:
        row = {"sampler": name}
        reps = 1 if sampling.sampler == "ddpm" else args.repeats
        for threads in (1, 2):
            row[f"latency_ms_{threads}t"] = latency_ms(palette, heat, k=args.k, sampling=sampling, repeats=reps, threads=threads)
        torch.set_num_threads(1)
        m_sub, _ = evaluate_palette(palette, sub, k=args.k, sampling=sampling, seed=0)
        row.update({f"sub_{c}": m_sub[c] for c in COLUMNS})
        if sampling.sampler != "ddpm":
            m_all, _ = evaluate_palette(palette, held, k=args.k, sampling=sampling, seed=0)
            row.update({f"all_{c}": m_all[c] for c in COLUMNS})
        results.append(row)
        print(json.dumps(row), flush=True)
    ddpm = results[0]
    print(f"\n| sampler | latency 1 thread (ms) | 2 threads (ms) | speed-up vs DDPM-1000 | valid ({len(sub)} ep.) | "
          f"dist. mean | dist. min | diversity | valid (all {len(held)}) | dist. mean (all) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        best = min(r["latency_ms_1t"], r["latency_ms_2t"])
        speed = min(ddpm["latency_ms_1t"], ddpm["latency_ms_2t"]) / best
        print(f"| {r['sampler']} | {r['latency_ms_1t']:.0f} | {r['latency_ms_2t']:.0f} | {speed:.0f}x | "
              f"{r['sub_valid_fraction']:.2f} | {r['sub_distance_mean']:.2f} | {r['sub_distance_min']:.2f} | "
              f"{r['sub_diversity']:.2f} | {r.get('all_valid_fraction', float('nan')):.2f} | "
              f"{r.get('all_distance_mean', float('nan')):.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
