import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

import pidcrl  # noqa: F401  (registers the gymnasium ids)
from pidcrl.mazes import MAZES, MazeSpec


@pytest.fixture(params=sorted(MAZES))
def maze(request) -> MazeSpec:
    return MAZES[request.param]


def bfs_waypoints(spec: MazeSpec) -> np.ndarray:
    """Cell centres of a shortest cell path from the start cell to the goal cell."""
    from collections import deque

    start = tuple(int(v) for v in spec.cell_of(np.asarray(spec.start)))
    goal = tuple(int(v) for v in spec.cell_of(np.asarray(spec.goal)))
    rows, cols = spec.shape
    prev = {start: None}
    queue = deque([start])
    while queue:
        cur = queue.popleft()
        if cur == goal:
            break
        for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nxt = (cur[0] + di, cur[1] + dj)
            if 0 <= nxt[0] < rows and 0 <= nxt[1] < cols and not spec.walls[nxt] and nxt not in prev:
                prev[nxt] = cur
                queue.append(nxt)
    path, cur = [], goal
    while cur is not None:
        path.append(cur)
        cur = prev[cur]
    path.reverse()
    pts = spec.cell_center(np.array([p[0] for p in path]), np.array([p[1] for p in path]))
    pts[-1] = spec.goal
    return pts


def scripted_action(obs: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Turn towards ``target``, then step forward (at most the remaining distance)."""
    from pidcrl.envs.dynamics import wrap_angle

    x, y, heading = obs[:3]
    dx, dy = target[0] - x, target[1] - y
    turn = wrap_angle(np.arctan2(dy, dx) - heading)
    turn = float(np.clip(turn, -1, 1))
    aligned = abs(wrap_angle(np.arctan2(dy, dx) - (heading + turn))) < 0.3
    forward = min(1.0, float(np.hypot(dx, dy))) if aligned else 0.0
    return np.array([forward, turn], dtype=np.float32)
