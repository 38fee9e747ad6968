"""A maze's whole pipeline (paper Fig. 1) as one object, and the command line of a recipe file.

Phases, each writing under one root folder (default ``runs/<maze>``)::

    teacher   OUTPACE, recording the trajectory dataset   -> <root>/teacher/seed<S>/dataset
    palette   Palette trained on that dataset              -> <root>/palette/palette.pt
    pidcrl    PIDCRL with that model (else the shipped one) -> <root>/pidcrl-<selector>/seed<n>
    trainer   the same PIDCRL run through torchrl's stock    -> <root>/trainer-pidcrl-<selector>/seed<n>
              SACTrainer with pidcrl's hooks (pidcrl.trainers; no checkpoint, no --resume)
    outpace   OUTPACE without recording (the baseline)     -> <root>/outpace/seed<n>
    none      no curriculum                                -> <root>/none/seed<n>
    hgg, alp_gmm, vds, goal_gan (every other registered curriculum): that curriculum
                                                           -> <root>/<name>/seed<n>
    report    curves, steps-to-success table, goal picture -> <root>/report
    pipeline  teacher -> palette -> pidcrl -> report, skipping each phase whose output exists
              and resuming an interrupted one from its last checkpoint

A single phase refuses to replace an existing run unless ``--overwrite`` is given; ``--resume``
continues interrupted runs from their last checkpoint. An RL phase given ``--set curriculum=NAME``
runs that curriculum and files it under ``<root>/<NAME>`` (PIDCRL: ``pidcrl-<selector>``).
"""

from __future__ import annotations

import argparse
import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from pidcrl.checkpoint import CheckpointError
from pidcrl.config import TrainConfig
from pidcrl.overrides import ConfigError, apply_overrides
from pidcrl.palette.model import PaletteConfig

__all__ = ["Recipe", "run_recipe", "run_folder", "phases", "PHASES"]

PHASES = ("pidcrl", "pipeline", "teacher", "palette", "outpace", "none", "report", "trainer", "sweep")


def phases() -> tuple[str, ...]:
    """:data:`PHASES` and one phase per other registered curriculum (``hgg``, ``alp_gmm``, ...)."""
    from pidcrl.curricula import CURRICULA

    return PHASES + tuple(name for name in CURRICULA if name not in PHASES)


@dataclass
class Recipe:
    """One maze's pipeline.

    Attributes:
        rl: the RL settings every phase shares (maze, budget, SAC, AIM, ...).
        palette: the Palette settings.
        teacher_seed: seed of the recording teacher run.
        palette_until_teacher_success: train Palette on the teacher's episodes up to its first
            evaluation at success 1.0 (``PaletteConfig.max_step``; all of them when it never
            got there; ``--palette-set max_step=N`` overrides it, 0 for all). The curriculum is
            in those episodes; after it, the recording is of a solved task.
    """

    rl: TrainConfig
    palette: PaletteConfig = field(default_factory=PaletteConfig)
    teacher_seed: int = 0
    palette_until_teacher_success: bool = False

    @property
    def maze(self) -> str:
        return self.rl.maze

    def train_config(self, curriculum: str, *, seed: int, overrides: Sequence[str] = (), record: bool = False,
                     checkpoint: str = "") -> TrainConfig:
        cfg = TrainConfig.from_dict(self.rl.to_dict())
        cfg.curriculum, cfg.seed, cfg.record = curriculum, seed, record
        if checkpoint:
            cfg.pidcrl.checkpoint = checkpoint
        return apply_overrides(cfg, list(overrides)).validate()


