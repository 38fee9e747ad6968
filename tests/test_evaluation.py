"""``pidcrl.evaluation.evaluate``, the headline metric, on policies whose score is known."""

import numpy as np
import torch

from conftest import bfs_waypoints, scripted_action
from pidcrl.envs.torchrl_env import make_env
from pidcrl.evaluation import evaluate
from pidcrl.mazes import get_maze

U = get_maze("PointUMaze")


class ScriptedPolicy:
    """Follows the shortest cell path to the final goal (``conftest.scripted_action``), one
    waypoint counter per env copy."""

    def __init__(self, spec, num_envs):
        self.waypoints = bfs_waypoints(spec)
        self.next = np.zeros(num_envs, dtype=np.int64)

    def __call__(self, td):
        obs, pos = td["observation"].numpy(), td["achieved_goal"].numpy()
        actions = []
        for i in range(len(obs)):
            while self.next[i] < len(self.waypoints) - 1 and np.linalg.norm(pos[i] - self.waypoints[self.next[i]]) < 0.3:
                self.next[i] += 1
            actions.append(scripted_action(obs[i], self.waypoints[self.next[i]]))
        return td.set("action", torch.as_tensor(np.stack(actions)))


def test_a_scripted_controller_scores_one():
    env = make_env(U, num_envs=3, continuing_task=False, seed=0)
    result = evaluate(env, ScriptedPolicy(U, 3), max_steps=U.horizon)
    assert result["success_rate"] == 1.0
    assert result["final_distance"] <= U.distance_threshold  # measured where each episode ended, at the goal
    assert 10 < result["episode_length"] < U.horizon  # reaching the goal ends the episode


def test_a_still_policy_scores_zero_at_full_length():
    env = make_env(U, num_envs=3, continuing_task=False, seed=0)
    result = evaluate(env, lambda td: td.set("action", torch.zeros(3, 2)), max_steps=U.horizon)
    assert result["success_rate"] == 0.0
    assert abs(result["final_distance"] - 8.0) < 0.3  # the start (0, 0) +- 0.1 is 8 from the goal (0, 8)
    assert result["episode_length"] == U.horizon
