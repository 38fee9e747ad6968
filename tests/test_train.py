import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pidcrl.checkpoint import CheckpointError, load_checkpoint
from pidcrl.cli import main
from pidcrl.recipe import Recipe, run_recipe
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.dataset import load_trajectories
from pidcrl.agent import make_sac_agent
from pidcrl.envs.torchrl_env import make_env
from pidcrl.evaluation import evaluate
from pidcrl.mazes import get_maze
from pidcrl.train import EVAL_COLUMNS, train

TINY = ["total_steps=400", "eval_every=200", "eval_episodes=2", "agent.init_random_frames=200",
        "agent.hidden=32,32", "agent.batch_size=32", "agent.buffer_size=1000", "aim.every_frames=100",
        "aim.batch_size=64", "aim.buffer_size=500", "checkpoint_every=200", "num_threads=1"]


def tiny_config(*extra) -> TrainConfig:
    return apply_overrides(TrainConfig(), TINY + list(extra))


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_tiny_training_run_writes_a_run_directory(tmp_path):
    eval_csv = train(tiny_config(), tmp_path / "run", progress=False)
    rows = _rows(eval_csv)
    assert [r["step"] for r in rows] == ["200", "400"]
    assert list(rows[0]) == EVAL_COLUMNS
    # each row is the evaluation of the policy of its step (the checkpoints at 200 and 400), on an
    # eval env built and advanced as the run's, and the training episode's success at that step
    spec, cfg = get_maze("PointUMaze"), tiny_config()
    eval_env = make_env(spec, num_envs=cfg.eval_episodes, continuing_task=False, seed=cfg.seed + 10_000)
    reached = {r["step"]: float(r["reached"]) for r in _rows(tmp_path / "run" / "curriculum.csv")}
    for row, name in zip(rows, ("checkpoint.prev.pt", "checkpoint.pt"), strict=True):
        agent = make_sac_agent(make_env(spec), spec, cfg.agent)
        agent.loss.load_state_dict(load_checkpoint(tmp_path / "run" / name)["sac_loss"])
        expected = evaluate(eval_env, agent.policy, max_steps=spec.horizon)
        for key, value in expected.items():
            assert float(row[key]) == pytest.approx(value, rel=1e-6, abs=1e-6), (row["step"], key)
        assert float(row["train_success"]) == reached[row["step"]]
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["agent"]["hidden"] == [32, 32]
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["step"] == 400 and "sac_loss" in ckpt and "aim_loss" in ckpt
    assert (tmp_path / "run" / "logs" / "scalars" / "eval" / "success_rate.csv").exists()
    assert (tmp_path / "run" / "success.png").read_bytes()[:4] == b"\x89PNG"


def test_same_seed_same_curve(tmp_path):
    a = _rows(train(tiny_config(), tmp_path / "a", progress=False))
    b = _rows(train(tiny_config(), tmp_path / "b", progress=False))
    drop = lambda rows: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]  # noqa: E731
    assert drop(a) == drop(b)


def test_run_dir_is_not_overwritten_by_accident(tmp_path):
    train(tiny_config(), tmp_path / "run", progress=False)
    before = (tmp_path / "run" / "eval.csv").read_bytes()
    with pytest.raises(ConfigError, match="already holds a run.*--overwrite"):
        train(tiny_config(), tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "eval.csv").read_bytes() == before


