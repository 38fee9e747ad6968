import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, RewardSum, SerialEnv
from torchrl.envs.utils import check_env_specs

from pidcrl.curricula import (OUTPACE, AgentNetworks, Curriculum, KernelGoalClassifier, NoCurriculum, OutpaceConfig,
                              candidate_states, episode_positions, make_curriculum)
from pidcrl.curricula.meta_nml import MetaNMLClassifier
from pidcrl.dataset import DatasetError, TrajectoryRecorder, load_trajectories
from pidcrl.envs.torchrl_env import make_env
from pidcrl.mazes import get_maze
from pidcrl.objectives import AIMLoss, make_aim_potential
from pidcrl.transforms import CurriculumGoal

U = get_maze("PointUMaze")


def _episodes(paths):
    """Whole episodes [B, T] from position sequences [B, T + 1, 2]."""
    paths = torch.as_tensor(paths, dtype=torch.float32)
    b, n, _ = paths.shape
    return TensorDict({"achieved_goal": paths[:, :-1], "desired_goal": torch.zeros(b, n - 1, 2),
                       ("next", "achieved_goal"): paths[:, 1:]}, [b, n - 1])


def _corridor_path(end_x, n=101):
    """From the start along the bottom corridor to (end_x, 0)."""
    x = torch.linspace(0, end_x, n)
    return torch.stack([x, torch.zeros(n)], -1)


def test_candidates_are_last_half_every_4th_plus_final():
    pos = torch.arange(101.0)[:, None].expand(101, 2)[None]
    c = candidate_states(pos, stride=4)[0, :, 0]
    assert c.tolist() == [50.0, 54.0, 58.0, 62.0, 66.0, 70.0, 74.0, 78.0, 82.0, 86.0, 90.0, 94.0, 98.0, 100.0]
    np.testing.assert_array_equal(episode_positions(_episodes(pos))[0], pos[0])


def test_kernel_classifier_is_calibrated():
    neg = torch.stack([torch.linspace(0, 8, 200), torch.zeros(200)], -1)
    pos = torch.tensor([0.0, 8.0]) + 0.5 * torch.randn(200, 2, generator=torch.Generator().manual_seed(0))
    p = KernelGoalClassifier().fit(pos, neg).prob(torch.tensor([[4.0, 0.0], [0.0, 8.0], [8.0, 8.0]]))
    assert p[0] < 0.05 and p[1] > 0.95 and abs(p[2] - 0.5) < 1e-3


def test_meta_nml_ranks_goal_region_above_visited_states():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    neg = torch.rand(400, 2, generator=g) * torch.tensor([10.0, 2.0]) - 1.0
    pos = torch.tensor([0.0, 8.0]) + 0.5 * torch.randn(400, 2, generator=g)
    clf = MetaNMLClassifier(U, hidden=(32, 32), epochs=150, generator=g).fit(pos, neg)
    p = clf.prob(torch.tensor([[4.0, 0.0], [0.0, 8.0]]))
    assert ((p > 0) & (p < 1)).all() and p[1] > p[0]


def test_cost_prefers_states_nearer_the_goal_than_the_start():
    cur = OUTPACE(U, OutpaceConfig(distance_weight=0.0), seed=0)
    # one path climbs the right corridor towards the goal side, the other stays near the start
    up = torch.cat([_corridor_path(8, 51), torch.stack([torch.full((50,), 8.0), torch.linspace(0, 8, 51)[1:]], -1)])
    near = _corridor_path(1)
    cands, cost = cur.candidate_costs(torch.stack([up, near]), None)
    far_end, start_end = cost[0, -1], cost[1, -1]  # final states: (8, 8) vs (1, 0)
    assert far_end < start_end


