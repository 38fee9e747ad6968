"""Sweeps (``pidcrl.sweep``): the grid, the local pool, a worker killed mid-sweep, and Ray."""

import importlib.util
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from pidcrl.config import ConfigError, TrainConfig
from pidcrl.sweep import LocalPool, SweepJob, job_status, load_grid, make_sweep_jobs, run_sweep
from pidcrl.train import train

# a few hundred steps of a small agent, checkpointed every 100 steps (see tests/test_reliability.py)
TINY = ["eval_every=100", "eval_episodes=2", "agent.init_random_frames=100", "agent.hidden=32,32",
        "agent.batch_size=32", "agent.buffer_size=500", "aim.every_frames=100", "aim.updates=2", "aim.batch_size=32",
        "aim.buffer_size=300", "checkpoint_every=100", "num_threads=1"]
METHODS = {"none": ["curriculum=none"], "outpace": ["curriculum=outpace", "outpace.refresh_every=2"]}


def curve(run_dir) -> list[str]:
    """``eval.csv`` without the wall-time column, and ``curriculum.csv``: what equal runs share."""
    run_dir = Path(run_dir)
    evals = [line.rsplit(",", 1)[0] for line in (run_dir / "eval.csv").read_text().splitlines()]
    return evals + (run_dir / "curriculum.csv").read_text().splitlines()


def uninterrupted(job: SweepJob, folder: Path) -> list[str]:
    """The job's curve from an ordinary run in this process."""
    out = folder / job.name
    train(TrainConfig.from_dict(job.config), out, progress=False)
    return curve(out)


def test_jobs_of_a_grid(tmp_path):
    jobs = make_sweep_jobs(mazes=["PointUMaze", "PointNMaze"], methods=METHODS, seeds=[0, 3], out=tmp_path,
                           overrides=["total_steps=300", *TINY])
    assert len(jobs) == 8
    assert [j.name for j in jobs[:4]] == ["PointUMaze/none/seed0", "PointUMaze/none/seed3",
                                          "PointUMaze/outpace/seed0", "PointUMaze/outpace/seed3"]
    job = jobs[6]
    assert Path(job.run_dir) == tmp_path / "PointNMaze" / "outpace" / "seed0"
    assert (job.config["maze"], job.config["curriculum"], job.config["seed"]) == ("PointNMaze", "outpace", 0)
    assert job.config["outpace"]["refresh_every"] == 2 and job.config["total_steps"] == 300
    assert job_status(job) == "new"
    # a bad value names the job and the key; an empty grid names what is missing
    with pytest.raises(ConfigError, match=r"PointUMaze/outpace/seed0: .*agent\.lr"):
        make_sweep_jobs(mazes=["PointUMaze"], methods={"outpace": ["curriculum=outpace", "agent.lr=-1"]}, seeds=[0],
                        out=tmp_path)
    with pytest.raises(ConfigError, match="--seed"):
        make_sweep_jobs(mazes=["PointUMaze"], methods=METHODS, seeds=[], out=tmp_path)


