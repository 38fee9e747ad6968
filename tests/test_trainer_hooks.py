"""pidcrl's hooks on torchrl's stock SACTrainer (pidcrl.trainers): tiny runs of a few hundred frames."""

import copy
import csv
import json
import re
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from pidcrl.agent import make_sac_agent, success_reward
from pidcrl.cli import main
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.envs.torchrl_env import make_env
from pidcrl.evaluation import episode_success, evaluate
from pidcrl.hardware import code_commit
from pidcrl.mazes import get_maze
from pidcrl.recipe import run_recipe
from pidcrl.run_state import EVAL_COLUMNS
from pidcrl.trainers import make_sac_trainer, sac_trainer_config, train_with_sac_trainer

ROOT = Path(__file__).parents[1]
SPEC = get_maze("PointUMaze")
# two env copies, so that a batch holds two episodes side by side; PIDCRL with few candidates
TINY = ["total_steps=600", "num_envs=2", "eval_every=200", "eval_episodes=2", "agent.init_random_frames=200",
        "agent.hidden=32,32", "agent.batch_size=32", "agent.buffer_size=2000", "aim.every_frames=200",
        "aim.updates=5", "aim.batch_size=64", "aim.buffer_size=1000", "num_threads=1", "curriculum=pidcrl",
        "pidcrl.k=4"]


def tiny_config(*extra) -> TrainConfig:
    return apply_overrides(TrainConfig(), TINY + list(extra))


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def spied_run(tmp_path_factory):
    """One tiny run of the stock trainer with spies after pidcrl's hooks: the goals each batch ran
    with and the goals picked after it, the batches the loss saw (with the AIM reward expected
    for each), and the weights at each evaluation."""
    run_dir = tmp_path_factory.mktemp("trainer") / "run"
    cfg = tiny_config()
    run = make_sac_trainer(cfg, run_dir=run_dir, progress=False)
    trainer, goal_transform, aim_loss = run.trainer, run.curriculum.goal_transform, run.aim.aim_loss
    seen = {"ran_with": [], "picked": [], "loss_batches": [], "expected_reward": [], "weights": {}}

    def after_curriculum(batch):  # batch_process, after every pidcrl hook (the batch is flat by now)
        seen["ran_with"].append(batch.reshape(cfg.num_envs, -1)["desired_goal"][:, 0].clone())
        seen["picked"].append(goal_transform.goals.expand(cfg.num_envs, 2).clone())

    def loss_input(batch):  # process_optim_batch, after AIMHook: what SACLoss gets
        s_next, g = batch["next", "achieved_goal"], batch["desired_goal"]
        with torch.no_grad():
            expected = (aim_loss.potential(s_next, g) - aim_loss.reward_loc) / (2 * aim_loss.reward_scale)
        seen["loss_batches"].append(batch.clone())
        seen["expected_reward"].append(expected)
        return batch

    def weights_at_evaluation():  # post_steps: after the updates, before the evaluation hook
        if trainer.collected_frames % cfg.eval_every == 0:
            seen["weights"][trainer.collected_frames] = copy.deepcopy(trainer.loss_module.state_dict())

    trainer.register_op("batch_process", after_curriculum)
    trainer.register_op("process_optim_batch", loss_input)
    trainer.register_op("post_steps", weights_at_evaluation)
    trainer.train()
    return cfg, run, run_dir, seen


def test_curriculum_goals_reach_the_env(spied_run):
    cfg, run, run_dir, seen = spied_run
    ran_with, picked = seen["ran_with"], seen["picked"]
    assert len(ran_with) == cfg.total_steps // (cfg.num_envs * SPEC.horizon) == 3
    torch.testing.assert_close(ran_with[0], torch.tensor([SPEC.goal] * cfg.num_envs))  # the initial goals
    for k in range(1, len(ran_with)):  # each batch ran with the goals PIDCRL picked after the one before
        torch.testing.assert_close(ran_with[k], picked[k - 1])
    assert any((g - torch.tensor(SPEC.goal)).norm(dim=-1).gt(0.5).any() for g in picked), "PIDCRL never moved a goal"
    rows = _rows(run_dir / "curriculum.csv")
    assert [int(r["step"]) for r in rows] == [200, 200, 400, 400, 600, 600]
    goals = torch.tensor([[float(r["goal_x"]), float(r["goal_y"])] for r in rows]).reshape(3, cfg.num_envs, 2)
    torch.testing.assert_close(goals, torch.stack(ran_with), atol=1e-4, rtol=0)
    assert run.curriculum.curriculum.stats()["calls"] == 3


def test_aim_reward_replaces_the_sparse_one_in_the_loss_batch(spied_run):
    cfg, run, _, seen = spied_run
    batches, expected = seen["loss_batches"], seen["expected_reward"]
    assert len(batches) == cfg.total_steps  # one update per collected step, from the first batch (its 200 random
    # frames are init_random_frames) on
    sparse = success_reward(SPEC)
    for batch, reward in zip(batches, expected, strict=True):
        torch.testing.assert_close(batch["next", "reward"], reward)
        assert not torch.equal(batch["next", "reward"], sparse(batch))  # the env's 0/1 reward is gone
        # the next goal is the transition's goal, and success (after HER relabelling) is terminal
        torch.testing.assert_close(batch["next", "desired_goal"], batch["desired_goal"])
        reached = (batch["next", "achieved_goal"] - batch["desired_goal"]).norm(dim=-1, keepdim=True)
        assert torch.equal(batch["next", "terminated"], reached <= SPEC.distance_threshold)
    # AIM trained every 200 frames (at 200, 400, 600) and set its reward normalisation
    assert run.aim.next_update == 800 and run.aim.aim_loss.reward_scale.item() != 1.0


