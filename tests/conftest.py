import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

import pidcrl  # noqa: F401  (registers the gymnasium ids)
from pidcrl.mazes import MAZES, MazeSpec


# The files that take longest, run first: `make test` gives each pytest-xdist worker whole files
# (--dist loadfile, in this order with --no-loadscope-reorder), so that the two workers finish
# together rather than one waiting for the other's last long file (xdist's scheduling replayed on
# the per-file times of a timed run of the suite, 4,269 s in all: 2,347 s on the busier of the two
# workers in xdist's own order, by number of tests, and 2,149 s in this one; docs/benchmarks.md).
SLOWEST_FILES_FIRST = ("test_reliability.py", "test_palette.py", "test_sweep.py", "test_train.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FILES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the others keep their order


@pytest.fixture(autouse=True)
def _denormals_back_on():
    """A training run flushes denormal floats to zero process-wide (``pidcrl.train.seed_run``),
    and hypothesis refuses to draw floats in that mode: each test leaves it as it found it."""
    yield
    import torch

    torch.set_flush_denormal(False)


@pytest.fixture(params=sorted(MAZES))
def maze(request) -> MazeSpec:
    return MAZES[request.param]


def bfs_waypoints(spec: MazeSpec) -> np.ndarray:
    """Cell centres of a shortest cell path from the start to the goal, ending on the goal."""
    pts = spec.cell_path()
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


@pytest.fixture
def unshipped_maze():
    """A maze registered for the test (gymnasium-robotics' medium maze) for which pidcrl ships no
    Palette checkpoint; unregistered afterwards."""
    from gymnasium_robotics.envs.maze.maps import MEDIUM_MAZE

    from pidcrl.mazes import register_maze, unregister_maze

    spec = register_maze(MazeSpec.from_maze_map(MEDIUM_MAZE, name="MediumTest", horizon=50))
    yield spec
    unregister_maze(spec.name)
