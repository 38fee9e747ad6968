import pytest
import torch
from tensordict import TensorDict
from torch import nn

from pidcrl.curricula import AgentNetworks
from pidcrl.geometry import PixelGeometry
from pidcrl.image import distance_to_drawing, draw_heatmap
from pidcrl.mazes import get_maze
from pidcrl.transforms.goal_selection import (
    SELECTORS,
    AIMQSelection,
    AIMSelection,
    AverageSelection,
    GoalSelection,
    MazeProgressSelection,
    NoveltySelection,
    QSelection,
    ScoreSelection,
    make_selector,
    register_selector,
    twin_q_over_trajectory,
)


def candidates(goals, valid, fallback=(9.0, 9.0)):
    goals = torch.as_tensor(goals, dtype=torch.float32)
    B = goals.shape[0]
    return TensorDict({
        "candidate_goals": goals,
        "candidate_valid": torch.as_tensor(valid),
        "desired_goal": torch.tensor(fallback).expand(B, 2).clone(),
        "start": torch.zeros(B, 2),
        "episode": TensorDict({"observation": torch.zeros(B, 5, 6), "action": torch.zeros(B, 5, 2)}, [B, 5]),
    }, [B])


class FakeAIM:
    """An asymmetric potential: AIM's temporal distance from s to g is ``-f(s, g) = (|g - s| + g_x - s_x) / 2``
    (a one-way conveyor: going right takes time, going left none), so that swapping s and g
    changes every score below. From s0 = (0, 0) to the candidates (x, 0), x >= 0: ``-f = x``."""

    def potential(self, achieved_goal, desired_goal):
        d = desired_goal - achieved_goal
        return -(d.norm(dim=-1, keepdim=True) + d[..., :1]) / 2


class QNet(nn.Module):
    """Q(o, g, a) = g_x (twin copies differ by a constant)."""

    def __init__(self, bias):
        super().__init__()
        self.bias = nn.Parameter(torch.tensor(float(bias)))

    def forward(self, obs, goal, action):
        return goal[..., :1] + self.bias


class FakeSAC:
    """What the Q selectors read of torchrl's SACLoss: ``qvalue_network`` (a module with a ``.module``)
    and the stacked ``qvalue_network_params``."""

    def __init__(self):
        from tensordict import TensorDict as TD
        from tensordict.nn import TensorDictModule

        self.qvalue_network = TensorDictModule(QNet(0.0), in_keys=["observation", "desired_goal", "action"],
                                               out_keys=["state_action_value"])
        self.qvalue_network_params = TD.from_modules(TensorDictModule(QNet(1.0), ["o", "g", "a"], ["q"]),
                                                     TensorDictModule(QNet(3.0), ["o", "g", "a"], ["q"]),
                                                     as_module=True)


GOALS = [[[1.0, 0.0], [3.0, 0.0], [8.0, 0.0], [5.0, 0.0]]]
GEOMETRY = PixelGeometry.from_maze(get_maze("PointUMaze"), resolution=32)


def heatmap_at(points):
    """Heatmaps ``[B, 3, H, W]`` of one-point trajectories (``points`` ``[B, 2]``) in :data:`GEOMETRY`."""
    return draw_heatmap(torch.as_tensor(points, dtype=torch.float32)[:, None], GEOMETRY)


def test_average_is_the_mean_of_valid_candidates():
    td = AverageSelection(seed=0)(candidates(GOALS, [[True, True, False, True]]))
    torch.testing.assert_close(td["curriculum_goal"], torch.tensor([[3.0, 0.0]]))
    assert not td["selection_fallback"].any()


@pytest.mark.parametrize("cls", [AverageSelection, AIMSelection, QSelection, AIMQSelection, MazeProgressSelection,
                                 NoveltySelection])