def _parser(description: str | None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("phase", nargs="?", choices=phases(), default="pidcrl", help="which phase to run (default: %(default)s)")
    p.add_argument("--out", type=Path, help="root folder of the recipe's runs (default runs/<maze>)")
    p.add_argument("--steps", type=int, help="environment steps of the RL phases (total_steps)")
    p.add_argument("--seed", type=int, nargs="+", help="seeds of the RL phases (teacher: the recipe's teacher seed)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig key of the RL phases, e.g. --set pidcrl.selector=aim (repeatable)")
    p.add_argument("--palette-set", dest="palette_overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a PaletteConfig key of the palette phase, e.g. --palette-set steps=500")
    p.add_argument("--checkpoint", type=Path, help="Palette checkpoint for the pidcrl phase (default: the palette "
                   "phase's, else the one shipped with pidcrl)")
    p.add_argument("--overwrite", action="store_true", help="replace runs already in the output folders")
    p.add_argument("--resume", action="store_true", help="continue interrupted RL runs from their last checkpoint "
                   "(runs without one start afresh; `pipeline` always does this)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    sweep = p.add_argument_group("sweep phase (methods x seeds over worker processes or Ray, see pidcrl.sweep)")
    sweep.add_argument("--methods", nargs="+", default=["pidcrl", "outpace", "none"], metavar="CURRICULUM",
                       help="the curricula to run (default: %(default)s); PIDCRL with the recipe's model")
    sweep.add_argument("--workers", type=int, help="local worker processes (default: the number of cores)")
    sweep.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                       help="run on a local Ray, or on the cluster at ADDRESS (pip install 'pidcrl[ray]')")
    sweep.add_argument("--cpus-per-job", type=float, default=1, help="Ray: CPUs each run requests")
    sweep.add_argument("--gpus-per-job", type=float, default=0, help="Ray: GPUs each run requests")
    return p


def _sweep_phase(recipe: Recipe, args, root: Path, *, seeds, checkpoint: str) -> list[Path]:
    """Every (method, seed) of the recipe as one job of :func:`pidcrl.sweep.run_sweep`, filed as
    the RL phases file them (so the ``report`` phase reads them); then the recipe's report."""
    from pidcrl.sweep import LocalPool, RayPool, SweepJob, run_sweep

    overrides = list(args.overrides) + ([f"total_steps={args.steps}"] if args.steps is not None else [])
    if not any(o.startswith("num_threads=") for o in overrides):
        overrides.append("num_threads=1")  # one core per job
    jobs = []
    for method in args.methods:
        for seed in seeds:  # every config is checked before the first job starts
            cfg = recipe.train_config(method, seed=seed, overrides=overrides,
                                      checkpoint=checkpoint if method == "pidcrl" else "")
            jobs.append(SweepJob(cfg.to_dict(), str(root / run_folder(cfg) / f"seed{seed}"), run_folder(cfg)))
    executor = (RayPool(address=args.ray or None, cpus_per_job=args.cpus_per_job, gpus_per_job=args.gpus_per_job)
                if args.ray is not None else LocalPool(workers=args.workers))
    result = run_sweep(jobs, executor=executor, report=False, progress=not args.no_progress)
    print(f"sweep: {len(result.ran)} ran, {len(result.skipped)} already finished, {len(result.failed)} failed")
    for name, why in result.failed.items():
        print(f"  failed {name}: {why}")
    if result.failed:
        raise ConfigError(f"{len(result.failed)} sweep job(s) failed (their logs: {root}/<method>/seed<n>.log); "
                          "fix the cause and run the same command again: finished jobs are skipped")
    return [Path(j.run_dir) / "eval.csv" for j in jobs] + [_report(recipe, root)]


def _rl_phase(recipe: Recipe, args, root: Path, curriculum: str, folder: str | None = None, *, seeds, record=False,
              checkpoint="", skip_existing=False, stock_trainer=False) -> list[Path]:
    from pidcrl.train import has_checkpoint, train

    if stock_trainer:
        from pidcrl.trainers import sac_trainer_config, train_with_sac_trainer

        if args.resume:
            raise ConfigError("the trainer phase runs torchrl's SACTrainer, which writes no checkpoint to resume "
                              "from; start it again with --overwrite, or use the pidcrl phase for resumable runs")
    overrides = list(args.overrides) + ([f"total_steps={args.steps}"] if args.steps is not None else [])
    out = []
    # every seed's config is checked before the first run starts
    cfgs = [recipe.train_config(curriculum, seed=seed, overrides=overrides, record=record, checkpoint=checkpoint)
            for seed in seeds]
    if stock_trainer:
        cfgs = [sac_trainer_config(cfg) for cfg in cfgs]
    for seed, cfg in zip(seeds, cfgs, strict=True):
        # a run is filed by its curriculum (also one set with --set curriculum=...), PIDCRL's by its
        # selector: pidcrl-<selector>/seed<n>; through torchrl's SACTrainer: trainer-pidcrl-<selector>/seed<n>
        run_dir = root / (folder or f"{'trainer-' if stock_trainer else ''}{run_folder(cfg)}") / f"seed{seed}"
        if skip_existing and (run_dir / "summary.json").exists():
            print(f"skip {run_dir} (done)")
            out.append(run_dir / "eval.csv")
            continue
        if stock_trainer:
            out.append(train_with_sac_trainer(cfg, run_dir, overwrite=args.overwrite, progress=not args.no_progress))
        else:
            continuing = (args.resume or skip_existing) and not args.overwrite
            resume = continuing and has_checkpoint(run_dir)
            # a finished run, with its summary, is never replaced without --overwrite; a run that
            # died before its first checkpoint has nothing to continue: start it again
            if continuing and not resume and (run_dir / "summary.json").exists():
                raise ConfigError(f"{run_dir} holds a finished run and no checkpoint to continue it from; choose "
                                  "another output directory or pass --overwrite to run it again")
            restart = continuing and not resume and (run_dir / "config.json").exists()
            if resume:
                print(f"resume {run_dir}")
            elif restart:
                print(f"restart {run_dir} (it has no checkpoint to resume)")
            out.append(train(cfg, run_dir, overwrite=args.overwrite or restart, resume=resume,
                             progress=not args.no_progress))
        print(f"wrote {out[-1]}")
    return out


def run_folder(cfg: TrainConfig) -> str:
    """The folder under a recipe's root that a run of ``cfg`` is filed in: its curriculum's name,
    ``pidcrl-<selector>`` for PIDCRL."""
    return f"pidcrl-{cfg.pidcrl.selector}" if cfg.curriculum == "pidcrl" else cfg.curriculum


def _palette_phase(recipe: Recipe, args, root: Path, *, skip_existing=False) -> Path:
    from pidcrl.palette.train import train_palette

    out = root / "palette"
    if skip_existing and (out / "palette.pt").exists():
        print(f"skip {out} (done)")
        return out / "palette.pt"
    data = root / "teacher" / f"seed{recipe.teacher_seed}" / "dataset"
    if not (data / "meta.json").exists():
        raise ConfigError(f"no teacher dataset at {data}: run the `teacher` phase first (or `pipeline`)")
    base = PaletteConfig.from_dict(recipe.palette.to_dict())
    if recipe.palette_until_teacher_success:  # the recipe's default; --palette-set max_step=... is applied over it
        from pidcrl.report import steps_to_success

        eval_csv = data.parent / "eval.csv"
        base.max_step = int(steps_to_success(eval_csv) or 0) if eval_csv.exists() else 0
    cfg = apply_overrides(base, args.palette_overrides).validate()
    if recipe.palette_until_teacher_success:
        print(f"palette: the teacher's episodes up to step {cfg.max_step}" if cfg.max_step else
              "palette: all of the teacher's episodes (it never reached success 1.0, or max_step=0 was set)")
    path = train_palette(cfg, data, out, overwrite=args.overwrite, progress=not args.no_progress,
                         resume=(out / "checkpoint.pt").exists() and not args.overwrite and skip_existing)
    print(f"wrote {path}")
    return path


def _report(recipe: Recipe, root: Path) -> Path:
    from pidcrl.report import write_report

    groups = {}
    for d in sorted(root.iterdir()) if root.exists() else []:
        if d.is_dir() and d.name not in ("palette", "report", "teacher") and any(d.glob("seed*/eval.csv")):
            groups[d.name] = d
    if not groups:
        raise ConfigError(f"no finished runs under {root}: run a phase first")
    path = write_report(groups, root / "report", title=f"{recipe.maze}")
    print(f"wrote {path}")
    return path


def run_recipe(recipe: Recipe, argv: Sequence[str] | None = None, *, description: str | None = None) -> list[Path]:
    """Runs a recipe phase from command-line arguments (see the module docstring); returns the
    files written (``eval.csv`` of the RL runs, ``palette.pt``, the report)."""
    parser = _parser(description)
    args = parser.parse_args(argv)
    root = args.out or Path("runs") / recipe.maze
    seeds = args.seed or [recipe.rl.seed]
    from pidcrl.run_state import INTERRUPTED, sigterm_as_interrupt

    try:
        # `kill PID` unwinds a phase's runs as Ctrl-C does (not a sweep's parent: it would wait for its workers)
        with contextlib.nullcontext() if args.phase == "sweep" else sigterm_as_interrupt():
            return _run_phase(recipe, args, root, seeds)
    except (ConfigError, CheckpointError) as err:
        parser.exit(2, f"error: {err}\n")
    except KeyboardInterrupt:
        parser.exit(130, f"{INTERRUPTED}\n")


def _run_phase(recipe: Recipe, args, root: Path, seeds: list[int]) -> list[Path]:
    """The phase ``args.phase`` of ``recipe`` (see :func:`run_recipe`)."""
    if args.phase == "teacher":
        return _rl_phase(recipe, args, root, "outpace", "teacher", seeds=args.seed or [recipe.teacher_seed],
                         record=True)
    if args.phase == "palette":
        return [_palette_phase(recipe, args, root)]
    if args.phase in ("outpace", "none") or args.phase not in PHASES:  # a baseline: hgg, alp_gmm, vds, ...
        return _rl_phase(recipe, args, root, args.phase, seeds=seeds)
    if args.phase == "report":
        return [_report(recipe, root)]
    own = root / "palette" / "palette.pt"
    if args.phase == "sweep":
        return _sweep_phase(recipe, args, root, seeds=seeds,
                            checkpoint=str(args.checkpoint or (own if own.exists() else "")))
    if args.phase in ("pidcrl", "trainer"):
        ckpt = str(args.checkpoint or (own if own.exists() else ""))
        return _rl_phase(recipe, args, root, "pidcrl", seeds=seeds, checkpoint=ckpt,
                         stock_trainer=args.phase == "trainer")
    # pipeline
    tseed = recipe.teacher_seed
    done = []
    done += _rl_phase(recipe, args, root, "outpace", "teacher", seeds=[tseed], record=True, skip_existing=True)
    done.append(_palette_phase(recipe, args, root, skip_existing=True))
    done += _rl_phase(recipe, args, root, "pidcrl", seeds=seeds,
                      checkpoint=str(args.checkpoint or own), skip_existing=True)
    done.append(_report(recipe, root))
    return done

