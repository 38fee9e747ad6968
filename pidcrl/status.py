"""Where run directories stand (``pidcrl status``): for each run under some folders, its maze,
curriculum, seed and precision, how far it has got, the step of the checkpoint it would resume
from, whether it has finished and why, and its first success 1.0.

A comparison built up over several days (docs/results.md) is many run directories at many
stages; this is the table to read before choosing what to continue::

    pidcrl status runs/spiral
"""

from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from pidcrl.config import ConfigError, TrainConfig
from pidcrl.hardware import cpu_has_bf16
from pidcrl.plotting import read_csv_columns
from pidcrl.report import steps_to_success
from pidcrl.run_state import CHECKPOINTS

__all__ = ["RunStatus", "run_status", "find_run_dirs", "status_table"]


@dataclass(frozen=True)
class RunStatus:
    """One run directory's state.

    Attributes:
        run_dir: the directory.
        maze, curriculum, seed, budget: from its ``config.json`` (``curriculum`` names PIDCRL's
            selector, ``pidcrl (q)``).
        bf16: whether the agent updates in bf16 (``agent.bf16``).
        evaluated: the step of its last ``eval.csv`` row (0 before the first evaluation).
        checkpoint: the step of the newest readable checkpoint, ``None`` without one.
        stopped: the summary's reason the run ended (``step budget``, ``solved: ...``), ``None``
            while it has not ended.
        first_success: the first evaluation step at success 1.0, ``None`` if none yet.
        last_success: the last evaluation's success rate, ``None`` before the first.
        wall_time_s: the run's wall time at its last evaluation.
        updated: when ``eval.csv`` was last written (UTC).
    """

    run_dir: Path
    maze: str
    curriculum: str
    seed: int
    budget: int
    bf16: bool
    evaluated: int
    checkpoint: int | None
    stopped: str | None
    first_success: int | None
    last_success: float | None
    wall_time_s: float | None
    updated: datetime.datetime | None

    @property
    def state(self) -> str:
        """``finished (why)``, ``resumable from STEP`` or ``unfinished, no checkpoint`` (stopped
        before its first checkpoint, or a copy kept without its checkpoints: it can only start
        again, with ``--overwrite``)."""
        if self.stopped is not None:
            return f"finished ({self.stopped})"
        if self.checkpoint is not None:
            return f"resumable from {_k(self.checkpoint)}"
        return "unfinished, no checkpoint"


def _k(step: int | float) -> str:
    return f"{step / 1000:g}k"


def _checkpoint_step(run_dir: Path) -> int | None:
    """The step of the newest readable checkpoint (what ``--resume`` continues from)."""
    import torch

    for name in CHECKPOINTS:
        path = run_dir / name
        if not path.is_file():
            continue
        try:
            return int(torch.load(path, map_location="cpu", weights_only=False, mmap=True)["step"])
        except Exception:  # noqa: BLE001  (a torn copy: resume falls back to the one before, so does this)
            continue
    return None


def run_status(run_dir: str | Path) -> RunStatus:
    """The state of one run directory (one that holds a ``config.json``).

    Raises:
        ConfigError: ``run_dir`` holds no run, or a ``config.json`` this pidcrl cannot read.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise ConfigError(f"{run_dir} holds no run (no config.json); name a run directory or a folder of them")
    try:
        cfg = TrainConfig.load(run_dir / "config.json")
    except (ValueError, TypeError, ConfigError) as err:
        raise ConfigError(f"{run_dir / 'config.json'} is not a run configuration this pidcrl reads ({err})") from None
    curriculum = cfg.curriculum + (f" ({cfg.pidcrl.selector})" if cfg.curriculum == "pidcrl" else "")
    eval_csv = run_dir / "eval.csv"
    cols = read_csv_columns(eval_csv) if eval_csv.is_file() else {}
    steps = cols.get("step", ())
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").is_file() else {}
    hit = steps_to_success(eval_csv) if len(steps) else None
    updated = (datetime.datetime.fromtimestamp(eval_csv.stat().st_mtime, datetime.timezone.utc)
               if eval_csv.is_file() else None)
    return RunStatus(
        run_dir=run_dir, maze=cfg.maze, curriculum=curriculum, seed=cfg.seed, budget=cfg.total_steps,
        bf16=bool(cfg.agent.bf16), evaluated=int(steps[-1]) if len(steps) else 0,
        checkpoint=_checkpoint_step(run_dir), stopped=summary.get("stopped"),
        first_success=None if hit is None else int(hit),
        last_success=float(cols["success_rate"][-1]) if len(steps) else None,
        wall_time_s=float(cols["wall_time_s"][-1]) if len(steps) and "wall_time_s" in cols else None,
        updated=updated)


def find_run_dirs(roots: Sequence[str | Path]) -> list[Path]:
    """Every run directory (a folder with a ``config.json`` and an ``eval.csv``) at or under each of
    ``roots``, in path order.

    Raises:
        ConfigError: a root that does not exist, or holds no run.
    """
    found: list[Path] = []
    for root in map(Path, roots):
        if not root.exists():
            raise ConfigError(f"{root} does not exist; name a run directory or a folder of them")
        runs = sorted({p.parent for p in root.rglob("config.json") if (p.parent / "eval.csv").is_file()})
        if not runs:
            raise ConfigError(f"{root} holds no run directory (a folder with config.json and eval.csv)")
        found += [r for r in runs if r not in found]
    return found


def status_table(statuses: Sequence[RunStatus], *, relative_to: Path | None = None) -> str:
    """A Markdown table of ``statuses``, one row a run; below it, the command that continues each
    resumable run, and a warning for bf16 runs on a CPU without native bf16."""
    def shown(path: Path) -> str:
        if relative_to is not None and path.is_relative_to(relative_to):
            return str(path.relative_to(relative_to))
        return str(path)

    lines = ["| run | maze | curriculum | seed | precision | evaluated / budget | state | first success 1.0 "
             "| last success | wall time (h) | eval.csv written (UTC) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in statuses:
        lines.append(
            f"| {shown(s.run_dir)} | {s.maze} | {s.curriculum} | {s.seed} | {'bf16' if s.bf16 else 'fp32'} "
            f"| {_k(s.evaluated)} / {_k(s.budget)} | {s.state} "
            f"| {'-' if s.first_success is None else f'{s.first_success:,}'} "
            f"| {'-' if s.last_success is None else f'{s.last_success:.2f}'} "
            f"| {'-' if s.wall_time_s is None else f'{s.wall_time_s / 3600:.1f}'} "
            f"| {'-' if s.updated is None else s.updated.strftime('%Y-%m-%d %H:%M')} |")
    resumable = [s for s in statuses if s.stopped is None and s.checkpoint is not None]
    if resumable:
        lines += ["", "To continue (the recipes' phases take `--resume` too):", ""]
        lines += [f"    pidcrl train --resume {shown(s.run_dir)}" for s in resumable]
    slow = [s for s in resumable if s.bf16]
    if slow and not cpu_has_bf16():
        one = len(slow) == 1
        lines += ["", f"{len(slow)} of these runs {'is' if one else 'are'} in bf16 (agent.bf16=true), which this CPU "
                  f"does not compute natively: continue {'it' if one else 'them'} on a CPU with avx512_bf16 or AMX "
                  "(emulated bf16 is many times slower than fp32)."]
    return "\n".join(lines) + "\n"