def test_aim_distance_term_lowers_the_cost_of_temporally_far_states():
    potential = make_aim_potential(U, hidden=())
    aim = AIMLoss(potential)
    with torch.no_grad():  # f(s0, g) = -x_g: goals further right are "further" from the start
        for p in aim.parameters():
            p.zero_()
        [w for n, w in aim.named_parameters() if n.endswith("weight")][0][0, 2] = -1.0
    paths = torch.stack([_corridor_path(2), _corridor_path(6)])
    base = OUTPACE(U, OutpaceConfig(distance_weight=0.0)).candidate_costs(paths, None)[1]
    with_d = OUTPACE(U, OutpaceConfig(distance_weight=1.0)).candidate_costs(paths, AgentNetworks(None, aim))[1]
    assert (with_d[1, -1] - base[1, -1]) < (with_d[0, -1] - base[0, -1])


def test_refresh_keeps_the_top_k_trajectories_best_states_and_picks_are_clipped():
    cfg = OutpaceConfig(top_k=3, refresh_every=5, distance_weight=0.0, goal_noise=50.0)
    cur = OUTPACE(U, cfg, seed=0)
    ends = [0.5, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    paths = torch.stack([_corridor_path(e) for e in ends])
    goals = cur.next_goals(_episodes(paths), AgentNetworks(None, None))
    assert cur.goal_set.shape == (3, 2)
    # the three trajectories reaching furthest right (least visited, nearest the goal side) win
    assert sorted(cur.goal_set[:, 0].tolist()) == pytest.approx([5.0, 6.0, 7.0], abs=1e-4)
    # each trajectory's best state: manual check of the minimum over its candidates
    cands, cost = cur.candidate_costs(paths, None)
    assert torch.equal(cur.goal_set[0], cands[cost.min(1).values.argmin(), cost[cost.min(1).values.argmin()].argmin()])
    # huge noise: every pick is clipped into the goal bounds
    assert U.in_bounds(goals.numpy()).all()
    assert ((goals == torch.tensor(U.goal_low)) | (goals == torch.tensor(U.goal_high))).any()


def test_refresh_schedule_and_initial_goals():
    cur = OUTPACE(U, OutpaceConfig(refresh_every=4, top_k=2, goal_noise=0.0), seed=0)
    torch.testing.assert_close(cur.initial_goals(2), torch.tensor([[0.0, 8.0]] * 2))
    two = _episodes(torch.stack([_corridor_path(3), _corridor_path(4)]))
    g = cur.next_goals(two, AgentNetworks(None, None))  # 2 episodes seen: no refresh yet
    torch.testing.assert_close(g, torch.tensor([[0.0, 8.0]] * 2))
    cur.next_goals(two, AgentNetworks(None, None))  # 4 seen: refresh
    first = cur.goal_set.clone()
    cur.next_goals(_episodes(torch.stack([_corridor_path(8), _corridor_path(8)])), AgentNetworks(None, None))
    torch.testing.assert_close(cur.goal_set, first)  # 6 seen: not yet
    cur.next_goals(_episodes(torch.stack([_corridor_path(8), _corridor_path(8)])), AgentNetworks(None, None))
    assert not torch.equal(cur.goal_set, first)  # 8 seen: refreshed
    assert len(cur.pool) == 8


def test_no_curriculum_and_factory():
    assert isinstance(make_curriculum("none", U), NoCurriculum)
    g = make_curriculum("none", U).next_goals(_episodes(torch.zeros(3, 5, 2)), None)
    torch.testing.assert_close(g, torch.tensor([[0.0, 8.0]] * 3))
    with pytest.raises(ValueError, match="unknown curriculum"):
        make_curriculum("outpac", U)


@pytest.mark.parametrize("num_envs", [1, 3])
def test_curriculum_goal_transform(num_envs):
    env = make_env(U, num_envs=num_envs, seed=0)
    t = CurriculumGoal(U)
    env.append_transform(t)
    check_env_specs(env)
    goals = torch.tensor([[0.0, 0.2], [8.0, 0.0], [1.0, 1.0]])[:num_envs]
    t.set_goals(goals)
    still = lambda td: td.set("action", torch.zeros(num_envs, 2))  # noqa: E731  (stay at the start)
    td = env.rollout(5, still, break_when_any_done=False)
    torch.testing.assert_close(td["desired_goal"], goals[:, None].expand(num_envs, 5, 2))
    torch.testing.assert_close(td["next", "desired_goal"], td["desired_goal"])
    dist = (td["next", "achieved_goal"] - td["next", "desired_goal"]).norm(dim=-1)
    assert torch.equal(td["next", "is_success"], dist <= 0.5)
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), (dist <= 0.5).float())
    assert td["next", "is_success"][0].all()  # the goal 0.2 from the start is reached
    if num_envs > 1:
        assert not td["next", "is_success"][1].any()


