"""Sweeps: a grid of (maze, method, seed) runs spread over worker processes, or over Ray.

Each job is an ordinary run directory written by :func:`pidcrl.train.train`, so it is resumable
and ``pidcrl report`` reads it. A job whose directory already holds a finished run is skipped;
one with a checkpoint continues from it. Two executors share one scheduling loop
(:func:`run_sweep`): both hand back ``concurrent.futures.Future`` objects, the loop waits on
them and resubmits a job whose worker died (it then resumes from its last checkpoint):

* :class:`LocalPool` (default): ``concurrent.futures.ProcessPoolExecutor`` with ``spawn``
  workers, one torch thread each. A killed worker breaks the whole pool (the standard library
  ends every worker of it); the loop starts a fresh pool and resubmits every job that was
  running or waiting.
* :class:`RayPool` (``pip install 'pidcrl[ray]'``): one Ray task per job with its CPU and GPU
  requests, on a local Ray or a cluster (``address``); Ray itself retries a task whose worker
  died (``max_retries``), and the retried task resumes from the checkpoint.

The grid comes from the command line (``pidcrl sweep --maze ... --method ... --seed ...``) or
from a TOML file (:func:`load_grid`)::

    mazes = ["PointUMaze", "PointNMaze"]
    seeds = [0, 1, 2]
    steps = 40000                  # optional: total_steps of every job
    set = ["num_threads=1"]        # optional: overrides of every job
    [methods]                      # label -> overrides (a registered curriculum name alone also works)
    pidcrl = ["curriculum=pidcrl"]
    pidcrl-q = ["curriculum=pidcrl", "pidcrl.selector=q"]
    outpace = ["curriculum=outpace"]
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import sys
import tomllib
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

from pidcrl.config import TrainConfig
from pidcrl.overrides import ConfigError, apply_overrides

__all__ = ["SweepJob", "SweepResult", "LocalPool", "RayPool", "make_sweep_jobs", "load_grid", "run_sweep",
           "job_status", "default_workers"]


@dataclass(frozen=True)
class SweepJob:
    """One run of a sweep.

    Attributes:
        config: the run's :class:`~pidcrl.config.TrainConfig` as a dict (picklable, JSON-able).
        run_dir: its run directory.
        label: the method's label (the report's group).
    """

    config: dict
    run_dir: str
    label: str

    @property
    def name(self) -> str:
        c = self.config
        return f"{c['maze']}/{self.label}/seed{c['seed']}"


@dataclass
class SweepResult:
    """What a sweep did: the jobs it ran, skipped (finished before) and that failed (with why),
    and the reports it wrote."""

    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    retried: dict[str, int] = field(default_factory=dict)
    reports: list[Path] = field(default_factory=list)


def default_workers() -> int:
    """The cores this process may use (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def make_sweep_jobs(*, mazes: Sequence[str], methods: dict[str, Sequence[str]], seeds: Sequence[int],
                    out: str | Path, overrides: Sequence[str] = (), base: TrainConfig | None = None
                    ) -> list[SweepJob]:
    """The grid's jobs, every config checked before any job starts.

    Args:
        mazes: registered maze names.
        methods: label -> overrides of that method (``["curriculum=pidcrl", "pidcrl.selector=q"]``).
        seeds: seeds of every (maze, method).
        out: root folder; a job's run directory is ``<out>/<maze>/<label>/seed<seed>``.
        overrides: applied to every job before its method's (e.g. ``total_steps=40000``).
        base: the config the overrides start from (default: :class:`TrainConfig`'s defaults).

    Raises:
        ConfigError: an empty grid, or a bad config (naming the job).
    """
    if not (mazes and methods and seeds):
        raise ConfigError("a sweep needs at least one maze, one method and one seed: set --maze, --method and --seed "
                          "(or mazes, methods and seeds in the grid file)")
    base = base or TrainConfig()
    jobs = []
    for maze in mazes:
        for label, method in methods.items():
            for seed in seeds:
                try:
                    cfg = apply_overrides(TrainConfig.from_dict(base.to_dict()),
                                          [f"maze={maze}", *overrides, *method, f"seed={seed}"]).validate()
                except ConfigError as err:
                    raise ConfigError(f"sweep job {maze}/{label}/seed{seed}: {err}") from None
                jobs.append(SweepJob(cfg.to_dict(), str(Path(out) / maze / label / f"seed{seed}"), label))
    return jobs


def load_grid(path: str | Path) -> dict:
    """A sweep grid from a TOML file (the module docstring's format): ``mazes``, ``methods``
    (label -> overrides; a list of curriculum names is read as ``{name: ["curriculum=name"]}``),
    ``seeds`` and, optionally, ``steps`` and ``set``. Returns the keyword arguments of
    :func:`make_sweep_jobs` (without ``out``)."""
    path = Path(path)
    try:
        grid = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"cannot read the sweep grid {path}: {err}") from None
    unknown = set(grid) - {"mazes", "methods", "seeds", "steps", "set"}
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(sorted(unknown))} in {path}; known: mazes, methods, seeds, "
                          "steps, set")
    methods = grid.get("methods", {})
    if isinstance(methods, list):
        methods = {name: [f"curriculum={name}"] for name in methods}
    overrides = list(grid.get("set", []))
    if "steps" in grid:
        overrides.append(f"total_steps={grid['steps']}")
    return {"mazes": list(grid.get("mazes", [])), "methods": {k: list(v) for k, v in methods.items()},
            "seeds": list(grid.get("seeds", [])), "overrides": overrides}


