"""``pidcrl status``: where run directories stand, read from their files alone."""

import json
import shutil

import pytest

from pidcrl.cli import main
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.status import find_run_dirs, run_status, status_table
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


def test_the_printed_command_continues_the_run(runs, tmp_path, capsys):
    shutil.copytree(runs / "left", tmp_path / "left")
    table = status_table([run_status(tmp_path / "left")], relative_to=tmp_path)
    assert "| left | PointUMaze | none | 0 | fp32 | 0.2k / 0.4k | resumable from 0.2k | - | 0.00 |" in table
    (command,) = [line.split() for line in table.splitlines() if line.startswith("    pidcrl train --resume")]
    assert main([*command[1:-1], str(tmp_path / command[-1]), "--no-progress"]) == 0
    after = run_status(tmp_path / "left")
    assert after.evaluated == 400 and after.state == "finished (step budget)"
    assert "pidcrl train --resume" not in status_table([after])


def test_first_success_and_the_bf16_warning(runs, tmp_path, monkeypatch):
    shutil.copytree(runs / "left", tmp_path / "left")
    rows = (tmp_path / "left" / "eval.csv").read_text().splitlines()
    header = rows[0].split(",")
    solved = [",".join("1.0" if name == "success_rate" else value for name, value in zip(header, row.split(",")))
              for row in rows[2:]]  # every evaluation from the second on at success 1.0
    (tmp_path / "left" / "eval.csv").write_text("\n".join([rows[0], rows[1], *solved]) + "\n")
    config = json.loads((tmp_path / "left" / "config.json").read_text())
    config["agent"]["bf16"] = True
    (tmp_path / "left" / "config.json").write_text(json.dumps(config))
    status = run_status(tmp_path / "left")
    assert status.first_success == 200 and status.last_success == 1.0 and status.bf16
    import pidcrl.status

    monkeypatch.setattr(pidcrl.status, "cpu_has_bf16", lambda: False)
    assert "1 of these runs is in bf16" in status_table([status]) and "| bf16 |" in status_table([status])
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