def test_invalid_candidates_are_never_chosen_and_fallback_engages(cls):
    nets = AgentNetworks(sac_loss=FakeSAC(), aim_loss=FakeAIM())
    if cls is MazeProgressSelection:
        sel = cls(spec="PointUMaze", seed=0)
    elif cls is NoveltySelection:
        sel = cls(geometry=GEOMETRY, seed=0, heatmap_key="heatmap")
    else:
        sel = cls.from_networks(nets, seed=0) if hasattr(cls, "from_networks") else cls(seed=0)
    goals = [[[1.0, 0.0], [3.0, 0.0], [8.0, 0.0], [float("nan")] * 2]] * 2 + [[[1.0, 1.0]] * 4]
    valid = [[False, True, False, True], [False, False, True, False], [False] * 4]
    for _ in range(30):
        td = candidates(goals, valid)
        td["heatmap"] = heatmap_at([[0.0, 0.0]] * 3)
        td = sel(td)
        torch.testing.assert_close(td["curriculum_goal"][0], torch.tensor([3.0, 0.0]))  # the NaN one is invalid
        torch.testing.assert_close(td["curriculum_goal"][1], torch.tensor([8.0, 0.0]))
        torch.testing.assert_close(td["curriculum_goal"][2], torch.tensor([9.0, 9.0]))  # fallback
        assert td["selection_fallback"].tolist() == [False, False, True]
        if isinstance(sel, ScoreSelection):
            assert td["selection_probs"][0].tolist() == [0.0, 1.0, 0.0, 0.0] and not td["selection_probs"][2].any()
    assert sel.fallbacks == 30


def test_aim_prefers_the_goal_aim_ranks_farthest_from_the_start():
    sel = AIMSelection(FakeAIM(), temperature=0.5, seed=0)
    td = sel(candidates(GOALS, [[True] * 4]))
    probs = td["selection_probs"][0]
    # softmax(-f(s0, g) / T) with -f = 1, 3, 8, 5 from s0 = (0, 0): every pair in order, and the values
    assert probs.argsort().tolist() == [0, 1, 3, 2]
    torch.testing.assert_close(probs, torch.softmax(torch.tensor([1.0, 3.0, 8.0, 5.0]) / 0.5, 0))
    # from another start the distances are measured from there: -f((4, 0), g) = max(g_x - 4, 0)
    td = candidates(GOALS, [[True] * 4])
    td["start"] = torch.tensor([[4.0, 0.0]])
    torch.testing.assert_close(sel(td)["selection_probs"][0], torch.softmax(torch.tensor([0.0, 0.0, 4.0, 1.0]) / 0.5, 0))
    picks = torch.stack([sel(candidates(GOALS, [[True] * 4]))["curriculum_goal"][0, 0] for _ in range(200)])
    assert (picks == 8.0).float().mean() > 0.9
    assert AIMSelection(FakeAIM(), temperature=0)(candidates(GOALS, [[True] * 4]))["curriculum_goal"][0, 0] == 8.0


def test_q_prefers_the_higher_valued_candidate_and_averages_twins_over_the_trajectory():
    sac = FakeSAC()
    td = candidates(GOALS, [[True] * 4])
    q = twin_q_over_trajectory(sac, td["episode"], td["candidate_goals"])
    torch.testing.assert_close(q, torch.tensor([[1.0, 3.0, 8.0, 5.0]]) + 2.0)  # mean bias of the twins = 2
    out = QSelection(sac, temperature=0.1, seed=0)(td)
    assert out["curriculum_goal"][0, 0] == 8.0


def test_aim_q_weights():
    sac, aim = FakeSAC(), FakeAIM()
    td = candidates(GOALS, [[True] * 4])
    # q_weight * (g_x + 2) - aim_weight * f(s0, g) = 10 (g_x + 2) + g_x: largest for the largest g_x
    out = AIMQSelection(sac, aim, temperature=0.0, seed=0)(td.clone())
    assert out["curriculum_goal"][0, 0] == 8.0
    # a negative Q weight flips the preference to the lowest-valued candidate
    out = AIMQSelection(sac, aim, q_weight=-10.0, aim_weight=0.0, temperature=0.0)(td.clone())
    assert out["curriculum_goal"][0, 0] == 1.0
    # the probabilities: softmax((w_q Q(g) - w_aim f(s0, g)) / T), Q = g_x + 2, -f(s0, g) = g_x
    out = AIMQSelection(sac, aim, q_weight=0.5, aim_weight=-2.0, temperature=2.0)(td.clone())
    x = torch.tensor([1.0, 3.0, 8.0, 5.0])
    torch.testing.assert_close(out["selection_probs"][0], torch.softmax((0.5 * (x + 2) - 2.0 * x) / 2.0, 0))


