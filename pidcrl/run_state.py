"""A training run's directory and its whole state: the run directory's files (their rows, the
summary and pictures at the end), the checkpoint that holds every stateful part (networks,
optimisers, buffers, curriculum, every random generator) and the resume that continues from it
bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase

from pidcrl.agent import SACAgent
from pidcrl.checkpoint import CheckpointError, atomic_write_bytes, load_checkpoint, save_checkpoint
from pidcrl.config import ConfigError, TrainConfig
from pidcrl.csvfiles import append_rows, truncate_rows_after
from pidcrl.curricula import CURRICULA, Curriculum
from pidcrl.dataset import TrajectoryRecorder
from pidcrl.hardware import machine_record
from pidcrl.mazes import get_maze
from pidcrl.objectives import AIMLoss
from pidcrl.plotting import plot_curriculum_goals, plot_success_curves, stopped_solved
from pidcrl.transforms import CurriculumGoal

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINTS", "CURRICULUM_COLUMNS", "EVAL_COLUMNS", "RunParts", "prepare_run_dir",
           "check_run_dir", "has_checkpoint", "load_run_checkpoint", "checkpoint_step", "keep_run", "truncate_after", "save_run", "append_rows",
           "eval_row", "curriculum_rows", "solved_reason", "finish_run", "LOCK", "run_lock", "lock_holder", "finished_summary",
           "sigterm_as_interrupt", "INTERRUPTED"]

CHECKPOINT_FORMAT = "pidcrl-agent-2"
CHECKPOINTS = ("checkpoint.pt", "checkpoint.prev.pt")  # the newest, and the one before it
LOCK = "running.json"  # the process training the run, while it does
CURRICULUM_COLUMNS = ["step", "env", "goal_x", "goal_y", "reached"]
EVAL_COLUMNS = ["step", "success_rate", "final_distance", "episode_length", "train_success", "wall_time_s"]


def eval_row(step: int, result: dict, *, train_success: float, wall_time_s: float) -> list:
    """One ``eval.csv`` row (:data:`EVAL_COLUMNS`): an evaluation's result
    (:func:`pidcrl.evaluation.evaluate`) at ``step``, the last training episodes' success rate
    and the run's wall time so far."""
    row = {"step": step, **result, "train_success": train_success, "wall_time_s": round(wall_time_s, 3)}
    return [row[c] for c in EVAL_COLUMNS]


def curriculum_rows(step: int, goals: torch.Tensor, reached: torch.Tensor) -> list[list]:
    """The ``curriculum.csv`` rows (:data:`CURRICULUM_COLUMNS`) of one batch of episodes: each
    episode's goal ``[B, 2]`` and whether it was reached ``[B]``, at the step after the batch."""
    return [[step, i, round(float(g[0]), 4), round(float(g[1]), 4), int(ok)]
            for i, (g, ok) in enumerate(zip(goals, reached, strict=True))]


def solved_reason(evaluations: int) -> str:
    """Why a run with ``stop_after_solved=evaluations`` ended early (the summary's ``stopped``)."""
    return f"solved: {evaluations} consecutive evaluations at success 1.0"


def finish_run(run_dir: Path, cfg: TrainConfig, summary: dict, *, curriculum: Curriculum | None = None) -> None:
    """The end of a run: ``summary.json`` (``summary``, then the curriculum's own statistics when it
    keeps them, then the machine and commit that finished it: :func:`pidcrl.hardware.machine_record`),
    ``success.png`` and ``curriculum.png`` (the goals on the maze)."""
    run_dir = Path(run_dir)
    stats = {"curriculum_stats": curriculum.stats()} if hasattr(curriculum, "stats") else {}
    record = {**summary, **stats, "finished_on": machine_record()}
    atomic_write_bytes(run_dir / "summary.json", (json.dumps(record, indent=2) + "\n").encode())
    spec = get_maze(cfg.maze)
    plot_success_curves({f"{spec.name} {cfg.curriculum}": [run_dir / "eval.csv"]}, run_dir / "success.png",
                        title=f"{spec.name}, curriculum {cfg.curriculum}, seed {cfg.seed}")
    plot_curriculum_goals(run_dir / "curriculum.csv", spec, run_dir / "curriculum.png",
                          title=f"{spec.name}: {cfg.curriculum} curriculum goals, seed {cfg.seed}")