def job_status(job: SweepJob) -> str:
    """``"done"`` (its directory holds this run finished at the job's budget, or ended solved),
    ``"resume"`` (this run with a checkpoint), ``"restart"`` (this run, stopped before its first
    checkpoint: nothing to keep), ``"new"`` (no run there) or ``"other"`` (another run: its
    ``config.json`` differs from the job's in more than ``total_steps``)."""
    from pidcrl.run_state import finished_summary, has_checkpoint

    run_dir = Path(job.run_dir)
    if not (run_dir / "config.json").is_file():
        return "new"
    try:
        theirs = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text())).to_dict()
    except (ValueError, ConfigError):
        return "other"
    if {**theirs, "total_steps": 0} != {**job.config, "total_steps": 0}:
        return "other"
    if finished_summary(run_dir, job.config["total_steps"]) is not None:
        return "done"
    return "resume" if has_checkpoint(run_dir) else "restart"


def run_job(job: SweepJob) -> dict:
    """Runs (or continues) one job in this process; returns its ``summary.json``. The worker
    function of both executors: its output goes to ``<out>/<maze>/<label>/seed<n>.log``.

    Raises:
        ConfigError: the job's directory holds another run.
    """
    import torch

    from pidcrl.train import train

    torch.set_num_threads(1)
    run_dir = Path(job.run_dir)
    status = job_status(job)
    if status == "other":
        raise ConfigError(f"{run_dir} holds another run (its config.json differs from the job's); move it away or "
                          "give the sweep another --out")
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    cfg = TrainConfig.from_dict(job.config)
    with _output_to(run_dir.parent / f"{run_dir.name}.log"):
        train(cfg, run_dir, resume=status == "resume", overwrite=status == "restart", progress=False)
    return json.loads((run_dir / "summary.json").read_text())


@contextlib.contextmanager
def _output_to(path: Path):
    """Sends this process's stdout and stderr (file descriptors 1 and 2, so that C libraries and
    loggers follow) to ``path`` while the block runs."""
    sys.stdout.flush(), sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with path.open("a") as log:
        os.dup2(log.fileno(), 1), os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush(), sys.stderr.flush()
            os.dup2(saved[0], 1), os.dup2(saved[1], 2)
            os.close(saved[0]), os.close(saved[1])


class LocalPool:
    """``workers`` spawn processes on this machine, one torch thread each.

    Args:
        workers: worker processes (default: the cores this process may use).
        retries: how many times a job whose worker died is started again (from its checkpoint).
    """

    def __init__(self, *, workers: int | None = None, retries: int = 2):
        self.workers = default_workers() if workers is None else workers
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        self.retries = retries
        self.generation = 0
        self._pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        # OMP_NUM_THREADS=1 before torch is imported in the worker
        return ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker)

    def submit(self, job: SweepJob) -> Future:
        fut = self._pool.submit(run_job, job)
        fut.generation = self.generation
        return fut

    def died(self, err: BaseException) -> bool:
        """Whether ``err`` says the job's worker died (rather than the job failing)."""
        return isinstance(err, BrokenProcessPool)

    def recover(self, fut: Future) -> bool:
        """After a worker died: a fresh pool (once per broken pool); whether to resubmit here."""
        if fut.generation == self.generation:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self.generation += 1
            self._pool = self._start()
        return True

    def shutdown(self) -> None:
        self._pool.shutdown()


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")