def test_curriculum_goal_partial_reset_in_a_compose():
    """Inside a ``Compose``: a partial reset gives the new goals to the copies it resets and leaves
    the others theirs (as a collector's ``step_and_maybe_reset`` does after a copy's episode ends)."""
    env = make_env(U, num_envs=3, seed=0)
    t = CurriculumGoal(U)
    env.append_transform(Compose(t, RewardSum()))
    check_env_specs(env)
    first, second = torch.tensor([[1.0, 0.0], [8.0, 0.0], [8.0, 8.0]]), torch.tensor([[2.0, 0.0], [4.0, 0.0], [0.0, 8.0]])
    t.set_goals(first)
    td = env.rand_step(env.reset())
    torch.testing.assert_close(td["next", "desired_goal"], first)
    t.set_goals(second)
    after = td["next"].clone().set("_reset", torch.tensor([[True], [False], [True]]))
    goals = env.reset(after)["desired_goal"]
    torch.testing.assert_close(goals, torch.stack([second[0], first[1], second[2]]))


def test_curriculum_goal_on_a_serial_env():
    """On a ``SerialEnv`` of single envs (batch ``[2, 1]``): one goal per copy, given as ``[2, 2]``,
    success and reward for each copy's own goal; the random walk after success runs per copy."""
    env = SerialEnv(2, lambda: make_env("PointUMaze")).append_transform(
        CurriculumGoal(U, random_walk=1.0, random_walk_every=2, seed=0))
    t = env.transform
    check_env_specs(env)
    goals = torch.tensor([[0.0, 0.2], [8.0, 0.0]])  # the first 0.2 from the start: reached at once
    t.set_goals(goals, anchors=torch.tensor([[[4.0, 0.0]], [[8.0, 4.0]]]))
    still = lambda td: td.set("action", torch.zeros(2, 1, 2))  # noqa: E731
    td = env.rollout(6, still, break_when_any_done=False)
    torch.testing.assert_close(td["desired_goal"][:, 0, 0], goals)
    assert td["next", "is_success"][0, 0, 0] and not td["next", "is_success"][1].any()
    walk = td["next", "desired_goal"][0, 0, 1:]  # copy 0 walks about its anchor (4, 0) after success
    assert not torch.equal(walk[-1], goals[0]) and ((walk[-1] - torch.tensor([4.0, 0.0])).abs() <= 1.0).all()
    torch.testing.assert_close(td["next", "desired_goal"][1, 0], goals[1].expand(6, 2))  # copy 1 keeps its goal
    env.close()


