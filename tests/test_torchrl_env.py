import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from pidcrl.envs.torchrl_env import make_env


@pytest.mark.parametrize("num_envs", [1, 4])
def test_check_env_specs(maze, num_envs):
    env = make_env(maze, num_envs=num_envs, seed=0)
    check_env_specs(env)
    assert env.batch_size == torch.Size([num_envs])


def test_serial_env_specs():
    env = SerialEnv(2, lambda: make_env("PointUMaze"))
    check_env_specs(env)


def test_rollout_keys_and_auto_reset():
    env = make_env("PointUMaze", num_envs=2, seed=0)
    td = env.rollout(150, break_when_any_done=False)
    assert td.batch_size == torch.Size([2, 150])
    for key in ("observation", "achieved_goal", "desired_goal", "is_init", "step_count"):
        assert key in td.keys()
    assert td["observation"].dtype == torch.float32
    assert td["next", "truncated"][:, 99].all() and not td["next", "done"][:, :99].any()
    assert (td["step_count"][:, 100] == 0).all() and td["is_init"][:, 100].all()
    torch.testing.assert_close(td["observation"][..., :2], td["achieved_goal"])


def test_goal_reset_through_torchrl_and_eval_termination():
    env = make_env("PointUMaze", num_envs=1, continuing_task=False, seed=0)
    td = env.reset()
    torch.testing.assert_close(td["desired_goal"], torch.tensor([[0.0, 8.0]]))
    base = env.base_env
    base.reset(options={"goal": (0.3, 0.0)})  # gymnasium options reach the vector env
    assert base._env.sim.goal.tolist() == [[0.3, 0.0]]
    still = np.zeros((1, 2), dtype=np.float32)
    _, reward, terminated, truncated, _ = base._env.step(still)  # the goal is 0.3 away: reached at once
    assert reward.tolist() == [1.0] and terminated.tolist() == [True] and truncated.tolist() == [False]
    going_on = make_env("PointUMaze", num_envs=1, continuing_task=True, seed=0).base_env._env
    going_on.reset(options={"goal": (0.3, 0.0)})
    _, reward, terminated, _, _ = going_on.step(still)  # a continuing task rewards success, does not end
    assert reward.tolist() == [1.0] and terminated.tolist() == [False]