def test_maze_progress_prefers_the_candidate_farthest_along_the_maze():
    # on the U: the start's cell, the bend (3 cell steps on), the top right (4), a point in the inner wall
    goals = [[[0.0, 0.0], [8.0, 4.0], [8.0, 8.0], [2.0, 4.0]]]
    sel = MazeProgressSelection(spec="PointUMaze", seed=0)
    probs = sel(candidates(goals, [[True] * 4]))["selection_probs"][0]
    torch.testing.assert_close(probs, torch.tensor([1.0, 20.085537, 54.59815, 0.0]) / 75.68369)  # softmax(0, 3, 4)
    argmax = MazeProgressSelection(spec="PointUMaze", temperature=0.0)(candidates(goals, [[True] * 4]))
    torch.testing.assert_close(argmax["curriculum_goal"], torch.tensor([[8.0, 8.0]]))
    # Euclidean distance would rank the bend (8.9 from the start) above the final goal's corridor (8.0)
    near_goal = [[[8.0, 4.0], [1.0, 8.0]]]
    assert MazeProgressSelection(spec="PointUMaze", temperature=0.0)(
        candidates(near_goal, [[True, True]]))["curriculum_goal"][0].tolist() == [1.0, 8.0]
    assert isinstance(make_selector("progress", spec="PointUMaze", temperature=0.0), MazeProgressSelection)


def test_novelty_prefers_the_candidate_farthest_from_where_the_episode_went():
    # the episode stayed at the U's start (0, 0): the start's corridor, the bend, the final goal, the start itself
    goals = [[[4.0, 0.0], [8.0, 4.0], [0.0, 8.0], [0.0, 0.0]]]
    td = candidates(goals, [[True] * 4])
    td["heatmap"] = heatmap_at([[0.0, 0.0]])
    d = distance_to_drawing(td["heatmap"], td["candidate_goals"], GEOMETRY)[0]
    assert d[3] < 1.0 < d[0] < d[2] and d[0] < d[1]  # it reads distances, not the maze: the goal is nearest
    probs = NoveltySelection(geometry=GEOMETRY, seed=0)(td.clone())["selection_probs"][0]
    torch.testing.assert_close(probs, torch.softmax(d, 0))
    argmax = NoveltySelection(geometry=GEOMETRY, temperature=0.0)(td.clone())
    torch.testing.assert_close(argmax["curriculum_goal"], torch.tensor([[8.0, 4.0]]))
    # a blank heatmap (nothing drawn): no preference
    blank = td.clone()
    blank["heatmap"] = torch.ones_like(blank["heatmap"])
    torch.testing.assert_close(NoveltySelection(geometry=GEOMETRY)(blank)["selection_probs"][0], torch.full((4,), 0.25))
    sel = make_selector("novelty", geometry=GEOMETRY, spec="PointUMaze", temperature=0.0)
    assert isinstance(sel, NoveltySelection) and sel.temperature == 0.0


def test_a_new_selector_is_one_class():
    class Nearest(ScoreSelection):
        def scores(self, tensordict, goals):
            return -goals.norm(dim=-1)

    register_selector("nearest", Nearest)
    try:
        sel = make_selector("nearest", temperature=0.0)
        assert sel(candidates(GOALS, [[True] * 4]))["curriculum_goal"][0, 0] == 1.0
    finally:
        SELECTORS.pop("nearest")
    with pytest.raises(ValueError, match="Did you mean 'aim_q'"):
        make_selector("aim-q")
    with pytest.raises(TypeError, match="must be a GoalSelection subclass"):
        register_selector("bad", dict)
    assert issubclass(AverageSelection, GoalSelection)


def test_selector_in_compose_and_on_replay_buffer():
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import Compose

    td = candidates(GOALS * 3, [[True, False, True, False]] * 3)
    out = Compose(AverageSelection(seed=0))(td.clone())
    torch.testing.assert_close(out["curriculum_goal"], torch.tensor([[4.5, 0.0]] * 3))
    rb = ReplayBuffer(storage=LazyTensorStorage(10))
    rb.append_transform(AverageSelection(seed=0))
    rb.extend(td)
    sample = rb.sample(4)
    torch.testing.assert_close(sample["curriculum_goal"], torch.tensor([[4.5, 0.0]] * 4))


