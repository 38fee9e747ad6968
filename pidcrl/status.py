"""Where run directories stand (``pidcrl status``): for each run under some folders, its maze,
curriculum, seed and precision, how far it has got, the step of the checkpoint it would resume
from, whether it has finished and why, and its first success 1.0.

A comparison built up over several days (docs/results.md) is many run directories at many
stages; this is the table to read before choosing what to continue::

    pidcrl status runs/spiral
"""

from __future__ import annotations

import csv
import datetime
import re
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from pidcrl.config import ConfigError, TrainConfig
from pidcrl.hardware import cpu_has_bf16
from pidcrl.report import steps_k
from pidcrl.run_state import CHECKPOINT_FORMAT, CHECKPOINTS, checkpoint_step, finished_summary, lock_holder

__all__ = ["RunStatus", "run_status", "find_run_dirs", "statuses_of", "status_table"]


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
        updated: when ``eval.csv`` was last modified (UTC; for a copied directory, when it was copied).
        running: the process training the run now (``{"pid", "host", "started"}``), ``None``
            when none does (:func:`pidcrl.run_state.lock_holder`).
        old_checkpoint: the format of a checkpoint this pidcrl does not resume, ``None`` otherwise.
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
    running: dict | None = None
    old_checkpoint: str | None = None

    @property
    def state(self) -> str:
        """``running (pid N on HOST)``, ``finished (why)``, ``resumable from STEP``, ``checkpoint
        of another format`` or ``unfinished, no checkpoint`` (stopped before its first checkpoint,
        or a copy kept without its checkpoints: it can only start again, with ``--overwrite``)."""
        if self.running is not None:
            return f"running (pid {self.running['pid']} on {self.running['host']}, last checkpoint " + (
                "none yet)" if self.checkpoint is None else f"{steps_k(self.checkpoint)})")
        if self.stopped is not None:
            return f"finished ({self.stopped})"
        if self.old_checkpoint is not None:
            return f"unfinished, its checkpoint is of format {self.old_checkpoint!r}, which this pidcrl does not resume"
        if self.checkpoint is not None:
            return f"resumable from {steps_k(self.checkpoint)}"
        return "unfinished, no checkpoint"

    @property
    def resumable(self) -> bool:
        """Whether ``pidcrl train --resume`` continues it now."""
        return (self.running is None and self.stopped is None and self.old_checkpoint is None
                and self.checkpoint is not None)


def _checkpoint_step(run_dir: Path) -> tuple[int | None, str | None]:
    """The step of the newest readable checkpoint (what ``--resume`` continues from), and the
    format of one this pidcrl does not resume (else ``None``)."""
    for name in CHECKPOINTS:
        read = checkpoint_step(run_dir / name)
        if read is not None:
            step, fmt = read
            return step, (None if fmt == CHECKPOINT_FORMAT else str(fmt))
    return None, None


def _eval_rows(eval_csv: Path) -> list[dict[str, float]]:
    """``eval.csv``'s rows as numbers; a row cut short (a run killed while writing it) is left out."""
    if not eval_csv.is_file():
        return []
    rows = []
    with open(eval_csv, newline="") as f:
        for row in csv.DictReader(f):
            try:
                rows.append({k: float(v) for k, v in row.items() if k is not None})
            except (TypeError, ValueError):
                continue
    return [r for r in rows if "step" in r and "success_rate" in r]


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
    rows = _eval_rows(eval_csv)
    hit = next((r["step"] for r in rows if r["success_rate"] >= 1.0 - 1e-9), None)
    updated = (datetime.datetime.fromtimestamp(eval_csv.stat().st_mtime, datetime.timezone.utc)
               if eval_csv.is_file() else None)
    checkpoint, old_format = _checkpoint_step(run_dir)
    last = rows[-1] if rows else {}
    return RunStatus(
        run_dir=run_dir, maze=cfg.maze, curriculum=curriculum, seed=cfg.seed, budget=cfg.total_steps,
        bf16=bool(cfg.agent.bf16), evaluated=int(last.get("step", 0)), checkpoint=checkpoint,
        stopped=(finished_summary(run_dir, cfg.total_steps) or {}).get("stopped"),
        first_success=None if hit is None else int(hit), last_success=last.get("success_rate"),
        wall_time_s=last.get("wall_time_s"), updated=updated, running=lock_holder(run_dir),
        old_checkpoint=old_format)