def test_overrides_and_errors():
    cfg = apply_overrides(TrainConfig(), ["agent.hidden=512,512,512", "seed=3", "total_steps=1e4"])
    assert cfg.agent.hidden == (512, 512, 512) and cfg.seed == 3 and cfg.total_steps == 10_000
    with pytest.raises(ConfigError, match="Did you mean 'agent.batch_size'"):
        apply_overrides(TrainConfig(), ["agent.batchsize=3"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(TrainConfig(), ["seed"])
    with pytest.raises(ConfigError, match="total_steps must be an integer >= 1"):
        apply_overrides(TrainConfig(), ["total_steps=-5"]).validate()
    with pytest.raises(ConfigError, match="unknown maze 'PointXMaze'"):
        TrainConfig(maze="PointXMaze").validate()
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_truncated_checkpoint_is_reported(tmp_path):
    path = tmp_path / "ckpt.pt"
    torch.save({"a": torch.zeros(1000)}, path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


TINY_PALETTE = ["steps=20", "resolution=16", "unet.base_channels=8", "unet.channel_mult=1,2", "unet.groups=4",
                "unet.attention_heads=2", "batch_size=4", "schedule.num_timesteps=20", "schedule.beta_start=0.005",
                "schedule.beta_end=0.4", "sampling.steps=2", "checkpoint_every=10", "num_threads=1", "bf16=false",
                "sampling.bf16=false"]


def recipe_argv(phase, root, *extra):
    argv = [phase, "--steps", "300", "--out", str(root), "--no-progress", "--set", "outpace.refresh_every=2"]
    for item in TINY[1:]:
        argv += ["--set", item]
    for item in TINY_PALETTE:
        argv += ["--palette-set", item]
    return argv + list(extra)


def test_recipe_pipeline_end_to_end(tmp_path, capsys):
    sys.path.insert(0, str(Path(__file__).parents[1] / "recipes"))
    import point_umaze

    assert point_umaze.RECIPE.maze == "PointUMaze"
    root = tmp_path / "r"
    written = run_recipe(point_umaze.RECIPE, recipe_argv("pipeline", root, "--set", "pidcrl.k=2"))
    teacher = root / "teacher" / "seed0"
    data = load_trajectories(teacher / "dataset")
    assert data.batch_size == (3,) and data["positions"].shape == (3, 101, 2)
    # episode i's "next goal" is the goal episode i + 1 was given
    torch.testing.assert_close(data["next_goal"][:-1], data["goal"][1:])
    goals = _rows(teacher / "curriculum.csv")
    assert [float(g["goal_x"]) for g in goals] == pytest.approx(data["goal"][:, 0].tolist(), abs=1e-4)
    assert (root / "palette" / "palette.pt").exists()
    run = root / "pidcrl-average" / "seed0"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["curriculum"] == "pidcrl" and cfg["pidcrl"]["checkpoint"] == str(root / "palette" / "palette.pt")
    assert len(_rows(run / "eval.csv")) == 1 and (run / "curriculum.png").exists()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["curriculum_stats"]["calls"] == 3
    assert (root / "report" / "report.md").exists() and written[-1] == root / "report" / "report.md"
    # a second pipeline call skips every finished phase and changes nothing
    before = (run / "eval.csv").read_bytes(), (root / "palette" / "palette.pt").read_bytes()
    run_recipe(point_umaze.RECIPE, recipe_argv("pipeline", root, "--set", "pidcrl.k=2"))
    assert ((run / "eval.csv").read_bytes(), (root / "palette" / "palette.pt").read_bytes()) == before
    # single phases: a baseline, and a refusal to overwrite
    (eval_csv,) = run_recipe(point_umaze.RECIPE, recipe_argv("none", root, "--seed", "1"))
    assert json.loads((root / "none" / "seed1" / "config.json").read_text())["curriculum"] == "none"
    with pytest.raises(SystemExit):
        run_recipe(point_umaze.RECIPE, recipe_argv("none", root, "--seed", "1"))
    assert "already holds a run" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["point_nmaze", "point_spiralmaze"])
def test_every_maze_recipe_runs_pidcrl_out_of_the_box_with_its_shipped_model(tmp_path, name):
    import importlib

    from pidcrl.curricula import shipped_checkpoint

    sys.path.insert(0, str(Path(__file__).parents[1] / "recipes"))
    recipe = importlib.import_module(name).RECIPE
    (eval_csv,) = run_recipe(recipe, recipe_argv("pidcrl", tmp_path, "--set", "pidcrl.k=2"))
    run = eval_csv.parent
    assert json.loads((run / "config.json").read_text())["pidcrl"]["checkpoint"] == ""  # the shipped one
    assert shipped_checkpoint(get_maze(recipe.maze)).is_file()
    assert json.loads((run / "summary.json").read_text())["curriculum_stats"]["calls"] >= 2


def test_recipe_runs_every_registered_curriculum_as_a_phase_or_with_set_curriculum(tmp_path):
    sys.path.insert(0, str(Path(__file__).parents[1] / "recipes"))
    import point_umaze

    root = tmp_path / "r"
    run_recipe(point_umaze.RECIPE, recipe_argv("hgg", root, "--set", "hgg.episodes=2"))
    assert json.loads((root / "hgg" / "seed0" / "config.json").read_text())["curriculum"] == "hgg"
    # --set curriculum=NAME on another RL phase runs NAME and files it under NAME
    run_recipe(point_umaze.RECIPE, recipe_argv("none", root, "--set", "curriculum=alp_gmm"))
    assert json.loads((root / "alp_gmm" / "seed0" / "config.json").read_text())["curriculum"] == "alp_gmm"
    assert not (root / "none").exists()
    run_recipe(point_umaze.RECIPE, recipe_argv("report", root))
    report = (root / "report" / "report.md").read_text()
    assert "| hgg |" in report and "| alp_gmm |" in report and (root / "report" / "goals_hgg.png").exists()


def test_recipe_phase_errors(tmp_path, capsys, unshipped_maze):
    sys.path.insert(0, str(Path(__file__).parents[1] / "recipes"))
    import point_nmaze

    with pytest.raises(SystemExit):
        run_recipe(point_nmaze.RECIPE, recipe_argv("palette", tmp_path))
    assert "run the `teacher` phase first" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a maze pidcrl ships no Palette checkpoint for
        run_recipe(Recipe(rl=TrainConfig(maze=unshipped_maze.name)), recipe_argv("pidcrl", tmp_path))
    assert "ships no Palette checkpoint for MediumTest" in capsys.readouterr().err


def test_cli_reports_bad_input(capsys):
    assert main(["train", "--maze", "PointUmaze", "--steps", "10"]) == 2
    assert "Did you mean 'PointUMaze'" in capsys.readouterr().err
    assert main(["mazes"]) == 0
    assert "PointSpiralMaze" in capsys.readouterr().out


def test_cli_render(tmp_path):
    out = tmp_path / "u.png"
    assert main(["render", "PointUMaze", "--out", str(out), "--width", "64"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_console_script_is_installed():
    res = subprocess.run([sys.executable, "-m", "pidcrl.cli", "mazes"], capture_output=True, text=True, check=True)
    assert "PointUMaze" in res.stdout


def test_stop_after_solved_ends_the_run_and_says_why(tmp_path, monkeypatch):
    import pidcrl.train as train_mod

    rates = iter([1.0, 0.0, 1.0, 1.0, 1.0, 1.0])  # a streak of 1, broken, then 2 in a row ends it
    real = train_mod.evaluate

    def scripted(*args, **kwargs):
        return {**real(*args, **kwargs), "success_rate": next(rates)}

    monkeypatch.setattr(train_mod, "evaluate", scripted)
    cfg = tiny_config("total_steps=1200", "eval_every=100", "stop_after_solved=2", "checkpoint_every=0")
    rows = _rows(train(cfg, tmp_path / "run", progress=False))
    assert [r["success_rate"] for r in rows] == ["1.0", "0.0", "1.0", "1.0"]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["steps"] == 400 and summary["stopped"].startswith("solved: 2 consecutive")
    assert summary["eval_time_s"] > 0
    full = tiny_config("total_steps=200", "eval_every=100", "checkpoint_every=0")
    monkeypatch.setattr(train_mod, "evaluate", real)
    train(full, tmp_path / "budget", progress=False)
    assert json.loads((tmp_path / "budget" / "summary.json").read_text())["stopped"] == "step budget"


def test_resume_accepts_a_run_started_before_a_config_key_existed(tmp_path):
    train(tiny_config(), tmp_path / "run", progress=False)
    path = tmp_path / "run" / "checkpoint.pt"
    state = load_checkpoint(path)
    del state["config"]["stop_after_solved"]  # as written by a pidcrl without that key
    torch.save(state, path)
    train(tiny_config("total_steps=600"), tmp_path / "run", resume=True, progress=False)
    assert [r["step"] for r in _rows(tmp_path / "run" / "eval.csv")] == ["200", "400", "600"]
    with pytest.raises(ConfigError, match="stop_after_solved"):  # a non-default value is still a different run
        train(tiny_config("total_steps=800", "stop_after_solved=3"), tmp_path / "run", resume=True, progress=False)
