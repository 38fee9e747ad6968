import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from conftest import bfs_waypoints, scripted_action
from pidcrl.envs import PointMazeEnv, PointMazeVectorEnv
from pidcrl.envs.dynamics import point_step, wrap_angle
from pidcrl.mazes import get_maze


def test_check_env(maze):
    env = gym.make(f"pidcrl/{maze.name}-v0")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.spec.max_episode_steps == maze.horizon


def test_scripted_controller_reaches_final_goal(maze):
    env = gym.make(f"pidcrl/{maze.name}-v0")
    obs, _ = env.reset(seed=0)
    waypoints = list(bfs_waypoints(maze))
    for t in range(maze.horizon):
        while len(waypoints) > 1 and np.linalg.norm(obs["achieved_goal"] - waypoints[0]) < 0.3:
            waypoints.pop(0)
        obs, reward, terminated, truncated, info = env.step(scripted_action(obs["observation"], waypoints[0]))
        if info["is_success"]:
            break
        assert not truncated
    assert info["is_success"] and reward == 1.0, f"{maze.name}: stuck at {obs['achieved_goal']} after {t + 1} steps"


def test_straight_move():
    u = get_maze("PointUMaze")
    pos, heading = point_step(np.zeros((1, 2)), np.zeros(1), np.array([[0.7, 0.0]]), u.wall_segments())
    np.testing.assert_allclose(pos, [[0.7, 0.0]])
    # heading first, then the step along it; actions are clipped to [-1, 1]
    pos, heading = point_step(np.zeros((1, 2)), np.zeros(1), np.array([[5.0, np.pi / 2]]), u.wall_segments())
    np.testing.assert_allclose(heading, [1.0])
    np.testing.assert_allclose(pos, [[np.cos(1.0), np.sin(1.0)]])


def test_wall_reflection():
    u = get_maze("PointUMaze")
    segs = u.wall_segments()
    # the wall above the start corridor has its face at y = 2, inflated to y = 1.6
    pos, heading = point_step(np.array([[0.0, 1.0]]), np.array([np.pi / 2]), np.array([[1.0, 0.0]]), segs)
    # crossing at y = 1.6, mirror of y = 2.0 is 1.2, bounce: 1.6 + 0.8 * (1.2 - 1.6)
    np.testing.assert_allclose(pos, [[0.0, 1.28]], atol=1e-9)
    np.testing.assert_allclose(heading, [np.pi / 2])  # heading unchanged by the collision
    # the agent never leaves free space, whatever it does
    rng = np.random.default_rng(0)
    p, h = np.zeros((256, 2)), np.zeros(256)
    for _ in range(300):
        p, h = point_step(p, h, rng.uniform(-1, 1, (256, 2)), segs)
        assert u.is_free(p, margin=0.4 - 1e-9).all()


def test_heading_wraps():
    np.testing.assert_allclose(wrap_angle(np.array([np.pi + 0.5, -np.pi - 0.5])), [-np.pi + 0.5, np.pi - 0.5])


def test_success_threshold_and_compute_reward():
    env = PointMazeEnv("PointUMaze", continuing_task=False)
    for offset, success in ((0.5, True), (0.51, False)):
        env.reset(seed=0, options={"goal": (2.0, 0.0)})
        env.sim.pos[:] = (2.0 - offset - 0.3, 0.0)
        env.sim.heading[:] = 0.0
        obs, reward, terminated, _, info = env.step(np.array([0.3, 0.0]))
        assert info["is_success"] is success and terminated is success
        assert reward == float(success)
        assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == float(info["is_success"])


def test_compute_reward_vectorised_matches_is_success():
    env = PointMazeVectorEnv("PointUMaze", num_envs=64)
    env.reset(seed=1, options={"goal": (1.0, 0.0)})
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, reward, _, _, info = env.step(rng.uniform(-1, 1, (64, 2)))
        np.testing.assert_array_equal(env.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}),
                                      info["is_success"].astype(float))
        np.testing.assert_array_equal(reward, info["is_success"].astype(float))


def test_reset_goal_option_and_errors():
    env = PointMazeEnv("PointUMaze")
    obs, _ = env.reset(seed=0, options={"goal": (8.0, 4.0)})
    np.testing.assert_allclose(obs["desired_goal"], [8.0, 4.0])
    assert np.all(np.abs(obs["achieved_goal"]) <= 0.1)
    with pytest.raises(ValueError, match="inside a wall.*pass a goal in free space"):
        env.reset(options={"goal": (4.0, 4.0)})
    with pytest.raises(ValueError, match="outside the goal bounds"):
        env.reset(options={"goal": (50.0, 0.0)})


def test_vector_env_partial_reset_and_truncation():
    env = PointMazeVectorEnv("PointUMaze", num_envs=3)
    env.reset(seed=0)
    for _ in range(100):
        _, _, terminated, truncated, _ = env.step(np.tile([[1.0, 0.1]], (3, 1)))
    assert truncated.all() and not terminated.any()
    before = env.sim.pos.copy()
    obs, _ = env.reset(options={"reset_mask": np.array([True, False, True]), "goal": (8.0, 8.0)})
    np.testing.assert_allclose(obs["achieved_goal"][1], before[1])
    assert np.abs(obs["achieved_goal"][[0, 2]]).max() <= 0.1
    np.testing.assert_allclose(obs["desired_goal"][[0, 2]], [[8.0, 8.0]] * 2)


def test_seeding_is_deterministic():
    a, b, c = (PointMazeVectorEnv("PointNMaze", num_envs=4) for _ in range(3))
    oa, _ = a.reset(seed=3)
    ob, _ = b.reset(seed=3)
    oc, _ = c.reset(seed=4)
    np.testing.assert_array_equal(oa["observation"], ob["observation"])
    assert not np.array_equal(oa["observation"], oc["observation"])  # the seed is used
    for action in np.random.default_rng(0).uniform(-1, 1, (5, 4, 2)).astype(np.float32):
        oa, ob = a.step(action)[0], b.step(action)[0]
        np.testing.assert_array_equal(oa["observation"], ob["observation"])


def test_render_top_down_keeps_aspect():
    env = gym.make("pidcrl/PointNMaze-v0", render_mode="rgb_array", render_width=100)
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.shape == (140, 100, 3)  # the N maze is 20 x 28 world units
    assert img.std() > 10  # walls, floor and agent are visible