def _natural(path: Path) -> list:
    """Sort key: ``seed2`` before ``seed10``."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path))]


def find_run_dirs(roots: Sequence[str | Path]) -> list[Path]:
    """Every run directory (a folder with a ``config.json`` and an ``eval.csv``) at or under each of
    ``roots``, in natural path order (``seed2`` before ``seed10``), each once.

    Raises:
        ConfigError: a root that does not exist, or holds no run.
    """
    found: list[Path] = []
    seen: set[Path] = set()
    for root in map(Path, roots):
        if not root.exists():
            raise ConfigError(f"{root} does not exist; name a run directory or a folder of them")
        runs = sorted({p.parent for p in root.rglob("config.json") if (p.parent / "eval.csv").is_file()}, key=_natural)
        if not runs:
            raise ConfigError(f"{root} holds no run directory (a folder with config.json and eval.csv)")
        for run in runs:
            if run.resolve() not in seen:
                seen.add(run.resolve())
                found.append(run)
    return found


def statuses_of(run_dirs: Sequence[Path]) -> list[RunStatus | tuple[Path, str]]:
    """:func:`run_status` of each directory; a directory it cannot read gives ``(path, why)``
    instead, so that one bad directory does not hide the others."""
    out: list[RunStatus | tuple[Path, str]] = []
    for run_dir in run_dirs:
        try:
            out.append(run_status(run_dir))
        except ConfigError as err:
            out.append((run_dir, str(err)))
    return out


def status_table(statuses: Sequence[RunStatus | tuple[Path, str]], *, relative_to: Path | None = None) -> str:
    """A Markdown table of ``statuses`` (:func:`statuses_of`), one row a run; below it, the
    command that continues each resumable run, and a warning where those are bf16 runs on a CPU
    without native bf16."""
    def shown(path: Path) -> str:
        if relative_to is not None and path.is_relative_to(relative_to):
            return str(path.relative_to(relative_to))
        return str(path)

    def cell(text: object) -> str:
        return str(text).replace("|", "\\|")

    lines = ["| run | maze | curriculum | seed | precision | evaluated / budget | state | first success 1.0 "
             "| last success | wall time (h) | eval.csv modified (UTC) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in statuses:
        if isinstance(s, tuple):
            lines.append(f"| {cell(shown(s[0]))} | - | - | - | - | - | unreadable: {cell(s[1])} | - | - | - | - |")
            continue
        lines.append(
            f"| {cell(shown(s.run_dir))} | {s.maze} | {s.curriculum} | {s.seed} | {'bf16' if s.bf16 else 'fp32'} "
            f"| {steps_k(s.evaluated)} / {steps_k(s.budget)} | {cell(s.state)} "
            f"| {'-' if s.first_success is None else f'{s.first_success:,}'} "
            f"| {'-' if s.last_success is None else f'{s.last_success:.2f}'} "
            f"| {'-' if s.wall_time_s is None else f'{s.wall_time_s / 3600:.1f}'} "
            f"| {'-' if s.updated is None else s.updated.strftime('%Y-%m-%d %H:%M')} |")
    resumable = [s for s in statuses if not isinstance(s, tuple) and s.resumable]
    if resumable:
        lines += ["", "To continue (the recipes' phases take `--resume` too):", ""]
        lines += [f"    pidcrl train --resume {shlex.quote(shown(s.run_dir))}" for s in resumable]
    slow = [s for s in resumable if s.bf16]
    if slow and not cpu_has_bf16():
        one = len(slow) == 1
        lines += ["", f"{len(slow)} of the runs to continue {'is' if one else 'are'} bf16 (agent.bf16=true), which "
                  f"this CPU does not compute natively: continue {'it' if one else 'them'} on a CPU with "
                  "avx512_bf16 or AMX (emulated bf16 is many times slower than fp32)."]
    return "\n".join(lines) + "\n"