def finished_summary(run_dir: str | Path, total_steps: int) -> dict | None:
    """The ``summary.json`` of a run that has ended at a budget of ``total_steps`` (it ran them,
    or it stopped solved), ``None`` while it has not: no summary, an unreadable one, or one left
    from a shorter budget (a finished run being extended with ``--resume`` and a raised
    ``total_steps``). The one rule ``pidcrl status`` and a sweep's skipping of done jobs share."""
    try:
        summary = json.loads((Path(run_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict):
        return None
    if stopped_solved(summary) or summary.get("steps", 0) >= total_steps:
        return summary
    return None


def lock_holder(run_dir: str | Path) -> dict | None:
    """The process that trains the run in ``run_dir`` now (``{"pid", "host", "started"}`` from its
    :data:`LOCK` file), ``None`` when none does. A lock left by a process that has ended (killed,
    or a crashed machine: same host, no such process) counts as none; one from another host is
    taken as live, since it cannot be checked from here."""
    import socket

    try:
        holder = json.loads((Path(run_dir) / LOCK).read_text())
        pid, host = int(holder["pid"]), str(holder["host"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if host != socket.gethostname():
        return holder
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # another user's live process
    return holder


def _link_or_create(record: Path, lock: Path) -> bool:
    """Makes ``lock`` a name of the written ``record`` file, atomically; ``False`` if ``lock``
    exists. Where the file system has no hard links, ``lock`` is created exclusively and the
    record copied into it."""
    try:
        os.link(record, lock)
        return True
    except FileExistsError:
        return False
    except OSError:  # no hard links here
        pass
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "wb") as f:
        f.write(record.read_bytes())
    return True


def _move_aside_if_unchanged(lock: Path, aside: Path) -> None:
    """Removes a stale ``lock`` (one whose holder has ended, or this process's own left-over). If
    another process replaced it with its fresh lock after it was read, what was moved is linked
    back and the caller's loop then finds that process live. (Only a third process taking the
    name in the instant between the move and the link back could still go unrefused.)"""
    try:
        before = lock.read_bytes()
        os.rename(lock, aside)
    except FileNotFoundError:
        return  # gone meanwhile: the caller tries again
    try:
        if aside.read_bytes() != before:
            _link_or_create(aside, lock)
    finally:
        aside.unlink(missing_ok=True)


class run_lock:  # noqa: N801  (used as a context manager, like contextlib's)
    """Holds ``run_dir`` for this process while it trains the run (the :data:`LOCK` file), so that
    a second process (a resume typed while the run goes on, a sweep started twice) is refused
    instead of writing into the same files. The lock goes when the block ends, however it ends;
    one left by a killed process is stale and taken over. A ``run_dir`` the lock had to create is
    removed again if the block leaves it empty (a start that fails leaves nothing behind).

    Taking the lock is atomic: the record is written to a file of this process's own and linked to
    :data:`LOCK` (a link fails where the name exists), so of processes started on one directory in
    the same instant exactly one holds it, and no process reads a half-written record. A stale lock
    is moved aside before it is replaced, and put back if what was moved turns out to be another
    process's fresh lock.

    Raises:
        ConfigError: another live process holds ``run_dir``.
    """

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self._made: list[Path] = []

    def __enter__(self) -> "run_lock":
        import socket
        import time

        missing = [d for d in (self.run_dir, *self.run_dir.parents) if not d.exists()]
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._made = missing  # innermost first
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
        lock, own = self.run_dir / LOCK, self.run_dir / f"{LOCK}.{record['host']}.{record['pid']}"
        own.write_text(json.dumps(record) + "\n")
        try:
            while not _link_or_create(own, lock):
                holder = lock_holder(self.run_dir)
                if holder is not None and not (holder["pid"] == record["pid"] and holder["host"] == record["host"]):
                    raise ConfigError(
                        f"{self.run_dir} is being trained by process {holder['pid']} on {holder['host']} (since "
                        f"{holder.get('started', '?')}); wait for it or stop it first (if no such process runs, "
                        f"delete {lock})")
                _move_aside_if_unchanged(lock, own.with_name(own.name + ".stale"))
        except BaseException:
            own.unlink(missing_ok=True)
            self._release(holding=False)
            raise
        own.unlink()
        return self

    def _release(self, *, holding: bool) -> None:
        if holding:
            (self.run_dir / LOCK).unlink(missing_ok=True)
        for folder in self._made:
            try:
                folder.rmdir()  # only if empty
            except OSError:
                break

    def __exit__(self, *exc) -> None:
        self._release(holding=True)


INTERRUPTED = ("interrupted: a run stopped here keeps its last checkpoint; continue it with the same command "
               "and --resume")


@contextlib.contextmanager
def sigterm_as_interrupt():
    """While the block runs, SIGTERM (``kill PID``, a scheduler stopping a job) interrupts it as
    Ctrl-C does (``KeyboardInterrupt``) instead of ending the process on the spot, so that a run
    being stopped unwinds: its :data:`LOCK` goes and its envs and workers close; it continues from
    its last checkpoint with ``--resume``, as after any kill. Only in the main thread, and only
    where SIGTERM has its default action (a handler set by the caller is kept). The entry points
    of single runs use it (``pidcrl train``, a recipe's phases); a sweep's parent does not, since
    unwinding it would wait for its workers' runs."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def check_run_dir(run_dir: Path, *, overwrite: bool, resumable: bool = True) -> None:
    """Raises :class:`ConfigError` when ``run_dir`` holds a run and ``overwrite`` is not set (the
    message offers ``--resume`` for a run that can be resumed)."""
    if (run_dir / "config.json").exists() and not overwrite:
        if not resumable:
            raise ConfigError(f"{run_dir} already holds a run; choose another output directory or pass --overwrite "
                              "to replace it")
        raise ConfigError(f"{run_dir} already holds a run; choose another output directory, pass --resume to "
                          "continue it or --overwrite to replace it")


def prepare_run_dir(run_dir: str | Path, cfg: TrainConfig, *, overwrite: bool = False) -> Path:
    """Creates ``run_dir`` and writes ``config.json``.

    Raises:
        ConfigError: when ``run_dir`` already holds a run (pass ``overwrite=True`` to replace it).
    """
    run_dir = Path(run_dir)
    check_run_dir(run_dir, overwrite=overwrite)
    run_dir.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for name in ("eval.csv", "curriculum.csv", *CHECKPOINTS, "summary.json", "success.png", "curriculum.png"):
            (run_dir / name).unlink(missing_ok=True)
        shutil.rmtree(run_dir / "dataset", ignore_errors=True)
        shutil.rmtree(run_dir / "logs", ignore_errors=True)
    cfg.save(run_dir / "config.json")
    return run_dir


@dataclass
class RunParts:
    """The stateful pieces of a run, saved and restored together."""

    agent: SACAgent
    aim_loss: AIMLoss
    aim_optim: torch.optim.Optimizer
    replay: ReplayBuffer
    walk_buffer: ReplayBuffer | None
    aim_buffer: ReplayBuffer
    curriculum: Curriculum
    goal_transform: CurriculumGoal
    env: EnvBase
    eval_env: EnvBase

    def state_dict(self) -> dict:
        agent = self.agent
        return {
            "sac_loss": agent.loss.state_dict(),
            "optim_actor": agent.optim_actor.state_dict(),
            "optim_critic": agent.optim_critic.state_dict(),
            "optim_alpha": agent.optim_alpha.state_dict(),
            "num_updates": agent.num_updates,
            "aim_loss": self.aim_loss.state_dict(),
            "aim_optim": self.aim_optim.state_dict(),
            "replay": _buffer_state(self.replay),
            "walk_buffer": None if self.walk_buffer is None else _buffer_state(self.walk_buffer),
            "aim_buffer": _buffer_state(self.aim_buffer),
            "curriculum": self.curriculum.state_dict(),
            "goal_transform": self.goal_transform.goal_state(),
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
                    "env": _env_rng(self.env).bit_generator.state,
                    "eval_env": _env_rng(self.eval_env).bit_generator.state,
                    # the GPUs' default generators (SAC's sampling noise on a CUDA device)
                    **({"cuda": torch.cuda.get_rng_state_all()} if torch.cuda.is_initialized() else {})},
        }

    def load_state_dict(self, state: dict) -> None:
        agent = self.agent
        agent.loss.load_state_dict(state["sac_loss"])
        agent.optim_actor.load_state_dict(state["optim_actor"])
        agent.optim_critic.load_state_dict(state["optim_critic"])
        agent.optim_alpha.load_state_dict(state["optim_alpha"])
        agent.num_updates = state["num_updates"]
        self.aim_loss.load_state_dict(state["aim_loss"])
        self.aim_optim.load_state_dict(state["aim_optim"])
        _load_buffer_state(self.replay, state["replay"])
        if self.walk_buffer is not None:
            _load_buffer_state(self.walk_buffer, state["walk_buffer"])
        _load_buffer_state(self.aim_buffer, state["aim_buffer"])
        self.curriculum.load_state_dict(state["curriculum"])
        self.goal_transform.load_goal_state(state["goal_transform"])
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        _env_rng(self.env).bit_generator.state = rng["env"]
        _env_rng(self.eval_env).bit_generator.state = rng["eval_env"]
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])


def _env_rng(env) -> np.random.Generator:
    """The numpy generator of the point-maze simulator behind a TorchRL env."""
    return env.base_env._env.np_random


def _buffer_state(buffer) -> dict:
    """The filled part of a replay buffer's storage, by position, and its write cursor."""
    n = len(buffer)
    return {"data": buffer.storage[:n].clone() if n else None, "cursor": int(buffer._writer._cursor)}


def _load_buffer_state(buffer, state: dict) -> None:
    # Extending an empty buffer with the rows in position order puts every row back at its
    # position; the cursor then says where the next write goes (it differs once wrapped).
    if state["data"] is not None:
        buffer.extend(state["data"])
    buffer._writer._cursor = state["cursor"]


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether ``run_dir`` holds a checkpoint that :func:`train` could resume from."""
    return any((Path(run_dir) / name).exists() for name in CHECKPOINTS)


def load_run_checkpoint(run_dir: str | Path, cfg: TrainConfig | None = None) -> dict:
    """The newest readable checkpoint of a run: ``checkpoint.pt``, else (reported with a
    warning) ``checkpoint.prev.pt``.

    Args:
        run_dir: the run directory.
        cfg: when given, must equal the run's config except ``total_steps`` and the sections of
            curricula other than the run's own.

    Raises:
        CheckpointError: no readable checkpoint, or one of another format or config.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise CheckpointError(f"{run_dir} holds no run to resume (no config.json); start it without --resume")
    errors = []
    for name in CHECKPOINTS:
        try:
            state = load_checkpoint(run_dir / name)
        except CheckpointError as err:
            errors.append(str(err))
            continue
        if state.get("format") != CHECKPOINT_FORMAT:
            raise CheckpointError(f"{run_dir / name} has format {state.get('format')!r}, this pidcrl resumes "
                                  f"{CHECKPOINT_FORMAT!r}; start the run again with --overwrite")
        if errors:
            warnings.warn(f"{run_dir / 'checkpoint.pt'} is unreadable (probably truncated); resuming from {name} "
                          f"(step {state['step']}) instead", stacklevel=2)
        if cfg is not None:
            _check_same_run(state["config"], cfg.to_dict(), run_dir)
        return state
    raise CheckpointError(" and ".join(errors) + f"; nothing to resume in {run_dir}: start it again with --overwrite")


def _check_same_run(saved: dict, given: dict, run_dir: Path) -> None:
    # through JSON, so tuples and lists (a config read back from config.json) compare equal
    # a key the run's config lacks (added to pidcrl after it started) counts at its default
    saved = TrainConfig.from_dict(saved).to_dict()
    saved, given = json.loads(json.dumps(saved)), json.loads(json.dumps(given))
    saved.pop("total_steps"), given.pop("total_steps")
    # the settings of curricula the run does not use cannot change it: a recipe default of PIDCRL's
    # does not stop an OUTPACE run from resuming (a different curriculum is a difference itself)
    if saved.get("curriculum") == given.get("curriculum"):
        own = CURRICULA.get(saved.get("curriculum"), (None, None))[1]
        for section in {s for _, s in CURRICULA.values() if s is not None and s != own}:
            saved.pop(section, None), given.pop(section, None)
    if saved != given:
        diff = sorted(k for k in set(saved) | set(given) if saved.get(k) != given.get(k))
        raise ConfigError(f"--resume with a config that differs from the run's in {run_dir} ({', '.join(diff)}); "
                          "resume without changing settings (only the step budget may change)")


def truncate_after(run_dir: Path, step: int) -> None:
    """Drops the rows written after the checkpoint at ``step`` from the run's CSV files."""
    for path in [run_dir / "eval.csv", run_dir / "curriculum.csv", *sorted((run_dir / "logs").rglob("*.csv"))]:
        truncate_rows_after(path, step)


def _drop_partial_row(path: Path) -> None:
    """Cuts a CSV file after its last complete line (a row still being written when it was copied)."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        path.write_bytes(data[:end])


def checkpoint_step(path: str | Path) -> tuple[int, str | None] | None:
    """The step and format of the checkpoint at ``path`` (read memory-mapped, so without its
    buffers); ``None`` when it is missing or does not load (a torn copy, which a resume passes over
    for the one before)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
        return int(state["step"]), state.get("format")
    except Exception:  # noqa: BLE001
        return None


def _copy_newest_checkpoint(run_dir: Path, to: Path) -> int | None:
    """Copies the newest readable checkpoint of ``run_dir`` to ``to`` and returns its step (``None``,
    and no file, if none loads). A run saving one meanwhile is met halfway: :func:`save_run` moves
    ``checkpoint.pt`` to ``checkpoint.prev.pt`` before it writes the new one, so the name that is
    gone is followed by the next."""
    for name in CHECKPOINTS:
        try:
            with (run_dir / name).open("rb") as f, to.open("wb") as out:
                shutil.copyfileobj(f, out)
        except FileNotFoundError:
            continue
        read = checkpoint_step(to)
        if read is not None:
            return read[0]
    to.unlink(missing_ok=True)
    return None


# what finish_run writes: left out of the copy of a run that was unfinished when the copy began
FINISH_FILES = ("summary.json", "success.png", "curriculum.png")


def keep_run(run_dir: str | Path, dest: str | Path, *, checkpoint: bool | None = None,
             rows_only: bool = False, overwrite: bool = False) -> dict:
    """Copies a run directory to keep it (in a repository, on another disk) as of one checkpoint,
    so that the copy is both a consistent record and, with its checkpoint, a run that
    ``--resume`` continues elsewhere.

    The copy holds the run's files except its lock (:data:`LOCK`) and the older checkpoint. For an
    unfinished run (no ``summary.json``) the newest readable checkpoint is copied first, and the
    rows of the CSV files (``eval.csv``, ``curriculum.csv``, the torchrl logs) and a recorded
    dataset end at its step (a resume drops the later ones anyway), a row cut short by the copy is
    left out, and the files of a finish (``summary.json`` and the pictures; one that happens during
    the copy, or an earlier one of a run extended since) are left out: a run that goes on training
    while it is kept is copied as of that checkpoint. A finished run is copied as it ended.
    A PIDCRL run given its own Palette model (``pidcrl.checkpoint``) resumes only where that file
    is at the same path: the result names it.

    With ``rows_only`` an unfinished run's rows are copied as above while the checkpoint of an
    earlier copy at ``dest`` stays: the copy is then a record of the newer step and, like a run
    killed after that older checkpoint, a run that ``--resume`` continues from it (redoing the
    steps between). A long run kept often so adds its checkpoint (tens of MB) to a repository's
    history only when it is kept with it.

    Args:
        run_dir: the run directory (``config.json`` and ``eval.csv``); it may be training.
        dest: the run directory to write. An earlier copy of the same run (its ``config.json``
            equal but for ``total_steps``) or an empty folder is replaced; anything else only with
            ``overwrite``.
        checkpoint: keep ``checkpoint.pt`` (its size grows with the replay buffer: 43 MB at 243k
            steps of a Spiral run with the reference's agent); by default only for an unfinished
            run, which needs it to be continued.
        rows_only: copy an unfinished run's rows up to its newest checkpoint and keep the
            checkpoint of the copy already at ``dest`` (of the same run, at an earlier or the same
            step) instead of copying the newer one.
        overwrite: replace ``dest`` whatever run it holds.

    Returns:
        ``{"step"`` (the checkpoint's the copy ends at; ``None`` for a finished run kept without
        one), ``"finished"``, ``"checkpoint"`` (whether the copy has one), ``"resumes_at"`` (the
        step of the copy's checkpoint: ``step`` but with ``rows_only``; ``None`` without one),
        ``"palette"`` (the Palette model a resume needs at its path, or ``None``)``}``.

    Raises:
        ValueError: ``run_dir`` is no agent run directory, an unfinished run has no readable
            checkpoint, or ``dest`` is being trained, lies inside ``run_dir`` or holds
            something else than a copy of this run (without ``overwrite``); with ``rows_only``:
            the run is finished, ``checkpoint`` is given too, or ``dest`` holds no readable
            checkpoint of this run at or before the newest.
    """
    src, dest = Path(run_dir).resolve(), Path(dest).resolve()
    if not (src / "config.json").is_file() or not (src / "eval.csv").is_file():
        what = ("a Palette run directory: copy it as it is" if (src / "train_log.csv").is_file()
                else "no run directory (it needs config.json and eval.csv): give a run's folder")
        raise ValueError(f"{run_dir} is {what}")
    if dest == src or src in dest.parents or dest in src.parents:
        raise ValueError(f"keep {run_dir} beside itself, not in it or above it; give another destination than {dest}")
    config = json.loads((src / "config.json").read_text())
    if dest.exists() and not overwrite:
        if not dest.is_dir():
            raise ValueError(f"{dest} exists and is no folder; give another destination")
        if any(dest.iterdir()) and not _same_run(dest, config):
            raise ValueError(f"{dest} holds something else than a copy of this run; give another destination, "
                             "or --overwrite to replace it")
    if lock_holder(dest) is not None:
        raise ValueError(f"{dest} is being trained ({LOCK}); stop that run first or keep into another folder")
    finished = (src / "summary.json").is_file()
    kept_checkpoint = None
    if rows_only:
        if checkpoint is not None:
            raise ValueError("give --rows-only or --checkpoint/--no-checkpoint, not both: --rows-only keeps the "
                             "checkpoint already at DEST")
        if finished:
            raise ValueError(f"{run_dir} has finished: keep it without --rows-only (a finished run is copied as it "
                             "ended)")
        kept_checkpoint = checkpoint_step(dest / CHECKPOINTS[0]) if _same_run(dest, config) else None
        if kept_checkpoint is None:
            raise ValueError(f"{dest} holds no readable checkpoint of this run for --rows-only to keep; keep the run "
                             "there once with its checkpoint (without --rows-only) first")
    keep = (not finished) if checkpoint is None else checkpoint
    tmp = dest.parent / f".{dest.name}.keeping"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        step = None
        if keep or not finished:
            step = _copy_newest_checkpoint(src, tmp / CHECKPOINTS[0])  # first: the rows below end at its step
            if step is None and not finished:
                found = [name for name in CHECKPOINTS if (src / name).is_file()]
                raise ValueError(f"{run_dir} has no readable checkpoint ({' and '.join(found)} unreadable, probably "
                                 "truncated), so no step to keep it at" if found else
                                 f"{run_dir} has no checkpoint yet, so no step to keep it at; keep it after its first "
                                 "checkpoint (checkpoint_every)")
            if kept_checkpoint is not None and kept_checkpoint[0] > step:
                raise ValueError(f"{dest} holds a checkpoint at step {kept_checkpoint[0]:,}, after the newest of "
                                 f"{run_dir} ({step:,}): keep it without --rows-only to replace the copy")
            if not keep or rows_only:
                (tmp / CHECKPOINTS[0]).unlink(missing_ok=True)
        for path in sorted(src.rglob("*")):
            rel = path.relative_to(src)
            if (path.is_dir() or rel.name.startswith(LOCK) or str(rel) in CHECKPOINTS
                    or (rel.name.startswith(".") and rel.name.endswith(".tmp"))
                    or (not finished and str(rel) in FINISH_FILES)):
                continue
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            try:
                shutil.copy2(path, tmp / rel)
            except FileNotFoundError:  # gone meanwhile (a temporary file renamed into place)
                continue
            if path.suffix == ".csv":
                _drop_partial_row(tmp / rel)
        if not finished:
            truncate_after(tmp, step)
            if (tmp / "dataset" / "episodes.bin").is_file():
                cfg = TrainConfig.from_dict(config)
                spec = get_maze(cfg.maze)
                recorder = TrajectoryRecorder(tmp / "dataset", maze=spec.name, seed=cfg.seed, horizon=spec.horizon)
                recorder.truncate_after(step)
                recorder.close()
        if rows_only:
            shutil.copy2(dest / CHECKPOINTS[0], tmp / CHECKPOINTS[0])
        if dest.exists():  # the old copy moved aside first, so a failure leaves one of the two
            old = dest.parent / f".{dest.name}.replaced"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        else:
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    palette = config.get("pidcrl", {}).get("checkpoint") if config.get("curriculum") == "pidcrl" else None
    has = (dest / CHECKPOINTS[0]).is_file()
    return {"step": step, "finished": finished, "checkpoint": has,
            "resumes_at": (kept_checkpoint[0] if rows_only else step) if has else None, "palette": palette or None}


def _same_run(kept: Path, config: dict) -> bool:
    """Whether ``kept`` is a copy of the run with ``config``: the same run as ``--resume`` takes it
    (:func:`_check_same_run`: equal but for the budget and other curricula's settings)."""
    try:
        _check_same_run(json.loads((kept / "config.json").read_text()), config, kept)
    except (OSError, ValueError):  # ConfigError included: another run, or no readable config
        return False
    return True


def save_run(run_dir: Path, cfg: TrainConfig, parts: RunParts, step: int, counters: dict) -> None:
    """The whole run state to ``checkpoint.pt``, written atomically; the previous one is kept as
    ``checkpoint.prev.pt`` (the fallback if the newest is ever unreadable)."""
    path = run_dir / CHECKPOINTS[0]
    state = {"format": CHECKPOINT_FORMAT, "config": cfg.to_dict(), "step": step, "counters": dict(counters),
             **parts.state_dict()}
    if path.exists():
        os.replace(path, run_dir / CHECKPOINTS[1])
    save_checkpoint(path, state)
