"""Where one PIDCRL inpainting call goes (k candidates of one episode), and what a faster UNet layout buys.

    python benchmarks/palette_latency.py [--maze PointUMaze] [--k 8] [--repeats 30] [--threads 1] [--model NAME=PATH ...]
                                         [--batch 2 4 ...]

On held-out episodes of the maze's shipped teacher recording, with the maze's shipped Palette
model and its own sampler settings, one torch thread by default (the overlapped loop gives the
curriculum one core). Median wall time of each part of ``Palette.propose`` as the curriculum calls
it: the heatmap, the masks, the sampler (the UNet's steps), marker recovery, and the average
selector over the candidates; then the whole call with the UNet in ``channels_last`` memory
format, in fp32 where the default samples under native bf16 autocast, and, where it compiles,
under ``torch.compile`` (inference only), each checked to give the
same candidates' validity and nearly the same goals as the default (the candidate-quality check).
With ``--model``, other models of the maze (UNet variants) are timed beside the shipped one. With
``--batch B ...``, one call on B episodes (what the curriculum makes when ``num_envs = B``: one
UNet batch of B x k images) is timed against B calls of one episode each, in alternating rounds.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from pidcrl.curricula.pidcrl import shipped_checkpoint
from pidcrl.hardware import describe
from pidcrl.image import recover_markers
from pidcrl.mazes import get_maze
from pidcrl.palette import load_palette
from pidcrl.palette.evaluate import held_out_episodes
from pidcrl.palette.model import use_bf16
from pidcrl.transforms import AverageSelection

ROOT = Path(__file__).parents[1]


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000 * sorted(times)[len(times) // 2]


def alternating_rounds(fns: dict, repeats: int) -> tuple[dict[str, float], dict[str, list[float]]]:
    """Each of ``fns`` timed in three alternating rounds (so that a change in the machine's load
    falls on all of them alike): the median of its rounds, and the rounds, in ms."""
    rounds = {name: [] for name in fns}
    for _ in range(3):
        for name, fn in fns.items():
            rounds[name].append(median_ms(fn, max(repeats // 3, 5)))
    return {name: sorted(r)[1] for name, r in rounds.items()}, rounds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maze", default="PointUMaze")
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile variant")
    p.add_argument("--model", action="append", default=[], metavar="NAME=PATH",
                   help="another palette.pt of the maze (a UNet variant) to time beside the shipped one, "
                        "in alternating rounds (repeatable); its candidate quality is `pidcrl palette eval`'s")
    p.add_argument("--batch", type=int, nargs="+", default=[], metavar="B",
                   help="time one call on B episodes against B one-episode calls (one or more sizes)")
    args = p.parse_args()
    print(describe())  # every figure below is of this CPU
    torch.set_num_threads(args.threads)

    spec = get_maze(args.maze)
    palette = load_palette(shipped_checkpoint(spec), spec)
    held = held_out_episodes(palette, ROOT / "data" / "teacher" / f"{spec.name}-outpace-seed0")
    for b in args.batch:  # before any timing, so that a bad size fails at once
        if not 1 <= b <= held["positions"].shape[0]:
            raise SystemExit(f"--batch {b}: wants 1 to {held['positions'].shape[0]} (the held-out episodes)")
    positions = held["positions"][:1]
    heat = palette.heatmaps(positions)
    s = palette.config.sampling
    g = palette.geometry
    print(f"# {spec.name}, {g.height}x{g.width} px, k = {args.k}, sampler {s.sampler} {s.steps} steps, bf16 {use_bf16(s.bf16, palette.device)} (asked: {s.bf16}), "
          f"{sum(q.numel() for q in palette.network.parameters()):,} UNet parameters, {args.threads} thread(s)")

    gen = torch.Generator().manual_seed(0)
    masks = palette.masks(heat, k=args.k, generator=gen)
    images = palette.inpaint(heat, masks, generator=gen)

    def recover():  # as Palette.propose recovers the markers
        return recover_markers(images, palette.geometry, palette.spec, marker_size=palette.config.marker_size,
                               min_blob_pixels=palette.min_marker_pixels)

    goals, valid, _ = recover()
    average = AverageSelection(seed=0)  # the transform the curriculum runs, on that call's candidates
    selection_td = TensorDict({"candidate_goals": goals, "candidate_valid": valid,
                               "desired_goal": torch.tensor([spec.goal], dtype=torch.float32)}, batch_size=[1])
    parts = {
        "heatmap": lambda: palette.heatmaps(positions),
        "masks": lambda: palette.masks(heat, k=args.k, generator=gen),
        "sampler (UNet steps)": lambda: palette.inpaint(heat, masks, generator=gen),
        "marker recovery": recover,
        "average selection": lambda: average(selection_td.clone()),
        "whole propose()": lambda: palette.propose(heat, k=args.k, generator=gen),
    }
    base = {}
    print("\n| part of one call | median (ms) |\n|---|---|")
    for name, fn in parts.items():
        base[name] = median_ms(fn, args.repeats)
        print(f"| {name} | {base[name]:.1f} |", flush=True)

    def candidates(pal):
        out = pal.propose(heat, k=args.k, generator=torch.Generator().manual_seed(1))
        return out["goals"], out["valid"]

    ref_goals, ref_valid = candidates(palette)
    variants = {"channels_last": lambda pal: setattr(pal, "network", pal.network.to(memory_format=torch.channels_last))}
    if use_bf16(s.bf16, palette.device):  # what the native bf16 autocast buys against the fp32 sampler
        variants["fp32 (sampling.bf16=false)"] = lambda pal: setattr(
            pal, "config", dataclasses.replace(pal.config, sampling=dataclasses.replace(s, bf16=False)))
    if not args.no_compile:
        variants["torch.compile (inference)"] = lambda pal: setattr(pal, "network", torch.compile(pal.network, dynamic=False))
    print("\n| UNet variant | whole propose() (ms) | vs default | same validity | max goal difference (world units) |")
    print("|---|---|---|---|---|")
    print(f"| default | {base['whole propose()']:.1f} | 1.00x | - | - |")
    for name, make in variants.items():
        pal = copy.copy(palette)
        pal.network = copy.deepcopy(palette.network)
        try:
            make(pal)
            t0 = time.perf_counter()
            goals_v, valid_v = candidates(pal)  # the first call compiles
            first = time.perf_counter() - t0
            ms = median_ms(lambda: pal.propose(heat, k=args.k, generator=gen), args.repeats)
        except Exception as exc:  # a missing compiler, an unsupported op: say so and go on
            print(f"| {name} | failed: {type(exc).__name__}: {str(exc).splitlines()[0][:80]} | | | |")
            continue
        both = ref_valid & valid_v
        diff = (goals_v - ref_goals)[both].abs().max().item() if both.any() else float("nan")
        print(f"| {name} | {ms:.1f} (first call {first:.1f} s) | {base['whole propose()'] / ms:.2f}x | "
              f"{'yes' if torch.equal(valid_v, ref_valid) else 'no'} | {diff:.3g} |", flush=True)

    if args.model:
        time_models(palette, heat, spec, args)
    if args.batch:
        time_batching(palette, held["positions"], args)


def time_models(palette, heat, spec, args) -> None:
    """The whole call of each ``--model`` beside the shipped model's (:func:`alternating_rounds`)."""
    models = {"shipped": palette}
    for item in args.model:
        name, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"--model wants NAME=PATH, got {item!r}")
        models[name] = load_palette(path, spec)
        if models[name].geometry.shape != palette.geometry.shape:
            raise SystemExit(f"{path} draws {models[name].geometry.shape} images, the shipped model "
                             f"{palette.geometry.shape}: time models of one maze and resolution")

    def call(pal):
        gen = torch.Generator().manual_seed(0)
        return lambda: pal.propose(heat, k=args.k, generator=gen)

    ms, rounds = alternating_rounds({name: call(pal) for name, pal in models.items()}, args.repeats)
    print("\n| model | UNet | parameters | whole propose() (ms; rounds) | vs shipped |\n|---|---|---|---|---|")
    for name, pal in models.items():
        u = pal.config.unet
        print(f"| {name} | {u.base_channels} x {'-'.join(map(str, u.channel_mult))}, groups {u.groups} | "
              f"{sum(q.numel() for q in pal.network.parameters()):,} | {ms[name]:.1f} "
              f"({', '.join(f'{x:.1f}' for x in rounds[name])}) | {ms['shipped'] / ms[name]:.2f}x |", flush=True)


def time_batching(palette, positions, args) -> None:
    """One ``propose`` on B held-out episodes against B one-episode calls on the same episodes
    (:func:`alternating_rounds`), per episode."""
    print("\n| episodes a call (B) | B calls of 1 (ms per episode; rounds) | 1 call of B (ms per episode; rounds) | batched vs separate |")
    print("|---|---|---|---|")
    for b in args.batch:
        heats = palette.heatmaps(positions[:b])
        gen = torch.Generator().manual_seed(0)

        def separate():
            for i in range(b):
                palette.propose(heats[i:i + 1], k=args.k, generator=gen)

        def together():
            palette.propose(heats, k=args.k, generator=gen)

        ms, rounds = alternating_rounds({"separate": separate, "together": together}, args.repeats)
        per = {name: [x / b for x in r] for name, r in rounds.items()}
        sep, tog = ms["separate"] / b, ms["together"] / b
        print(f"| {b} | {sep:.1f} ({', '.join(f'{x:.1f}' for x in per['separate'])}) | "
              f"{tog:.1f} ({', '.join(f'{x:.1f}' for x in per['together'])}) | {sep / tog:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
