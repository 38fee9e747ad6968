"""``pidcrl status``: where run directories stand, read from their files alone."""

import json
import shlex
import shutil
import socket
import subprocess
import sys

import pytest
import torch

from pidcrl.cli import main
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.run_state import LOCK, lock_holder
from pidcrl.status import find_run_dirs, run_status, status_table, statuses_of
from pidcrl.train import train

from test_sweep import TINY


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``done``: a finished 200-step run; ``left``: the same run as if stopped after its 200-step
    checkpoint with a 400-step budget; ``copy``: that one kept without its checkpoints."""
    root = tmp_path_factory.mktemp("runs")
    cfg = apply_overrides(TrainConfig(), [*TINY, "curriculum=none", "total_steps=200", "record=false"])
    train(cfg, root / "done", progress=False)
    shutil.copytree(root / "done", root / "left")
    (root / "left" / "summary.json").unlink()
    config = json.loads((root / "left" / "config.json").read_text())
    (root / "left" / "config.json").write_text(json.dumps({**config, "total_steps": 400}))
    shutil.copytree(root / "left", root / "copy", ignore=shutil.ignore_patterns("checkpoint*.pt"))
    return root


def test_status_of_finished_resumable_and_copied_runs(runs):
    done, left, copy = (run_status(runs / name) for name in ("done", "left", "copy"))
    assert (done.maze, done.curriculum, done.seed, done.bf16) == ("PointUMaze", "none", 0, False)
    assert (done.evaluated, done.budget, done.checkpoint) == (200, 200, 200)
    assert done.state == "finished (step budget)" and done.first_success is None and done.last_success == 0.0
    assert (left.evaluated, left.budget, left.checkpoint, left.stopped) == (200, 400, 200, None)
    assert left.state == "resumable from 0.2k"
    assert copy.checkpoint is None and copy.state == "unfinished, no checkpoint"
    assert find_run_dirs([runs]) == [runs / "copy", runs / "done", runs / "left"]


def test_the_printed_command_continues_the_run(runs, tmp_path, monkeypatch):
    shutil.copytree(runs / "left", tmp_path / "a run")
    monkeypatch.chdir(tmp_path)
    table = status_table([run_status(tmp_path / "a run")], relative_to=tmp_path)
    assert "| a run | PointUMaze | none | 0 | fp32 | 0.2k / 0.4k | resumable from 0.2k | - | 0.00 |" in table
    (command,) = [shlex.split(line) for line in table.splitlines() if line.startswith("    pidcrl train --resume")]
    assert command == ["pidcrl", "train", "--resume", "a run"]
    assert main([*command[1:], "--no-progress"]) == 0
    after = run_status(tmp_path / "a run")
    assert after.evaluated == 400 and after.state == "finished (step budget)" and not after.resumable
    assert "pidcrl train --resume" not in status_table([after])
    assert not (tmp_path / "a run" / LOCK).exists()  # the lock went with the run


def test_a_run_being_trained_is_shown_running_and_a_second_process_is_refused(runs, tmp_path):
    from test_reliability import snapshot

    shutil.copytree(runs / "left", tmp_path / "left")
    trainer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        (tmp_path / "left" / LOCK).write_text(json.dumps({"pid": trainer.pid, "host": socket.gethostname(),
                                                          "started": "2026-12-23 18:00:00 UTC"}))
        status = run_status(tmp_path / "left")
        assert status.state == f"running (pid {trainer.pid} on {socket.gethostname()}, last checkpoint 0.2k)"
        assert not status.resumable and "pidcrl train --resume" not in status_table([status])
        before = snapshot(tmp_path / "left")
        cfg = TrainConfig.load(tmp_path / "left" / "config.json")
        with pytest.raises(ConfigError, match=f"is being trained by process {trainer.pid} on .*wait for it or stop"):
            train(cfg, tmp_path / "left", resume=True, progress=False)
        assert snapshot(tmp_path / "left") == before
    finally:
        trainer.kill()
        trainer.wait()
    # the process has ended: its lock is stale, the run resumable, and a resume takes it over
    assert lock_holder(tmp_path / "left") is None and run_status(tmp_path / "left").resumable
    train(TrainConfig.load(tmp_path / "left" / "config.json"), tmp_path / "left", resume=True, progress=False)
    assert run_status(tmp_path / "left").state == "finished (step budget)"
    assert not (tmp_path / "left" / LOCK).exists()


def test_a_failed_start_leaves_no_directory_behind(tmp_path, monkeypatch):
    import pidcrl.train

    def fail(*args, **kwargs):
        assert (tmp_path / "new" / "seed0" / LOCK).is_file()  # held while the run is being built
        raise RuntimeError("the collector could not be built")

    monkeypatch.setattr(pidcrl.train, "make_run_collector", fail)
    cfg = apply_overrides(TrainConfig(), [*TINY, "curriculum=none"])
    with pytest.raises(RuntimeError, match="could not be built"):
        train(cfg, tmp_path / "new" / "seed0", progress=False)
    assert list(tmp_path.iterdir()) == []


_RACER = """
import contextlib, json, pathlib, sys, time
from pidcrl.config import ConfigError
from pidcrl.run_state import run_lock
sync, me, dirs = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3:]
(sync / f"ready.{me}").touch()
while not (sync / "go").exists():
    time.sleep(0.001)