def test_recording_round_trip_and_interrupted_write(tmp_path):
    path = tmp_path / "data"
    pos = torch.randn(2, 101, 2)
    with TrajectoryRecorder(path, maze="PointUMaze", seed=3, horizon=100) as rec:
        rec.append(positions=pos, goals=torch.ones(2, 2), next_goals=torch.zeros(2, 2), step=100)
        rec.append(positions=pos + 1, goals=torch.ones(2, 2), next_goals=torch.zeros(2, 2), step=200)
    size = (path / "episodes.bin").stat().st_size
    with open(path / "episodes.bin", "ab") as f:  # a write cut short by a kill
        f.write(b"\0" * 100)
    td = load_trajectories(path)
    assert td.batch_size == (4,) and td["episode"].tolist() == [0, 1, 2, 3]
    torch.testing.assert_close(td["positions"][2:], pos + 1)
    assert td["step"].tolist() == [100, 100, 200, 200] and td["meta"]["maze"] == "PointUMaze"
    with TrajectoryRecorder(path, maze="PointUMaze", seed=3, horizon=100) as rec:  # resume appending
        assert (path / "episodes.bin").stat().st_size == size and rec.num_episodes == 4
        rec.append(positions=pos, goals=torch.ones(2, 2), next_goals=torch.zeros(2, 2), step=300)
    assert load_trajectories(path)["episode"].tolist() == [0, 1, 2, 3, 4, 5]
    with pytest.raises(DatasetError, match="another run"):
        TrajectoryRecorder(path, maze="PointNMaze", seed=3, horizon=100)


def test_dataset_schema_errors(tmp_path):
    with pytest.raises(DatasetError, match="not a pidcrl trajectory dataset"):
        load_trajectories(tmp_path)
    TrajectoryRecorder(tmp_path / "d", maze="PointUMaze", seed=0, horizon=5).close()
    meta = (tmp_path / "d" / "meta.json")
    meta.write_text(meta.read_text().replace('"schema_version": 1', '"schema_version": 99'))
    with pytest.raises(DatasetError, match="schema version 99.*re-record"):
        load_trajectories(tmp_path / "d")


def test_random_walk_goals_after_success():
    env = make_env(U, num_envs=2, seed=0)
    t = CurriculumGoal(U, random_walk=2.5, random_walk_every=10, seed=0)
    env.append_transform(t)
    check_env_specs(env)
    t.set_goals(torch.tensor([[0.0, 0.0], [8.0, 8.0]]))  # copy 0 starts on its goal
    still = lambda td: td.set("action", torch.zeros(2, 2))  # noqa: E731
    td = env.rollout(25, still, break_when_any_done=False)
    g0 = td["next", "desired_goal"][0]
    # copy 0 succeeds at step 0, then walks: new goals at steps 0, 10, 20 (constant in between)
    changes = (g0[1:] != g0[:-1]).any(-1).nonzero().flatten().tolist()
    assert changes == [9, 19]
    assert (g0[0] != 0).any() and U.in_bounds(g0.numpy()).all()
    assert ((g0 - td["next", "achieved_goal"][0]).abs() <= 2.5 + 1e-5).all()
    torch.testing.assert_close(td["next", "desired_goal"][1], torch.tensor([[8.0, 8.0]] * 25))  # never succeeded
    td = env.rollout(3, still, break_when_any_done=False)  # a reset ends the walk
    torch.testing.assert_close(td["desired_goal"][0, 0], torch.tensor([0.0, 0.0]))


def test_random_walk_centres_on_the_nearest_anchor_and_resamples_when_reached():
    env = make_env(U, num_envs=1, seed=0)
    t = CurriculumGoal(U, random_walk=0.2, random_walk_every=50, resample_on_reach=True, seed=0)
    env.append_transform(t)
    check_env_specs(env)
    anchors = torch.tensor([[[8.0, 8.0], [1.0, 1.0], [float("nan"), float("nan")], [8.0, 0.0]]])
    t.set_goals(torch.tensor([[0.0, 0.0]]), anchors)  # the agent starts on its goal
    still = lambda td: td.set("action", torch.zeros(1, 2))  # noqa: E731
    td = env.rollout(20, still, break_when_any_done=False)
    g = td["next", "desired_goal"][0]
    assert ((g - torch.tensor([1.0, 1.0])).abs() <= 0.2 + 1e-5).all()  # around the nearest anchor, not the agent
    assert not (g - td["next", "achieved_goal"][0]).norm(dim=-1).le(0.5).any()  # never reached: not resampled
    assert (g == g[0]).all()
    # a walk goal next to the agent is reached at once and resampled at every step
    t.set_goals(torch.tensor([[0.0, 0.0]]), torch.tensor([[[0.0, 0.0]]]))
    td = env.rollout(5, still, break_when_any_done=False)
    g = td["next", "desired_goal"][0]
    assert (g[1:] != g[:-1]).any(-1).all()
    # without anchors the walk centres on the agent (the default)
    t.set_goals(torch.tensor([[0.0, 0.0]]))
    td = env.rollout(5, still, break_when_any_done=False)
    assert ((td["next", "desired_goal"][0] - td["next", "achieved_goal"][0]).abs() <= 0.2 + 1e-5).all()


