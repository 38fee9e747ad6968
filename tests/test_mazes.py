import numpy as np
import pytest
from gymnasium_robotics.envs.maze.maps import LARGE_MAZE, MEDIUM_MAZE

from pidcrl.mazes import MAZES, MazeSpec, get_maze, parse_rows


def test_paper_mazes_match_reference():
    expect = {
        "PointUMaze": ((0, 8), (-2, -2), (10, 10), 100, (4, 4)),
        "PointNMaze": ((8, 16), (-2, -2), (10, 18), 100, (4, 8)),
        "PointSpiralMaze": ((8, -8), (-10, -10), (10, 10), 200, (0, 0)),
    }
    for name, (goal, lo, hi, horizon, offset) in expect.items():
        spec = MAZES[name]
        assert spec.goal == goal and spec.goal_low == lo and spec.goal_high == hi
        assert spec.horizon == horizon and spec.offset == offset
        assert spec.cell_size == 4.0 and spec.start == (0.0, 0.0) and spec.distance_threshold == 0.5
        # the map's r and g cells sit at the start and goal
        rc = {c: np.argwhere(np.array([[v == c for v in row] for row in spec.maze_map]))[0] for c in "rg"}
        np.testing.assert_allclose(spec.cell_center(*rc["r"]), spec.start)
        np.testing.assert_allclose(spec.cell_center(*rc["g"]), spec.goal)


def test_from_maze_map_reproduces_registered_maze():
    u = MAZES["PointUMaze"]
    built = MazeSpec.from_maze_map(u.maze_map, name="U")
    assert built.offset == u.offset and built.goal == u.goal
    assert built.goal_low == u.goal_low and built.goal_high == u.goal_high


@pytest.mark.parametrize("maze_map", [MEDIUM_MAZE, LARGE_MAZE])
def test_from_gymnasium_robotics_maps(maze_map):
    spec = MazeSpec.from_maze_map(maze_map, name="gym")
    assert spec.is_free(np.array([spec.start, spec.goal])).all()
    assert spec.in_bounds(np.array([spec.start, spec.goal])).all()
    assert len(spec.wall_segments()) > 0


def test_is_free_and_bounds():
    u = get_maze("PointUMaze")
    pts = np.array([[0, 0], [4, 4], [8, 4], [0, 8], [-3, 0], [20, 20]], dtype=float)
    np.testing.assert_array_equal(u.is_free(pts), [True, False, True, True, False, False])
    np.testing.assert_array_equal(u.in_bounds(pts), [True, True, True, True, False, False])
    # margin: 1.9 from the wall face at y = 2 is free, 0.1 from it is not with a 0.4 margin
    assert u.is_free(np.array([[0.0, 0.1]]), margin=0.4)[0]
    assert not u.is_free(np.array([[0.0, 1.9]]), margin=0.4)[0]


def test_wall_segments_trace_inflated_faces():
    u = get_maze("PointUMaze")
    segs = u.wall_segments()
    # every segment is 0.4 outside a wall face: its midpoint is free, 0.4 from walls
    mid = segs.mean(axis=1)
    assert u.is_free(mid, margin=0.39).all()
    assert not u.is_free(mid, margin=0.41).any()


def test_unknown_maze_lists_known():
    with pytest.raises(ValueError, match="Did you mean 'PointUMaze'.*Known mazes: PointNMaze, PointSpiralMaze, PointUMaze"):
        get_maze("PointUmaze")
    assert get_maze("pidcrl/PointNMaze-v0") is MAZES["PointNMaze"]


def test_spec_rejects_start_in_wall():
    with pytest.raises(ValueError, match="start .* is not in free space"):
        MazeSpec(name="bad", maze_map=parse_rows("111 / 101 / 111"), cell_size=4.0, offset=(4.0, 4.0),
                 goal_low=(-2, -2), goal_high=(2, 2), start=(0, 0), goal=(0, 0), horizon=10)


def test_register_maze_registers_its_gymnasium_ids():
    """Once pidcrl is imported, registering a maze is all ``gym.make`` and ``make_env`` need."""
    import gymnasium as gym

    from pidcrl.envs.torchrl_env import make_env
    from pidcrl.mazes import register_maze, unregister_maze

    spec = MazeSpec.from_maze_map(MEDIUM_MAZE, name="MediumTest", horizon=50)
    registered = False
    try:
        register_maze(spec)
        registered = True
        env = gym.make("pidcrl/MediumTest-v0")
        obs, _ = env.reset(seed=0)
        assert obs["desired_goal"].tolist() == list(spec.goal) and env.spec.max_episode_steps == 50
        vec = gym.make_vec("pidcrl/MediumTest-v0", num_envs=3, vectorization_mode="vector_entry_point")
        assert vec.reset(seed=0)[0]["observation"].shape == (3, 6)
        assert make_env("MediumTest", num_envs=2, seed=0).reset()["observation"].shape == (2, 6)
        # re-registered with another horizon, the gymnasium id follows
        register_maze(MazeSpec.from_maze_map(MEDIUM_MAZE, name="MediumTest", horizon=70), overwrite=True)
        assert gym.make("pidcrl/MediumTest-v0").spec.max_episode_steps == 70
        # unregistered, the maze and its gymnasium id are gone; the paper's mazes stay
        assert unregister_maze("pidcrl/MediumTest-v0").horizon == 70
        registered = False
        assert "MediumTest" not in MAZES and "pidcrl/MediumTest-v0" not in gym.registry
        assert "pidcrl/PointUMaze-v0" in gym.registry
        with pytest.raises(ValueError, match="unknown maze 'MediumTest'"):
            unregister_maze("MediumTest")
    finally:
        if registered:
            unregister_maze("MediumTest")