class RayPool:
    """One Ray task per job, on a local Ray (``address=None``) or the cluster at ``address``
    (``"auto"``, ``"ray://host:10001"``).

    Args:
        address: passed to ``ray.init``.
        cpus_per_job: the CPUs each task requests (its torch threads).
        gpus_per_job: the GPUs each task requests (fractions share one GPU), for jobs with
            ``device=cuda``.
        retries: Ray's ``max_retries`` of a task whose worker died; the retried task resumes.
    """

    def __init__(self, *, address: str | None = None, cpus_per_job: float = 1, gpus_per_job: float = 0,
                 retries: int = 2):
        try:
            import ray
        except ImportError:
            raise ConfigError("the Ray executor needs Ray: pip install 'pidcrl[ray]' (or run without --ray to use "
                              "the local pool)") from None
        self.ray = ray
        self._started = not ray.is_initialized()  # a Ray this pool starts, it stops (shutdown)
        if self._started:
            # Ray starts its workers at nice 15 (to keep the driver responsive): beside any other
            # load (a second sweep, a run started by hand) a job then ran 10-30x slower here
            # (docs/benchmarks.md section 9). A sweep's workers are its work: nice 0, unless set.
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"OMP_NUM_THREADS": str(max(1, int(cpus_per_job))),
                                               "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}})
        self.retries = retries
        self._task = ray.remote(run_job).options(num_cpus=cpus_per_job, num_gpus=gpus_per_job,
                                                 max_retries=retries, retry_exceptions=False)

    def submit(self, job: SweepJob) -> Future:
        return self._task.remote(job).future()

    def died(self, err: BaseException) -> bool:
        # Ray has already retried the task max_retries times when this reaches the loop
        return False

    def recover(self, fut: Future) -> bool:
        return False

    def shutdown(self) -> None:
        # the Ray this pool initialised: a local one stops with its workers, a cluster is only
        # disconnected from; a Ray the caller had initialised is left as it was
        if self._started and self.ray.is_initialized():
            self.ray.shutdown()


def run_sweep(jobs: Iterable[SweepJob], *, executor: LocalPool | RayPool | None = None, report: bool = True,
              progress: bool = True) -> SweepResult:
    """Runs the jobs not finished yet on ``executor`` (default: a :class:`LocalPool`), then,
    with ``report``, ``pidcrl report`` over each maze's methods (``<out>/<maze>/report``).

    A job that fails (a diverged run, say) is recorded in the result and the others go on; a job
    whose worker died is started again from its checkpoint, at most ``executor.retries`` times.
    """
    from tqdm.auto import tqdm

    jobs = list(jobs)
    result = SweepResult()
    todo = []
    for job in jobs:
        if job_status(job) == "done":
            result.skipped.append(job.name)
        else:
            todo.append(job)
    if todo:
        executor = executor or LocalPool()
        bar = tqdm(total=len(todo), disable=not progress, unit="run", desc="sweep")
        try:
            pending = {executor.submit(job): job for job in todo}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    job = pending.pop(fut)
                    try:
                        fut.result()
                    except Exception as err:  # noqa: BLE001  (one job's failure must not end the sweep)
                        tries = result.retried.get(job.name, 0)
                        if executor.died(err) and tries < executor.retries and executor.recover(fut):
                            result.retried[job.name] = tries + 1
                            pending[executor.submit(job)] = job
                            continue
                        result.failed[job.name] = f"{type(err).__name__}: {err}"
                    else:
                        result.ran.append(job.name)
                    bar.update(1)
        finally:
            bar.close()
            executor.shutdown()
    elif executor is not None:  # nothing to run: a pool made for the sweep is let go all the same
        executor.shutdown()
    if report:
        result.reports = _reports(jobs)
    return result


def _reports(jobs: Sequence[SweepJob]) -> list[Path]:
    """``pidcrl report`` of each maze's methods, in ``<out>/<maze>/report``."""
    from pidcrl.report import write_report

    by_maze: dict[Path, dict[str, Path]] = {}
    for job in jobs:
        method_dir = Path(job.run_dir).parent
        if any(method_dir.glob("seed*/eval.csv")):
            by_maze.setdefault(method_dir.parent, {})[job.label] = method_dir
    return [write_report(groups, root / "report", title=f"{root.name}: sweep") for root, groups in by_maze.items()]