def test_grid_file(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text('mazes = ["PointUMaze"]\nseeds = [0, 1]\nsteps = 500\nset = ["num_threads=1"]\n'
                    '[methods]\npidcrl-q = ["curriculum=pidcrl", "pidcrl.selector=q"]\n')
    g = load_grid(grid)
    assert g == {"mazes": ["PointUMaze"], "methods": {"pidcrl-q": ["curriculum=pidcrl", "pidcrl.selector=q"]},
                 "seeds": [0, 1], "overrides": ["num_threads=1", "total_steps=500"]}
    jobs = make_sweep_jobs(out=tmp_path / "out", **g)
    assert [j.config["pidcrl"]["selector"] for j in jobs] == ["q", "q"]
    grid.write_text('mazes = ["PointUMaze"]\nmethods = ["outpace", "none"]\nseeds = [2]\n')
    assert load_grid(grid)["methods"] == {"outpace": ["curriculum=outpace"], "none": ["curriculum=none"]}
    grid.write_text('mazes = ["PointUMaze"]\nseed = [2]\n')
    with pytest.raises(ConfigError, match="unknown key.*seed"):
        load_grid(grid)


def test_local_pool_runs_the_grid_skips_finished_jobs_and_reports(tmp_path):
    # two mazes x two methods: a report per maze; a grid over seeds is tested above
    jobs = make_sweep_jobs(mazes=["PointUMaze", "PointNMaze"], methods=METHODS, seeds=[0], out=tmp_path / "sweep",
                           overrides=["total_steps=300", *TINY])
    result = run_sweep(jobs, executor=LocalPool(workers=2), progress=False)
    assert sorted(result.ran) == sorted(j.name for j in jobs) and not result.failed and not result.skipped
    for job in jobs:
        assert job_status(job) == "done"
        assert len(curve(job.run_dir)) > 3
        assert (Path(job.run_dir).parent / "seed0.log").is_file()
    # each job is the run train() gives in this process
    assert curve(jobs[-1].run_dir) == uninterrupted(jobs[-1], tmp_path / "direct")
    assert sorted(p.parent.parent.name for p in result.reports) == ["PointNMaze", "PointUMaze"]
    assert "outpace" in (tmp_path / "sweep" / "PointUMaze" / "report" / "report.md").read_text()
    # a second call finds every run finished and runs nothing
    again = run_sweep(jobs, executor=LocalPool(workers=2), report=False, progress=False)
    assert not again.ran and sorted(again.skipped) == sorted(result.ran)


def _pool_workers() -> list[int]:
    """This process's ``ProcessPoolExecutor`` workers (spawned children, not the resource tracker)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmd = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == os.getpid() and b"spawn_main" in cmd:
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the pool's workers through /proc")
def test_a_killed_worker_ends_with_every_job_finished_as_if_uninterrupted(tmp_path):
    jobs = make_sweep_jobs(mazes=["PointUMaze"], methods={"outpace": METHODS["outpace"]}, seeds=[0, 1],
                           out=tmp_path / "sweep", overrides=["total_steps=400", *TINY])
    killed = []

    def kill_one_mid_run():
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            running = [j for j in jobs if (Path(j.run_dir) / "checkpoint.pt").exists()
                       and not (Path(j.run_dir) / "summary.json").exists()]
            workers = _pool_workers()
            if running and workers:
                os.kill(workers[0], signal.SIGKILL)
                killed.append(workers[0])
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_mid_run)
    killer.start()
    result = run_sweep(jobs, executor=LocalPool(workers=2, retries=2), report=False, progress=False)
    killer.join()
    assert killed, "no worker was killed mid-run"
    assert result.retried and not result.failed
    assert sorted(result.ran) == sorted(j.name for j in jobs)
    for job in jobs:
        assert curve(job.run_dir) == uninterrupted(job, tmp_path / "direct")


def test_a_failing_job_is_reported_and_the_others_finish(tmp_path):
    good, bad = make_sweep_jobs(mazes=["PointUMaze"], methods={"none": METHODS["none"]}, seeds=[0, 1],
                                out=tmp_path, overrides=["total_steps=200", *TINY])
    other = TrainConfig.from_dict({**bad.config, "curriculum": "outpace"})
    Path(bad.run_dir).mkdir(parents=True)
    other.save(Path(bad.run_dir) / "config.json")  # the directory holds another run
    assert job_status(bad) == "other"
    result = run_sweep([good, bad], executor=LocalPool(workers=1), report=False, progress=False)
    assert result.ran == [good.name] and list(result.failed) == [bad.name]
    assert "holds another run" in result.failed[bad.name]
    assert TrainConfig.load(Path(bad.run_dir) / "config.json") == other  # left as it was


def test_a_run_stopped_before_its_first_checkpoint_starts_again(tmp_path):
    (job,) = make_sweep_jobs(mazes=["PointUMaze"], methods={"none": METHODS["none"]}, seeds=[0], out=tmp_path,
                             overrides=["total_steps=200", *TINY])
    Path(job.run_dir).mkdir(parents=True)
    TrainConfig.from_dict(job.config).save(Path(job.run_dir) / "config.json")
    (Path(job.run_dir) / "eval.csv").write_text("step,success_rate\n")  # torn, no checkpoint
    assert job_status(job) == "restart"
    result = run_sweep([job], executor=LocalPool(workers=1), report=False, progress=False)
    assert result.ran == [job.name] and job_status(job) == "done"
    assert curve(job.run_dir) == uninterrupted(job, tmp_path / "direct")


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray is an extra: pip install 'pidcrl[ray]'")
def test_ray_runs_the_same_jobs(tmp_path):
    from pidcrl.sweep import RayPool

    jobs = make_sweep_jobs(mazes=["PointUMaze"], methods=METHODS, seeds=[0], out=tmp_path / "ray",
                           overrides=["total_steps=300", *TINY])
    import ray

    result = run_sweep(jobs, executor=RayPool(), progress=False)
    assert sorted(result.ran) == sorted(j.name for j in jobs) and not result.failed
    assert not ray.is_initialized()  # the Ray the pool started has stopped with the sweep
    for job in jobs:
        assert curve(job.run_dir) == uninterrupted(job, tmp_path / "direct")


def test_recipe_sweep_phase_files_runs_like_the_rl_phases(tmp_path, capsys):
    from pidcrl.palette import PaletteConfig
    from pidcrl.recipe import Recipe, run_recipe

    recipe = Recipe(rl=TrainConfig(maze="PointUMaze"), palette=PaletteConfig())
    argv = ["sweep", "--methods", "none", "outpace", "--seed", "0", "1", "--steps", "200", "--out", str(tmp_path),
            "--workers", "2", "--no-progress"] + [a for o in [*TINY, *METHODS["outpace"][1:]] for a in ("--set", o)]
    written = run_recipe(recipe, argv)
    for method in ("none", "outpace"):
        for seed in (0, 1):
            run = tmp_path / method / f"seed{seed}"
            assert TrainConfig.load(run / "config.json").curriculum == method and (run / "summary.json").is_file()
    assert written[-1] == tmp_path / "report" / "report.md" and written[-1].is_file()
    run_recipe(recipe, argv)  # again: every run is finished, nothing runs
    assert "0 ran, 4 already finished" in capsys.readouterr().out
