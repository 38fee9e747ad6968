"""The ``pidcrl`` command line (recipe files use :func:`pidcrl.recipe.run_recipe`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from pidcrl.checkpoint import CheckpointError
from pidcrl.config import ConfigError, TrainConfig, apply_overrides

__all__ = ["default_run_dir", "labelled", "main", "make_parser"]


def default_run_dir(cfg: TrainConfig) -> Path:
    """``runs/<maze>/<curriculum>/seed<seed>``."""
    return Path("runs") / cfg.maze / cfg.curriculum / f"seed{cfg.seed}"


def _add_train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, help="environment steps (total_steps)")
    p.add_argument("--seed", type=int, nargs="+", help="one or more seeds, run one after the other")
    p.add_argument("--out", type=Path, help="run directory (default runs/<maze>/<curriculum>/seed<seed>); "
                   "with several seeds, seed<k> folders are made inside it")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set agent.batch_size=128 (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="replace a run already in the output directory")
    p.add_argument("--resume", nargs="?", const=True, default=None, metavar="RUN_DIR",
                   help="continue an interrupted run from its last checkpoint: the one in RUN_DIR (its "
                   "config.json is used; only --steps may change it), or in --out when no RUN_DIR is given")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _run(base: TrainConfig, args: argparse.Namespace) -> list[Path]:
    from pidcrl.train import train

    overrides = list(args.overrides)
    if args.steps is not None:
        overrides.append(f"total_steps={args.steps}")
    if isinstance(args.resume, (str, Path)):  # --resume RUN_DIR: that run's own config
        run_dir = Path(args.resume)
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"{run_dir} holds no run to resume (no config.json); check the path")
        cfg = apply_overrides(TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text())), overrides)
        out = train(cfg.validate(), run_dir, resume=True, progress=not args.no_progress)
        print(f"wrote {out}")
        return [out]
    seeds = args.seed or [base.seed]
    outputs = []
    # every seed's config is checked before the first run starts
    cfgs = [apply_overrides(TrainConfig.from_dict(base.to_dict()), overrides + [f"seed={seed}"]).validate()
            for seed in seeds]
    for seed, cfg in zip(seeds, cfgs, strict=True):
        if args.out is None:
            run_dir = default_run_dir(cfg)
        else:
            run_dir = args.out / f"seed{seed}" if len(seeds) > 1 else args.out
        outputs.append(train(cfg, run_dir, overwrite=args.overwrite, resume=bool(args.resume),
                             progress=not args.no_progress))
        print(f"wrote {outputs[-1]}")
    return outputs


def _palette(args: argparse.Namespace) -> int:
    if args.palette_command == "train":
        from pidcrl.palette import PaletteConfig
        from pidcrl.palette.train import train_palette

        overrides = list(args.overrides) + ([f"steps={args.steps}"] if args.steps is not None else [])
        cfg = apply_overrides(PaletteConfig(), overrides).validate()
        path = train_palette(cfg, args.data, args.out, resume=args.resume, overwrite=args.overwrite,
                             progress=not args.no_progress)
        print(f"wrote {path}")
        return 0
    from pidcrl.palette.evaluate import write_palette_eval

    if args.threads is not None:
        if args.threads < 1:
            raise ConfigError(f"--threads must be at least 1, got {args.threads}")
        import torch

        torch.set_num_threads(args.threads)
    path = write_palette_eval(args.checkpoint, args.data, args.out, k=args.k, sampler=args.sampler, steps=args.steps,
                              episodes=args.episodes, seed=args.seed)
    print(f"wrote {path}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from pidcrl.sweep import LocalPool, RayPool, load_grid, make_sweep_jobs, run_sweep

    grid = load_grid(args.grid) if args.grid else {"mazes": [], "methods": {}, "seeds": [], "overrides": []}
    grid["mazes"] += args.maze
    grid["methods"].update({name: [f"curriculum={name}"] for name in args.method})
    grid["seeds"] += args.seed
    grid["overrides"] += ["num_threads=1"] if not any(o.startswith("num_threads=") for o in grid["overrides"] +
                                                      args.overrides) else []
    grid["overrides"] += args.overrides + ([f"total_steps={args.steps}"] if args.steps is not None else [])
    jobs = make_sweep_jobs(out=args.out, **grid)
    if args.ray is not None:
        executor = RayPool(address=args.ray or None, cpus_per_job=args.cpus_per_job, gpus_per_job=args.gpus_per_job,
                           retries=args.retries)
    else:
        executor = LocalPool(workers=args.workers, retries=args.retries)
    result = run_sweep(jobs, executor=executor, report=not args.no_report, progress=not args.no_progress)
    print(f"sweep: {len(result.ran)} ran, {len(result.skipped)} already finished, {len(result.failed)} failed"
          + (f", {sum(result.retried.values())} restarts after a worker died" if result.retried else ""))
    for name, why in result.failed.items():
        print(f"  failed {name}: {why} (its log: {args.out / name}.log)", file=sys.stderr)
    for path in result.reports:
        print(f"wrote {path}")
    return 1 if result.failed else 0


def labelled(items: Sequence[str]) -> dict[str, str]:
    """Splits ``pidcrl report``'s ``LABEL=DIR`` (or ``LABEL=GLOB``) arguments at their last ``=``.

    Args:
        items: The arguments; one without ``=`` is labelled with its folder's name.

    Returns:
        The directories (comma-separated ones kept as given) or globs by label, in the given order.
    """
    out = {}
    for item in items:
        label, _, directory = item.rpartition("=") if "=" in item else (Path(item).name, "", item)
        out[label] = directory
    return out


def make_parser() -> argparse.ArgumentParser:
    """The ``pidcrl`` command line: one sub-command per phase (``train``, ``report``, ``results``, ...).

    Returns:
        The parser :func:`main` uses; tests parse the commands the documents quote with it.
    """
    parser = argparse.ArgumentParser(prog="pidcrl", description="Palette inpainting diffusion curriculum RL")
    sub = parser.add_subparsers(dest="command", required=True)

    p_train = sub.add_parser("train", help="train SAC + HER + AIM on a maze")
    p_train.add_argument("--maze", default="PointUMaze", help="registered maze name (see `pidcrl mazes`)")
    _add_train_args(p_train)

    sub.add_parser("mazes", help="list the registered mazes")

    p_render = sub.add_parser("render", help="save a top-down MuJoCo picture of a maze")
    p_render.add_argument("maze")
    p_render.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p_render.add_argument("--width", type=int, default=256)

    p_report = sub.add_parser("report", help="curves and steps-to-success table from run directories")
    p_report.add_argument("runs", nargs="+", metavar="LABEL=DIR",
                          help="a label and a run directory, or a folder of seed run directories, or "
                          "several of them separated by commas (pooled under one label)")
    p_report.add_argument("--out", type=Path, required=True, help="folder for report.md and its figures "
                          "(success.png, final_distance.png, solved.png, goals_*.png)")
    p_report.add_argument("--title", default="")
    p_report.add_argument("--reference", action="append", default=[], metavar="LABEL=GLOB",
                          help="evaluation CSVs to draw dashed beside the runs, e.g. the reference implementation's: "
                          "'PIDCRL (reference)=docs/results/reference/nmaze__mean__*.csv' (repeatable)")
    p_report.add_argument("--compare", nargs=2, action="append", default=[], metavar=("LABEL_A", "LABEL_B"),
                          help="rank-test two labels' steps to success 1.0 (Mann-Whitney U and log-rank; repeatable)")
    p_report.add_argument("--goal-window", type=int, default=None, metavar="STEPS",
                          help="width of the curriculum-goal table's step windows (default: the narrowest of "
                          "1k, 2k, 5k, 10k, ... that covers the longest run in at most 8 windows)")

    p_status = sub.add_parser("status", help="where the run directories under some folders stand: steps, "
                              "checkpoint, finished or not, first success",
                              description="One row per run directory (a folder with config.json and eval.csv) "
                              "at or under each DIR, then the command that continues each resumable run.")
    p_status.add_argument("dirs", nargs="*", type=Path, default=[Path("runs")], metavar="DIR",
                          help="run directories or folders of them (default: runs)")

    p_keep = sub.add_parser("keep", help="copy a run directory to keep it as of its last checkpoint (with the "
                            "checkpoint while it is unfinished, so that --resume continues the copy elsewhere)",
                            description="Copies RUN_DIR to DEST without its lock and older checkpoint. An unfinished "
                            "run (it may be training) is copied as of its newest checkpoint: that checkpoint, the CSV "
                            "rows and recorded dataset up to its step; a finished run as it ended, without its "
                            "checkpoint unless --checkpoint. An earlier copy of the same run at DEST is replaced; "
                            "with --rows-only its checkpoint stays.")
    p_keep.add_argument("run", type=Path, metavar="RUN_DIR")
    p_keep.add_argument("dest", type=Path, metavar="DEST")
    p_keep.add_argument("--checkpoint", action=argparse.BooleanOptionalAction, default=None,
                        help="keep checkpoint.pt (default: only for an unfinished run)")
    p_keep.add_argument("--rows-only", action="store_true",
                        help="copy an unfinished run's rows and keep the checkpoint of the earlier copy at DEST, "
                        "which --resume then continues from (a repository's history grows by the checkpoint "
                        "only when it is kept with it)")
    p_keep.add_argument("--overwrite", action="store_true", help="replace DEST even if it holds another run")

    p_results = sub.add_parser("results", help="regenerate every report of a results manifest and the tables "
                               "between the results markers of its document",
                               description="For each comparison of the manifest, `pidcrl report` into its folder; "
                               "then the text between <!-- results:ID --> and <!-- /results:ID --> in the document "
                               "becomes that comparison's tables (table1: the combined Table I).")
    p_results.add_argument("manifest", nargs="?", type=Path, default=Path("docs/results/manifest.toml"),
                           help="TOML manifest (default %(default)s; see pidcrl.results)")
    p_results.add_argument("--markdown", type=Path, help="document to update instead of the manifest's markdown")

    p_sweep = sub.add_parser("sweep", help="a grid of maze x method x seed runs over worker processes (or Ray)",
                             description="Each job is an ordinary run directory <out>/<maze>/<method>/seed<n>: "
                             "a finished one is skipped, an interrupted one resumed; the sweep ends with a report "
                             "per maze.")
    p_sweep.add_argument("--grid", type=Path, help="TOML file with mazes, methods (label -> overrides), seeds, "
                         "steps, set (see pidcrl.sweep); --maze/--method/--seed/--steps/--set extend it")
    p_sweep.add_argument("--maze", nargs="+", default=[], help="maze names")
    p_sweep.add_argument("--method", nargs="+", default=[], help="curriculum names (each its own method)")
    p_sweep.add_argument("--seed", type=int, nargs="+", default=[], help="seeds")
    p_sweep.add_argument("--steps", type=int, help="environment steps of every job (total_steps)")
    p_sweep.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                         help="override a config key of every job (repeatable)")
    p_sweep.add_argument("--out", type=Path, default=Path("runs/sweep"), help="root folder (default %(default)s)")
    p_sweep.add_argument("--workers", type=int, help="local worker processes (default: the number of cores)")
    p_sweep.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                         help="run on Ray instead of the local pool: a local Ray, or the cluster at ADDRESS "
                         "(e.g. auto, ray://head:10001); needs pip install 'pidcrl[ray]'")
    p_sweep.add_argument("--cpus-per-job", type=float, default=1, help="Ray: CPUs each job requests")
    p_sweep.add_argument("--gpus-per-job", type=float, default=0, help="Ray: GPUs each job requests")
    p_sweep.add_argument("--retries", type=int, default=2, help="restarts of a job whose worker died")
    p_sweep.add_argument("--no-report", action="store_true", help="skip the report per maze")
    p_sweep.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    p_sel = sub.add_parser("selection", help="replay a PIDCRL run's goal selection on its last episodes",
                           description="Rebuilds a PIDCRL run from its checkpoint and proposes goals again from its "
                           "last episodes: where along the maze the candidates lie against the episode's frontier, "
                           "and where the selector puts its probability (candidates.csv, selection.md, selection.png).")
    p_sel.add_argument("run", type=Path, help="a PIDCRL run directory with a checkpoint")
    p_sel.add_argument("--out", type=Path, required=True, help="folder for candidates.csv, selection.md, selection.png")
    p_sel.add_argument("--episodes", type=int, default=50, help="how many of the last episodes (default %(default)s)")
    p_sel.add_argument("--seed", type=int, default=0, help="seed of the proposal's masks and noise")
    p_sel.add_argument("--threads", type=int, default=1, help="torch threads (default 1, beside a training run)")
    p_sel.add_argument("--set", dest="overrides", action="append", default=[], metavar="pidcrl.KEY=VALUE",
                       help="what another selector or temperature would choose on the same episodes, "
                       "e.g. --set pidcrl.selector=novelty (repeatable)")
    p_sel.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    p_pal = sub.add_parser("palette", help="train or evaluate the Palette inpainting model")
    pal = p_pal.add_subparsers(dest="palette_command", required=True)
    p_pt = pal.add_parser("train", help="train Palette on a recorded teacher dataset")
    p_pt.add_argument("--data", type=Path, required=True, help="dataset folder (<teacher run>/dataset)")
    p_pt.add_argument("--out", type=Path, required=True, help="output folder (palette.pt, checkpoint.pt, train_log.csv)")
    p_pt.add_argument("--steps", type=int, help="optimiser steps")
    p_pt.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                      help="override a PaletteConfig key, e.g. --set unet.base_channels=32 (repeatable)")
    p_pt.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p_pt.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    p_pt.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p_pe = pal.add_parser("eval", help="candidate quality on held-out recorded episodes, and a Fig. 2 grid")
    p_pe.add_argument("--checkpoint", type=Path, required=True, help="palette.pt")
    p_pe.add_argument("--data", type=Path, required=True, help="dataset folder")
    p_pe.add_argument("--out", type=Path, required=True, help="folder for metrics.json, metrics.md, grid.png")
    p_pe.add_argument("--k", type=int, default=8, help="candidates per heatmap")
    p_pe.add_argument("--sampler", choices=["ddim", "ddpm"], help="default: the checkpoint's")
    p_pe.add_argument("--steps", type=int, help="model calls of the sampler (DDPM below 1,000: respaced; default: the checkpoint's)")
    p_pe.add_argument("--episodes", type=int, help="evaluate on the first N held-out episodes only")
    p_pe.add_argument("--seed", type=int, default=0)
    p_pe.add_argument("--threads", type=int, help="torch threads (default: torch's; give 1 beside a training run, "
                      "whose busy core would stall a second thread)")

    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pidcrl`` console script."""
    args = make_parser().parse_args(argv)
    try:
        if args.command == "palette":
            return _palette(args)
        if args.command == "report":
            from pidcrl.report import write_report

            print(f"wrote {write_report(labelled(args.runs), args.out, title=args.title, references=labelled(args.reference), compare=[tuple(c) for c in args.compare], goal_window=args.goal_window)}")
        elif args.command == "results":
            from pidcrl.results import write_results

            for path in write_results(args.manifest, markdown=args.markdown):
                shown = path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path
                print(f"wrote {shown}" + (" and its figures" if path.name == "report.md" else ""))
        elif args.command == "keep":
            from pidcrl.run_state import keep_run

            kept = keep_run(args.run, args.dest, checkpoint=args.checkpoint, rows_only=args.rows_only,
                            overwrite=args.overwrite)
            if args.rows_only:
                print(f"kept the rows of {args.run} to its step {kept['step']:,} in {args.dest}, which resumes from "
                      f"its earlier checkpoint at step {kept['resumes_at']:,}")
            else:
                at = "as it finished" if kept["finished"] else f"at its step {kept['step']:,}"
                size = (args.dest / "checkpoint.pt").stat().st_size / 2**20 if kept["checkpoint"] else 0
                print(f"kept {args.run} {at} in {args.dest}"
                      + (f", with its checkpoint ({size:.1f} MiB)" if kept["checkpoint"] else ""))
            if kept["palette"] and kept["checkpoint"]:
                print(f"note: it resumes where its Palette model is at pidcrl.checkpoint={kept['palette']}")
        elif args.command == "status":
            from pidcrl.status import find_run_dirs, status_table, statuses_of

            print(status_table(statuses_of(find_run_dirs(args.dirs)), relative_to=Path.cwd()), end="")
        elif args.command == "sweep":
            return _sweep(args)
        elif args.command == "selection":
            import torch

            from pidcrl.diagnostics import write_selection_diagnosis

            if args.threads < 1 or args.episodes < 1:
                raise ConfigError("--threads and --episodes must be at least 1")
            torch.set_num_threads(args.threads)
            path = write_selection_diagnosis(args.run, args.out, episodes=args.episodes, seed=args.seed,
                                             overrides=args.overrides, progress=not args.no_progress)
            print(path.read_text())
            print(f"wrote {path}")
        elif args.command == "train":
            from pidcrl.run_state import INTERRUPTED, sigterm_as_interrupt

            try:
                with sigterm_as_interrupt():  # `kill PID` unwinds the run as Ctrl-C does
                    _run(TrainConfig(maze=args.maze), args)
            except KeyboardInterrupt:
                print(INTERRUPTED, file=sys.stderr)
                return 130
        elif args.command == "mazes":
            from pidcrl.mazes import MAZES

            for spec in MAZES.values():
                print(f"{spec.name:18s} goal {spec.goal}  bounds {spec.goal_low}..{spec.goal_high}  horizon {spec.horizon}")
        elif args.command == "render":
            from pidcrl.plotting import save_png
            from pidcrl.envs import PointMazeSim

            sim = PointMazeSim(args.maze)
            import numpy as np

            sim.reset(np.ones(1, dtype=bool))
            save_png(args.out, sim.render(0, width=args.width))
            print(f"wrote {args.out}")
    except (ConfigError, ValueError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
