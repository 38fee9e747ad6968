"""Palette training: seconds per optimiser step with fused AdamW against the single-tensor one.

    python benchmarks/palette_train.py [--steps 150] [--rounds 2] [--threads 1]

``pidcrl.palette.train.train_palette`` builds ``torch.optim.AdamW(fused=True)``; the baseline is
the same call with ``fused`` taken away, which is the optimiser torch picks for CPU tensors by
default (a Python loop over the parameters, several small ops each). Everything else about the
runs is the same: the loop, the batches, the masks, the EMA. Two configurations, each trained for
``--steps`` steps on a synthetic recording (straight runs along the U maze's bottom corridor):

* ``shipped``: the recipes' PointUMaze model (32 pixels, the default UNet, batch 32), in fp32 and,
  where bf16 is native, under bf16 autocast as the shipped models were trained;
* ``test``: the Palette overfitting test's model (16 pixels, a tiny UNet, batch 4, fp32).

The figure is the median of the per-step times between the training log's rows (one every 50
steps; the first 50 steps, warm-up included, are left out); the arms alternate, ``--rounds``
times each, in one process.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import torch

from pidcrl.dataset import TrajectoryRecorder
from pidcrl.hardware import cpu_has_bf16, describe
from pidcrl.mazes import MAZES
from pidcrl.overrides import apply_overrides
from pidcrl.palette import PaletteConfig
from pidcrl.palette.train import train_palette

U = MAZES["PointUMaze"]
_ADAMW = torch.optim.AdamW


def recording(path: Path, *, n: int = 64, horizon: int = 50) -> Path:
    g = torch.Generator().manual_seed(0)
    ends = torch.rand(n, generator=g) * 7 + 1.0
    frac = torch.linspace(0, 1, horizon + 1)
    with TrajectoryRecorder(path, maze=U.name, seed=0, horizon=horizon) as rec:
        pos = torch.stack([frac[None] * ends[:, None], torch.zeros(n, horizon + 1)], -1)
        nxt = torch.stack([ends, torch.zeros(n)], -1)
        rec.append(positions=pos, goals=nxt, next_goals=nxt, step=n * horizon)
    return path


def configs(steps: int, threads: int) -> dict[str, PaletteConfig]:
    common = [f"steps={steps}", f"num_threads={threads}", "holdout_fraction=0.0", f"checkpoint_every={steps}"]
    out = {"shipped fp32": apply_overrides(PaletteConfig(resolution=32), [*common, "bf16=false"])}
    if cpu_has_bf16():
        out["shipped bf16"] = apply_overrides(PaletteConfig(resolution=32), [*common, "bf16=true"])
    out["test fp32"] = apply_overrides(PaletteConfig(resolution=16), [
        *common, "bf16=false", "batch_size=4", "unet.base_channels=16", "unet.channel_mult=1,2", "unet.groups=4",
        "unet.attention_heads=2", "schedule.num_timesteps=100", "mask=path"])
    return out


def seconds_per_step(cfg: PaletteConfig, data: Path, out: Path, *, fused: bool) -> float:
    torch.optim.AdamW = _ADAMW if fused else (lambda *a, fused=None, **kw: _ADAMW(*a, **kw))
    try:
        train_palette(cfg, data, out, progress=False, overwrite=True)
    finally:
        torch.optim.AdamW = _ADAMW
    rows = [r.split(",") for r in (out / "train_log.csv").read_text().splitlines()[1:]]
    steps, wall = [int(r[0]) for r in rows], [float(r[3]) for r in rows]
    per = [(w1 - w0) / (s1 - s0) for s0, s1, w0, w1 in zip(steps, steps[1:], wall, wall[1:])]
    return statistics.median(per)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=150, help="steps a run (at least 150: two timed 50-step rows)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    if args.steps < 150:
        p.error("--steps must be at least 150 (the log has a row every 50 steps; the first 50 are warm-up)")
    print(describe())
    with tempfile.TemporaryDirectory() as tmp:
        data = recording(Path(tmp) / "data")
        for name, cfg in configs(args.steps, args.threads).items():
            times = {True: [], False: []}
            for _ in range(args.rounds):
                for fused in (False, True):
                    times[fused].append(seconds_per_step(cfg, data, Path(tmp) / "run", fused=fused))
            plain, fused = statistics.median(times[False]), statistics.median(times[True])
            print(f"{name:13s} single-tensor AdamW {1000 * plain:7.1f} ms/step   fused AdamW {1000 * fused:7.1f} ms/step"
                  f"   {plain / fused:4.2f}x   (rounds: {', '.join(f'{1000 * t:.0f}' for t in times[False])} / "
                  f"{', '.join(f'{1000 * t:.0f}' for t in times[True])} ms)", flush=True)


if __name__ == "__main__":
    main()