def test_evaluation_rows_are_written(spied_run):
    cfg, _, run_dir, seen = spied_run
    rows = _rows(run_dir / "eval.csv")
    assert [int(r["step"]) for r in rows] == [200, 400, 600] and list(rows[0]) == EVAL_COLUMNS
    # each row is the evaluation of the policy of its step, on an eval env seeded and advanced as the run's
    eval_env = make_env(SPEC, num_envs=cfg.eval_episodes, continuing_task=False, seed=cfg.seed + 10_000)
    reached = {}
    for r in _rows(run_dir / "curriculum.csv"):
        reached.setdefault(r["step"], []).append(float(r["reached"]))
    for row in rows:
        agent = make_sac_agent(make_env(SPEC), SPEC, cfg.agent)
        agent.loss.load_state_dict(seen["weights"][int(row["step"])])
        for key, value in evaluate(eval_env, agent.actor, max_steps=SPEC.horizon).items():
            assert float(row[key]) == pytest.approx(value, rel=1e-6, abs=1e-6), (row["step"], key)
        assert float(row["train_success"]) == pytest.approx(sum(reached[row["step"]]) / cfg.num_envs)


def test_episode_success_of_a_flat_batch_equals_that_of_whole_episodes():
    success = torch.tensor([[False, True, False], [False, False, False], [True, True, True]])
    batch = TensorDict({"next": {"is_success": success}, "collector": {"traj_ids": torch.tensor([[4], [7], [9]])
                        .expand(3, 3)}}, [3, 3])
    assert episode_success(batch).tolist() == [True, False, True]
    assert episode_success(batch.reshape(-1)).tolist() == [True, False, True]


def test_hooks_in_the_wrong_order_say_which_order_they_need():
    run = make_sac_trainer(tiny_config("total_steps=400"), progress=False)
    episodes = run.trainer.collector.env.rollout(SPEC.horizon, break_when_any_done=False)  # [num_envs, T]
    with pytest.raises(ValueError, match="register the hook before the replay buffer's extend"):
        run.curriculum(episodes.reshape(-1))  # flattened, as the replay buffer's extend leaves it
    with pytest.raises(ValueError, match="register AIMHook after the replay buffer's sample"):
        run.aim(episodes.reshape(-1))  # a collected batch, not a sampled one


def test_sac_trainer_config_refuses_what_only_the_loop_has():
    assert sac_trainer_config(tiny_config()).agent.update == "plain"
    for setting in ("overlap_curriculum=true", "random_walk_buffer=0.2", "record=true", "agent.bf16=true"):
        with pytest.raises(ConfigError, match=re.escape(setting.replace("=0.2", " > 0")) + ".*pidcrl phase"):
            sac_trainer_config(tiny_config(setting))


def test_trainer_phase_writes_a_run_that_pidcrl_report_reads(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "recipes"))
    import point_umaze

    root = tmp_path / "r"
    argv = ["trainer", "--steps", "400", "--out", str(root), "--no-progress"]
    for item in TINY[1:]:
        argv += ["--set", item]
    (eval_csv,) = run_recipe(point_umaze.RECIPE, argv)
    run = root / "trainer-pidcrl-average" / "seed0"
    assert eval_csv == run / "eval.csv" and [r["step"] for r in _rows(eval_csv)] == ["200", "400"]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["trainer"] == "torchrl.trainers.algorithms.SACTrainer" and summary["steps"] == 400
    assert summary["curriculum_stats"]["calls"] == 2 and summary["stopped"] == "step budget"
    assert summary["code"] == [{"from_step": 0, **code_commit()}]
    assert json.loads((run / "config.json").read_text())["agent"]["update"] == "plain"
    assert (run / "curriculum.png").exists() and (run / "logs" / "scalars" / "eval" / "success_rate.csv").exists()
    assert main(["report", f"trainer={root / 'trainer-pidcrl-average'}", "--out", str(tmp_path / "rep")]) == 0
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "| trainer | 1 |" in report and (tmp_path / "rep" / "goals_trainer.png").exists()
    with pytest.raises(SystemExit):
        run_recipe(point_umaze.RECIPE, argv + ["--resume"])
    assert "writes no checkpoint to resume from" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="already holds a run; choose another output directory or pass --overwrite"):
        train_with_sac_trainer(tiny_config(), run)


def test_readme_trainer_section_runs_as_written(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Using pidcrl in your own TorchRL trainer"):]
    code = re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)
    assert "SACTrainer(" in code and "trainer.train()" in code
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    run = tmp_path / "runs" / "my-trainer"
    assert [r["step"] for r in _rows(run / "eval.csv")] == ["500", "1000"]
    assert len(_rows(run / "curriculum.csv")) == 10  # one goal per episode of the 1,000 steps


def test_a_curriculum_that_learns_from_the_agents_batches_is_refused():
    from pidcrl.curricula import VDS
    from pidcrl.mazes import get_maze
    from pidcrl.trainers import CurriculumHook
    from pidcrl.transforms import CurriculumGoal

    spec = get_maze("PointUMaze")
    with pytest.raises(ValueError, match="vds curriculum trains on the agent's batches"):
        CurriculumHook(VDS(spec), CurriculumGoal(spec))