def _cold(cls):
    """Each score selector at temperature 0 (an arg-max) on the fake networks and the U maze."""
    nets = AgentNetworks(sac_loss=FakeSAC(), aim_loss=FakeAIM())
    if cls is MazeProgressSelection:
        return cls(spec="PointUMaze", temperature=0, seed=0)
    if cls is NoveltySelection:
        return cls(geometry=GEOMETRY, temperature=0, seed=0)
    return cls.from_networks(nets, temperature=0, seed=0)


@pytest.mark.parametrize("cls", [AIMSelection, QSelection, AIMQSelection, MazeProgressSelection, NoveltySelection])
def test_score_selectors_in_compose_and_on_replay_buffer(cls):
    """Every score selector prefers (9, 8) to (8, 1) to (3, 0) to (0.5, 0) for an episode at the
    start (AIM: farther from the start; Q = g_x; along the U, which runs right along the bottom, up
    the right side and back left along the top, one cell further each; farther from the heatmap at
    (0, 0)): it picks (9, 8), or (8, 1) with (9, 8) invalid; the same inside a ``Compose`` and as a
    transform of a replay buffer, whose stored episodes and heatmaps it reads back."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.envs import Compose

    goals = [[[0.5, 0.0], [3.0, 0.0], [9.0, 8.0], [8.0, 1.0]]] * 3
    td = candidates(goals, [[True, True, True, True], [True, True, False, True], [True, True, True, True]])
    td["heatmap"] = heatmap_at([[0.0, 0.0]] * 3)
    expected = torch.tensor([[9.0, 8.0], [8.0, 1.0], [9.0, 8.0]])
    out = Compose(_cold(cls))(td.clone())
    torch.testing.assert_close(out["curriculum_goal"], expected)
    assert out["selection_probs"].tolist() == [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]
    rb = ReplayBuffer(storage=LazyTensorStorage(10), batch_size=5)
    rb.append_transform(_cold(cls))
    rb.extend(td)
    sample = rb.sample()
    rows = (sample["candidate_valid"].all(-1)).tolist()
    for goal, full in zip(sample["curriculum_goal"].tolist(), rows, strict=True):
        assert goal == ([9.0, 8.0] if full else [8.0, 1.0])


def test_selectors_are_exported_from_pidcrl_transforms():
    import pidcrl.transforms as transforms
    from pidcrl.transforms import goal_selection

    for name in ("GoalSelection", "ScoreSelection", "AverageSelection", "AIMSelection", "QSelection", "AIMQSelection",
                 "MazeProgressSelection", "NoveltySelection", "SELECTORS", "register_selector", "make_selector"):
        assert getattr(transforms, name) is getattr(goal_selection, name) and name in transforms.__all__


def test_average_moved_out_of_a_wall_with_project_to_free():
    from pidcrl.mazes import get_maze

    u = get_maze("PointUMaze")
    # one valid candidate in each corridor of the U: their mean lies in the wall between them
    across = candidates([[[2.0, 0.5], [2.0, 6.5], [9.0, 9.0]]], [[True, True, False]])
    plain = AverageSelection(seed=0)(across.clone())["curriculum_goal"]
    torch.testing.assert_close(plain, torch.tensor([[2.0, 3.5]]))
    assert not u.is_free(plain.numpy()).any()
    moved = AverageSelection(spec=u, project_to_free=True, seed=0)(across.clone())["curriculum_goal"]
    torch.testing.assert_close(moved, torch.tensor([[2.0, 1.6]]))  # the nearest point 0.4 (the agent's radius) off it
    # a mean in free space is left as it is, even nearer a wall than the agent's centre can get
    along = candidates([[[1.0, 1.7], [3.0, 1.9]]], [[True, True]])
    torch.testing.assert_close(AverageSelection(spec=u, project_to_free=True)(along)["curriculum_goal"],
                               torch.tensor([[2.0, 1.8]]))
    with pytest.raises(ValueError, match="needs the maze"):
        AverageSelection(project_to_free=True)


def test_make_selector_refuses_a_setting_no_selector_takes():
    from pidcrl.transforms.goal_selection import make_selector

    assert isinstance(make_selector("average", temperature=2.0, seed=0), AverageSelection)  # a shared setting
    with pytest.raises(TypeError, match="'temprature'"):
        make_selector("average", temprature=2.0)