def test_shipped_teacher_dataset_loads():
    from pathlib import Path

    td = load_trajectories(Path(__file__).parents[1] / "data" / "teacher" / "PointUMaze-outpace-seed0")
    assert td.batch_size == (400,) and td["meta"]["maze"] == "PointUMaze"
    assert U.is_free(td["positions"].reshape(-1, 2).numpy(), margin=0.4 - 1e-4).all()
    torch.testing.assert_close(td["next_goal"][:-1], td["goal"][1:])


@pytest.mark.parametrize("classifier", ["kernel", "meta_nml"])
def test_outpace_state_dict_resumes_bit_for_bit(classifier):
    """A resumed OUTPACE (state through a checkpoint file, into a fresh process-like instance)
    proposes the goals of an uninterrupted one: the meta-NML classifier's parameters and
    optimiser state carry over between refreshes, so they are part of the state."""
    import io

    cfg = OutpaceConfig(classifier=classifier, refresh_every=2, top_k=2, nml_hidden=(16, 16), nml_epochs=3)
    g = torch.Generator().manual_seed(0)
    batches = [_episodes(torch.stack([_corridor_path(float(e), 21) for e in torch.rand(2, generator=g) * 8]))
               for _ in range(6)]
    nets = AgentNetworks(None, None)

    def fresh():
        torch.manual_seed(0)  # as train() seeds torch before building the curriculum
        return OUTPACE(U, cfg, seed=0)

    reference = fresh()
    expected = [reference.next_goals(b, nets) for b in batches]
    interrupted = fresh()
    for b in batches[:3]:
        interrupted.next_goals(b, nets)
    buf = io.BytesIO()
    torch.save(interrupted.state_dict(), buf)
    buf.seek(0)
    resumed = fresh()
    resumed.load_state_dict(torch.load(buf, weights_only=False))
    for b, want in zip(batches[3:], expected[3:], strict=True):
        assert torch.equal(resumed.next_goals(b, nets), want)
    assert torch.equal(resumed.goal_set, reference.goal_set)
    if classifier == "meta_nml":
        for name, value in reference.classifier.params.items():
            assert torch.equal(resumed.classifier.params[name], value), name
        probe = torch.tensor([[4.0, 0.0], [8.0, 8.0]])  # and the next refresh (which also steps the optimiser)
        p_ref = reference.classifier.fit(probe, probe).prob(probe)
        assert torch.equal(resumed.classifier.fit(probe, probe).prob(probe), p_ref)


def test_a_new_curriculum_is_one_registered_class():
    from pidcrl.config import TrainConfig
    from pidcrl.curricula import CURRICULA, register_curriculum

    class Corner(Curriculum):
        name = "corner"

        def next_goals(self, episodes, networks, prepared=None):
            return torch.tensor([[8.0, 0.0]]).expand(episodes.shape[0], 2).clone()

    register_curriculum("corner", Corner)
    try:
        TrainConfig(curriculum="corner").validate()
        cur = make_curriculum("corner", U, seed=0)
        torch.testing.assert_close(cur.next_goals(_episodes(torch.zeros(2, 5, 2)), None), torch.tensor([[8.0, 0.0]] * 2))
        with pytest.raises(ValueError, match="registered already"):
            register_curriculum("corner", Corner)
        assert isinstance(make_curriculum("outpace", U, outpace=OutpaceConfig(top_k=3)), OUTPACE)
    finally:
        CURRICULA.pop("corner")