def test_nearest_free_point_on_the_u_wall():
    u = MAZES["PointUMaze"]
    # the U's inner wall covers x in [-2, 6], y in [2, 6]; with the agent's radius as margin the
    # corridors' free space ends 0.4 from it
    np.testing.assert_allclose(u.nearest_free(np.array([[2.0, 3.0], [2.0, 5.0], [5.0, 4.0]]), margin=0.4),
                               [[2.0, 1.6], [2.0, 6.4], [6.4, 4.0]])
    assert u.nearest_free(np.array([2.0, 4.0]), margin=0.4).tolist() in ([2.0, 1.6], [2.0, 6.4])  # a tie
    free = np.array([[0.0, 0.0], [8.0, 4.0], [1.5, 8.5]])
    np.testing.assert_array_equal(u.nearest_free(free, margin=0.4), free)  # free points stay
    np.testing.assert_allclose(u.nearest_free(np.array([[12.0, -5.0]]), margin=0.4), [[9.6, -1.6]])  # off the grid
    np.testing.assert_allclose(u.nearest_free(np.array([[6.1, 6.1]]), margin=0.4), [[6.1, 6.4]])  # the wall's corner


@pytest.mark.parametrize("name", ["PointUMaze", "PointNMaze"])
def test_nearest_free_is_the_closest_point_of_free_space(name):
    """Against a brute-force search over a 0.05 grid of the points at least 0.4 (max-norm) from
    every wall cell and inside the map."""
    spec, margin, step = MAZES[name], 0.4, 0.05
    xmin, xmax, ymin, ymax = spec.extent
    gx, gy = np.meshgrid(np.arange(xmin + margin, xmax - margin + 1e-9, step), np.arange(ymin + margin, ymax - margin + 1e-9, step))
    grid = np.stack([gx.ravel(), gy.ravel()], -1)
    walls = spec.cell_center(*np.nonzero(spec.walls))
    grid = grid[np.all(np.abs(grid[:, None] - walls).max(-1) >= spec.cell_size / 2 + margin - 1e-9, -1)]
    points = np.random.default_rng(0).uniform([xmin, ymin], [xmax, ymax], (100, 2))
    got = spec.nearest_free(points, margin=margin)
    assert spec.is_free(got, margin=margin - 1e-9).all()
    d_got = np.linalg.norm(got - points, axis=-1)
    d_grid = np.linalg.norm(points[:, None] - grid, axis=-1).min(-1)
    assert (d_got <= d_grid + 1e-9).all() and (d_got >= d_grid - step).all()


def test_cell_distances_and_path_progress_follow_the_corridor():
    u = MAZES["PointUMaze"]
    # the U from its goal (0, 8) at the top left, round the inner wall, to the start (0, 0) at the bottom left
    np.testing.assert_array_equal(u.cell_distances(u.goal), [[-1, -1, -1, -1, -1],
                                                             [-1, 0, 1, 2, -1],
                                                             [-1, -1, -1, 3, -1],
                                                             [-1, 6, 5, 4, -1],
                                                             [-1, -1, -1, -1, -1]])
    assert (u.cell_distances([2.0, 4.0]) == -1).all()  # from a wall nothing is reached
    path = u.cell_path()  # down the distances from the start: adjacent cells from the start's to the goal's
    np.testing.assert_allclose(path[[0, -1]], [u.start, u.goal])
    np.testing.assert_allclose(np.abs(np.diff(path, axis=0)).sum(-1), u.cell_size)
    assert u.path_steps == len(path) - 1 == 6
    np.testing.assert_allclose(u.path_progress(path), np.arange(7) / 6)  # 0 at the start, 1 at the goal
    progress = u.path_progress(np.array([[8.0, 4.0], [2.0, 4.0], [30.0, 0.0]]))  # the U's bend, its wall, off the map
    assert progress[0] == 0.5 and np.isnan(progress[1:]).all()
    for name in ("PointNMaze", "PointSpiralMaze"):  # every free cell is on the way in these corridors
        spec = MAZES[name]
        np.testing.assert_allclose(spec.path_progress(spec.cell_path()), np.linspace(0, 1, len(spec.cell_path())))
        assert spec.path_steps == len(spec.cell_path()) - 1