held = {}
with contextlib.ExitStack() as stack:
    for d in dirs:
        try:
            stack.enter_context(run_lock(d))
            held[d] = True
        except ConfigError:
            held[d] = False
    (sync / f"result.{me}").write_text(json.dumps(held))
    while not (sync / "release").exists():
        time.sleep(0.01)
"""


def test_of_processes_started_at_once_exactly_one_holds_the_run(tmp_path):
    """Four processes released at the same instant on two directories, one without a lock and one
    with a lock left by an ended process: each directory is held by exactly one of them, and
    nothing is left behind once they end."""
    import time

    ended = subprocess.Popen([sys.executable, "-c", "pass"])
    ended.wait()
    fresh, stale, sync = tmp_path / "fresh", tmp_path / "stale", tmp_path / "sync"
    for d in (fresh, stale, sync):
        d.mkdir()
    (stale / LOCK).write_text(json.dumps({"pid": ended.pid, "host": socket.gethostname(), "started": "earlier"}))
    racers = [subprocess.Popen([sys.executable, "-c", _RACER, str(sync), str(i), str(fresh), str(stale)])
              for i in range(4)]
    try:
        deadline = time.monotonic() + 300
        while len(list(sync.glob("ready.*"))) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        (sync / "go").touch()
        while len(list(sync.glob("result.*"))) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        results = [json.loads(f.read_text()) for f in sync.glob("result.*")]
        assert len(results) == 4
        for d in (fresh, stale):
            assert sum(r[str(d)] for r in results) == 1, results
            holder = lock_holder(d)
            assert holder is not None and holder["pid"] in [r.pid for r in racers]
    finally:
        (sync / "release").touch()
        for r in racers:
            r.wait(timeout=60)
    assert [r.returncode for r in racers] == [0, 0, 0, 0]
    assert list(fresh.iterdir()) == [] and list(stale.iterdir()) == []  # no lock, no record file, nothing aside


def test_the_lock_where_the_file_system_has_no_hard_links(tmp_path, monkeypatch):
    import os

    from pidcrl.run_state import run_lock

    def no_links(*args, **kwargs):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    with run_lock(tmp_path / "run"):
        assert lock_holder(tmp_path / "run")["pid"] == os.getpid()
        assert [f.name for f in (tmp_path / "run").iterdir()] == [LOCK]
    assert list(tmp_path.iterdir()) == []
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        (tmp_path / "run").mkdir()
        (tmp_path / "run" / LOCK).write_text(json.dumps({"pid": other.pid, "host": socket.gethostname()}))
        with pytest.raises(ConfigError, match=f"being trained by process {other.pid}"):
            run_lock(tmp_path / "run").__enter__()
    finally:
        other.kill()
        other.wait()
    with run_lock(tmp_path / "run"):  # now stale: taken over
        assert lock_holder(tmp_path / "run")["pid"] == os.getpid()


def test_what_status_makes_of_damaged_extended_and_old_runs(runs, tmp_path):
    # a finished run extended with a larger budget: its old summary no longer says it is finished
    shutil.copytree(runs / "done", tmp_path / "extended")
    config = json.loads((tmp_path / "extended" / "config.json").read_text())
    (tmp_path / "extended" / "config.json").write_text(json.dumps({**config, "total_steps": 400}))
    assert run_status(tmp_path / "extended").state == "resumable from 0.2k"
    # a row cut short by a kill, and a torn newest checkpoint: the rows and checkpoint before them
    shutil.copytree(runs / "left", tmp_path / "torn")
    with open(tmp_path / "torn" / "eval.csv", "a") as f:
        f.write("300,0.")
    (tmp_path / "torn" / "checkpoint.pt").write_bytes(b"torn")
    torn = run_status(tmp_path / "torn")
    assert torn.evaluated == 200 and torn.checkpoint == 100 and torn.state == "resumable from 0.1k"
    # a checkpoint of a format this pidcrl does not resume
    shutil.copytree(runs / "copy", tmp_path / "old")
    torch.save({"format": "pidcrl-agent-1", "step": 200}, tmp_path / "old" / "checkpoint.pt")
    old = run_status(tmp_path / "old")
    assert "format 'pidcrl-agent-1', which this pidcrl does not resume" in old.state and not old.resumable
    # an unreadable configuration is one row, not the end of the table
    shutil.copytree(runs / "copy", tmp_path / "bad")
    (tmp_path / "bad" / "config.json").write_text("{\"maze\": ")
    table = status_table(statuses_of(find_run_dirs([tmp_path])), relative_to=tmp_path)
    assert "| bad | - | - | - | - | - | unreadable: " in table and "| torn | PointUMaze |" in table
    assert table.splitlines()[-1] == "    pidcrl train --resume torn"


def test_run_directories_in_natural_order_each_once(runs, tmp_path):
    for seed in (10, 2):
        shutil.copytree(runs / "copy", tmp_path / f"seed{seed}")
    assert find_run_dirs([tmp_path, tmp_path / "seed2"]) == [tmp_path / "seed2", tmp_path / "seed10"]


def test_first_success_and_the_bf16_warning(runs, tmp_path, monkeypatch):
    shutil.copytree(runs / "left", tmp_path / "left")
    rows = (tmp_path / "left" / "eval.csv").read_text().splitlines()
    header = rows[0].split(",")
    solved = [",".join("1.0" if name == "success_rate" else value
                       for name, value in zip(header, row.split(","), strict=True))
              for row in rows[2:]]  # every evaluation from the second on at success 1.0
    (tmp_path / "left" / "eval.csv").write_text("\n".join([rows[0], rows[1], *solved]) + "\n")
    config = json.loads((tmp_path / "left" / "config.json").read_text())
    config["agent"]["bf16"] = True
    (tmp_path / "left" / "config.json").write_text(json.dumps(config))
    status = run_status(tmp_path / "left")
    assert status.first_success == 200 and status.last_success == 1.0 and status.bf16
    import pidcrl.status

    monkeypatch.setattr(pidcrl.status, "cpu_has_bf16", lambda: False)
    assert "1 of the runs to continue is bf16" in status_table([status]) and "| bf16 |" in status_table([status])
    monkeypatch.setattr(pidcrl.status, "cpu_has_bf16", lambda: True)
    assert "in bf16" not in status_table([status])


def test_status_cli_and_its_refusals(runs, tmp_path, capsys):
    assert main(["status", str(runs / "done")]) == 0
    out = capsys.readouterr().out
    assert out.count("| PointUMaze |") == 1 and "finished (step budget)" in out
    assert main(["status", str(tmp_path / "nowhere")]) == 2
    assert "does not exist; name a run directory" in capsys.readouterr().err
    assert main(["status", str(tmp_path)]) == 2
    assert "holds no run directory (a folder with config.json and eval.csv)" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="holds no run \\(no config.json\\)"):
        run_status(tmp_path)
    (tmp_path / "config.json").write_text("{\"maze\": ")  # torn
    with pytest.raises(ConfigError, match="not a run configuration"):
        run_status(tmp_path)


@pytest.mark.parametrize("summary, budget, finished", [
    ({"steps": 400, "stopped": "step budget"}, 400, True),
    ({"steps": 200, "stopped": "step budget"}, 400, False),  # left from a shorter budget: being extended
    ({"steps": 150, "stopped": "solved: 5 consecutive evaluations at success 1.0"}, 400, True),
    ('{"steps": 40', 400, False),  # torn
    ("[1, 2]", 400, False),
    (None, 400, False),
])
def test_finished_summary_of_finished_extended_and_torn_summaries(tmp_path, summary, budget, finished):
    from pidcrl.run_state import finished_summary

    if summary is not None:
        (tmp_path / "summary.json").write_text(summary if isinstance(summary, str) else json.dumps(summary))
    assert (finished_summary(tmp_path, budget) is not None) == finished
