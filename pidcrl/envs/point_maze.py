"""The point mazes as gymnasium goal environments (single and natively vectorised).

Both classes share one batched simulator, :class:`PointMazeSim`: the state (position,
heading and last-step velocities of every copy) lives in numpy arrays and is advanced by
:func:`pidcrl.envs.dynamics.point_step`; the MuJoCo model generated from the maze
(:func:`pidcrl.envs.mjcf.maze_xml`) holds the scene and renders it. The reference ran one
MuJoCo step after writing the pose, which changed nothing but a meaningless velocity; here the
velocity part of the observation is the per-step change of ``(x, y, heading)``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from pidcrl.envs.dynamics import point_step, wrap_angle
from pidcrl.envs.mjcf import TOP_CAMERA, maze_xml
from pidcrl.mazes import MazeSpec, get_maze

__all__ = ["PointMazeSim", "PointMazeEnv", "PointMazeVectorEnv", "goal_distance"]


def goal_distance(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis."""
    return np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)


def _goal_obs_space(n: int | None = None) -> spaces.Dict:
    def box(dim):
        return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float64)

    single = spaces.Dict({"observation": box(6), "achieved_goal": box(2), "desired_goal": box(2)})
    return single if n is None else batch_space(single, n)


class PointMazeSim:
    """Batched state of ``num_envs`` copies of one maze.

    Args:
        maze: a registered maze name or a :class:`~pidcrl.mazes.MazeSpec`.
        num_envs: number of copies.
        continuing_task: if ``False``, reaching the goal terminates the episode.
    """

    def __init__(self, maze: str | MazeSpec, *, num_envs: int = 1, continuing_task: bool = True):
        self.spec = get_maze(maze)
        self.num_envs = int(num_envs)
        self.continuing_task = continuing_task
        self.segments = self.spec.wall_segments()
        self.pos = np.zeros((num_envs, 2))
        self.heading = np.zeros(num_envs)
        self.vel = np.zeros((num_envs, 3))
        self.goal = np.tile(np.asarray(self.spec.goal, dtype=np.float64), (num_envs, 1))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.rng = np.random.default_rng()
        self._mj = None

    # ------------------------------------------------------------- state
    def check_goal(self, goal: Any) -> np.ndarray:
        """Validates user goals (``[2]`` or ``[num_envs, 2]``); raises ``ValueError`` naming the fix."""
        g = np.asarray(goal, dtype=np.float64)
        if g.shape not in ((2,), (self.num_envs, 2)):
            raise ValueError(f"goal must have shape (2,) or ({self.num_envs}, 2), got {g.shape}")
        g = np.broadcast_to(g, (self.num_envs, 2))
        bad_bounds = ~self.spec.in_bounds(g)
        bad_wall = ~self.spec.is_free(g)
        if bad_bounds.any() or bad_wall.any():
            k = int(np.argmax(bad_bounds | bad_wall))
            why = "outside the goal bounds" if bad_bounds[k] else "inside a wall"
            raise ValueError(
                f"goal ({g[k, 0]:g}, {g[k, 1]:g}) is {why} of {self.spec.name} (bounds {self.spec.goal_low}..{self.spec.goal_high}); "
                "pass a goal in free space"
            )
        return g

    def reset(self, mask: np.ndarray, goal: np.ndarray | None = None) -> None:
        """Resets the copies where ``mask`` is true, to ``goal`` (validated) or the final goal."""
        n = int(mask.sum())
        noise = self.spec.start_noise
        self.pos[mask] = np.asarray(self.spec.start) + self.rng.uniform(-noise, noise, (n, 2))
        self.heading[mask] = self.rng.uniform(-noise, noise, n)
        self.vel[mask] = 0.0
        self.steps[mask] = 0
        self.goal[mask] = self.spec.goal if goal is None else self.check_goal(goal)[mask]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Advances every copy; returns ``(reward, terminated, truncated, is_success)``."""
        old_pos, old_heading = self.pos, self.heading
        self.pos, self.heading = point_step(old_pos, old_heading, np.asarray(action, dtype=np.float64), self.segments)
        self.vel = np.concatenate([self.pos - old_pos, wrap_angle(self.heading - old_heading)[:, None]], axis=-1)
        self.steps += 1
        success = goal_distance(self.pos, self.goal) <= self.spec.distance_threshold
        terminated = success & (not self.continuing_task)
        truncated = self.steps >= self.spec.horizon
        return success.astype(np.float64), terminated, truncated & ~terminated, success

    def observation(self) -> dict[str, np.ndarray]:
        """The goal-env observation dict of every copy (each ``[num_envs, dim]``)."""
        return {
            "observation": np.concatenate([self.pos, self.heading[:, None], self.vel], axis=-1),
            "achieved_goal": self.pos.copy(),
            "desired_goal": self.goal.copy(),
        }

    # ---------------------------------------------------------- rendering
    def render(self, index: int = 0, *, width: int = 256, height: int | None = None) -> np.ndarray:
        """A top-down MuJoCo picture ``[H, W, 3]`` (uint8) of copy ``index``.

        The height defaults to the width times the map's aspect ratio (never squashed).
        """
        import mujoco

        if height is None:
            xmin, xmax, ymin, ymax = self.spec.extent
            height = int(round(width * (ymax - ymin) / (xmax - xmin)))
        if self._mj is None or self._mj[2].width != width or self._mj[2].height != height:
            model = mujoco.MjModel.from_xml_string(maze_xml(self.spec, width=max(width, 64), height=max(height, 64)))
            self._mj = (model, mujoco.MjData(model), mujoco.Renderer(model, height=height, width=width))
        model, data, renderer = self._mj
        data.qpos[:] = (*self.pos[index], self.heading[index])
        model.site_pos[model.site("goal").id][:2] = self.goal[index]
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=TOP_CAMERA)
        return renderer.render().copy()

    def close(self) -> None:
        if self._mj is not None:
            self._mj[2].close()
            self._mj = None


def _compute_reward(spec: MazeSpec, achieved_goal, desired_goal) -> np.ndarray:
    return (goal_distance(achieved_goal, desired_goal) <= spec.distance_threshold).astype(np.float64)


class PointMazeEnv(gym.Env):
    """One point maze with the goal-env API of gymnasium-robotics.

    Observation: a dict with ``observation`` (x, y, heading and their per-step changes),
    ``achieved_goal`` (x, y) and ``desired_goal``. Reward: 1 within ``distance_threshold`` of
    the goal, else 0 (:meth:`compute_reward`). ``reset(options={"goal": (x, y)})`` sets any
    continuous goal in free space.

    Args:
        maze: registered maze name or spec.
        continuing_task: if ``False``, reaching the goal terminates the episode.
        render_mode: ``None`` or ``"rgb_array"`` (a top-down MuJoCo picture).
        render_width: width of rendered pictures.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, maze: str | MazeSpec = "PointUMaze", *, continuing_task: bool = True,
                 render_mode: str | None = None, render_width: int = 256):
        self.sim = PointMazeSim(maze, num_envs=1, continuing_task=continuing_task)
        self.maze = self.sim.spec
        self.observation_space = _goal_obs_space()
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_width = render_width

    def _obs(self):
        return {k: v[0] for k, v in self.sim.observation().items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.sim.rng = self.np_random
        goal = (options or {}).get("goal")
        self.sim.reset(np.ones(1, dtype=bool), goal)
        return self._obs(), {"is_success": False}

    def step(self, action):
        _, terminated, truncated, success = self.sim.step(np.asarray(action)[None])
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        # time limits are the TimeLimit wrapper's job for the single env
        return obs, reward, bool(terminated[0]), False, {"is_success": bool(success[0])}

    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """Sparse reward, vectorised over leading axes."""
        return _compute_reward(self.maze, achieved_goal, desired_goal)

    def compute_terminated(self, achieved_goal, desired_goal, info) -> np.ndarray:
        success = goal_distance(achieved_goal, desired_goal) <= self.maze.distance_threshold
        return success & (not self.sim.continuing_task)

    def compute_truncated(self, achieved_goal, desired_goal, info) -> np.ndarray:
        return np.zeros(np.shape(achieved_goal)[:-1], dtype=bool)

    def render(self):
        if self.render_mode == "rgb_array":
            return self.sim.render(0, width=self.render_width)
        return None

    def close(self):
        self.sim.close()


class PointMazeVectorEnv(VectorEnv):
    """``num_envs`` copies of a point maze stepped in one numpy call.

    Auto-reset is disabled (gymnasium's ``AutoresetMode.DISABLED``, TorchRL's preferred mode):
    reset copies with ``reset(options={"reset_mask": mask})``. Episodes are truncated at the
    maze's horizon. ``options={"goal": ...}`` takes one goal ``(2,)`` or one per copy.

    Args:
        maze: registered maze name or spec.
        num_envs: number of copies.
        continuing_task: if ``False``, reaching the goal terminates the episode.
        render_mode: ``None`` or ``"rgb_array"``.
        render_width: width of rendered pictures.
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.DISABLED}

    def __init__(self, maze: str | MazeSpec = "PointUMaze", num_envs: int = 8, *, continuing_task: bool = True,
                 render_mode: str | None = None, render_width: int = 256, max_episode_steps: int | None = None):
        # ``max_episode_steps`` comes from the gymnasium registration; the horizon is the maze's.
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.sim = PointMazeSim(maze, num_envs=num_envs, continuing_task=continuing_task)
        self.maze = self.sim.spec
        self.num_envs = num_envs
        self.autoreset_mode = AutoresetMode.DISABLED
        self.single_observation_space = _goal_obs_space()
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = _goal_obs_space(num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self.render_width = render_width

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.sim.rng = self.np_random
        options = options or {}
        mask = options.get("reset_mask")
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(self.num_envs)
        self.sim.reset(mask, options.get("goal"))
        return self.sim.observation(), {"is_success": np.zeros(self.num_envs, dtype=bool)}

    def step(self, actions):
        reward, terminated, truncated, success = self.sim.step(np.asarray(actions).reshape(self.num_envs, 2))
        return self.sim.observation(), reward, terminated, truncated, {"is_success": success}

    def compute_reward(self, achieved_goal, desired_goal, info) -> np.ndarray:
        """Sparse reward, vectorised over leading axes."""
        return _compute_reward(self.maze, achieved_goal, desired_goal)

    def render(self):
        if self.render_mode == "rgb_array":
            return tuple(self.sim.render(i, width=self.render_width) for i in range(self.num_envs))
        return None

    def close_extras(self, **kwargs):
        self.sim.close()
