import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from pidcrl.envs.torchrl_env import make_env
from pidcrl.geometry import PixelGeometry
from pidcrl.image import MarkerStatus, draw_goal, draw_heatmap, non_white
from pidcrl.mazes import MAZES
from pidcrl.transforms import MarkerRecovery, PathMask, TrajectoryHeatmap

U = MAZES["PointUMaze"]
GU = PixelGeometry.from_maze(U)


def full_chain(spec, geometry, k=4):
    return Compose(
        TrajectoryHeatmap(geometry, goal_key="desired_goal"),
        PathMask(geometry, k=k, seed=0),
        MarkerRecovery(geometry, spec),
    )


# ------------------------------------------------------------------------------ env
@pytest.mark.parametrize("num_envs", [1, 3])
def test_heatmap_on_env_check_specs_and_matches_offline(maze, num_envs):
    g = PixelGeometry.from_maze(maze)
    env = make_env(maze, num_envs=num_envs, seed=0).append_transform(TrajectoryHeatmap(g))
    check_env_specs(env)
    td = env.rollout(20)
    assert td["heatmap"].shape == (num_envs, 20, 3, *g.shape)
    # the heatmap after step t is the offline heatmap of positions 0..t+1
    positions = torch.cat([td["achieved_goal"][:, :1], td["next", "achieved_goal"]], 1)
    for t in (0, 7, 19):
        torch.testing.assert_close(td["next", "heatmap"][:, t], draw_heatmap(positions[:, : t + 2], g))
    torch.testing.assert_close(td["heatmap"][:, 0], draw_heatmap(positions[:, :1], g))


def test_heatmap_resets_with_the_episode():
    env = make_env(U, num_envs=2, seed=0).append_transform(TrajectoryHeatmap(GU))
    td = env.rollout(110, break_when_any_done=False)  # horizon 100: auto reset at step 100
    assert td["is_init"][:, 100].all()
    torch.testing.assert_close(td["heatmap"][:, 100], draw_heatmap(td["achieved_goal"][:, 100:101], GU))


def test_heatmap_partial_reset_respects_reset_mask():
    t = TrajectoryHeatmap(GU)
    env = make_env(U, num_envs=3, seed=0).append_transform(t)
    td = env.reset()
    for _ in range(5):
        td = step_mdp(env.rand_step(td))
    before = td["heatmap"].clone()
    td["_reset"] = torch.tensor([[True], [False], [True]])
    out = env.reset(td)
    torch.testing.assert_close(out["heatmap"][1], before[1])  # untouched
    for i in (0, 2):
        torch.testing.assert_close(out["heatmap"][i], draw_heatmap(out["achieved_goal"][i : i + 1], GU))


def _nmaze_with_heatmap():
    return make_env("PointNMaze").append_transform(TrajectoryHeatmap(PixelGeometry.from_maze(MAZES["PointNMaze"])))


@pytest.mark.parametrize("batched", [SerialEnv, ParallelEnv])
def test_heatmap_in_serial_and_parallel_env(batched):
    """The transform inside each worker's env: every copy draws its own trajectory."""
    g = PixelGeometry.from_maze(MAZES["PointNMaze"])
    env = batched(2, _nmaze_with_heatmap)
    try:
        check_env_specs(env)
        env.set_seed(0)
        td = env.rollout(5)
        assert td["heatmap"].shape == (2, 1, 5, 3, 64, 40)
        positions = torch.cat([td["achieved_goal"][:, :, :1], td["next", "achieved_goal"]], 2)  # [2, 1, 6, 2]
        for i in range(2):
            torch.testing.assert_close(td["next", "heatmap"][i, :, 4], draw_heatmap(positions[i], g))
        assert not torch.equal(td["next", "heatmap"][0], td["next", "heatmap"][1])  # two trajectories
    finally:
        env.close()


def test_chain_on_env_recovers_the_desired_goal(maze):
    g = PixelGeometry.from_maze(maze)
    env = make_env(maze, num_envs=2, seed=0).append_transform(full_chain(maze, g))
    check_env_specs(env)
    td = env.rollout(8)
    assert td["mask"].shape == (2, 8, 4, 1, *g.shape) and td["mask"].dtype == torch.bool
    assert (td["next", "candidate_status"] == MarkerStatus.OK).all() and td["next", "candidate_valid"].all()
    err = (td["next", "candidate_goals"] - td["next", "desired_goal"]).norm(dim=-1)
    assert err.max() <= g.pixel_size / 2
    drawn = non_white(td["next", "heatmap"]).unsqueeze(-3).unsqueeze(-3)  # [..., 1, 1, H, W]
    assert td["next", "mask"][drawn.expand_as(td["next", "mask"])].all()


def test_chain_in_serial_env():
    env = SerialEnv(2, lambda: make_env("PointUMaze").append_transform(full_chain(U, GU, k=2)))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "candidate_valid"].all()  # in each copy, the goal drawn in its images is recovered
    err = (td["next", "candidate_goals"] - td["next", "desired_goal"].unsqueeze(-2)).norm(dim=-1)
    assert err.max() <= GU.pixel_size / 2
    env.close()


def test_chain_outside_serial_env():
    env = SerialEnv(2, lambda: make_env("PointUMaze", num_envs=2))
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(env, full_chain(U, GU, k=2))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["heatmap"].shape == (2, 2, 3, 3, 64, 64) and td["mask"].shape == (2, 2, 3, 2, 1, 64, 64)
    env.close()


def test_env_must_reset_first_and_call_errors():
    t = TrajectoryHeatmap(GU)
    with pytest.raises(RuntimeError, match="reset"):
        t._step(TensorDict({}, [1]), TensorDict({"achieved_goal": torch.zeros(1, 2)}, [1]))
    with pytest.raises(RuntimeError, match="stateful on an env"):
        t._call(TensorDict({"achieved_goal": torch.zeros(1, 2)}, [1]))
    with pytest.raises(TypeError, match="PixelGeometry"):
        TrajectoryHeatmap(U)


# ---------------------------------------------------------------------- replay buffer
def episodes(n=4, T=40, seed=0):
    env = make_env(U, num_envs=n, seed=seed)
    return env.rollout(T)  # [n, T]


def test_heatmap_on_replay_buffer():
    data = episodes()
    rb = ReplayBuffer(storage=LazyTensorStorage(16), batch_size=3)
    rb.extend(data)  # 4 episodes of 40 steps
    rb.append_transform(TrajectoryHeatmap(GU, goal_key="desired_goal"))
    rb.append_transform(PathMask(GU, k=5, seed=3))
    rb.append_transform(MarkerRecovery(GU, U))
    sample = rb.sample()
    assert sample.batch_size == (3,)
    assert sample["heatmap"].shape == (3, 3, 64, 64) and sample["mask"].shape == (3, 5, 1, 64, 64)
    assert (sample["candidate_status"] == MarkerStatus.OK).all()
    torch.testing.assert_close(sample["candidate_goals"], sample["desired_goal"], atol=GU.pixel_size / 2, rtol=0)
    # the stored data is unchanged (a buffer transform's output is not stored)
    assert "heatmap" not in rb.storage[0].keys()


def test_heatmap_forward_matches_functions_and_valid_key():
    data = episodes(n=3, T=30)
    t = TrajectoryHeatmap(GU, goal_key="desired_goal")
    out = t(data.clone())
    assert out.batch_size == (3,)
    expected = draw_goal(draw_heatmap(data["achieved_goal"], GU), data["desired_goal"][:, -1], GU)
    torch.testing.assert_close(out["heatmap"], expected)
    torch.testing.assert_close(out["step_count"], data["step_count"][:, -1])
    # a single episode [T]
    assert t(data[0].clone())["heatmap"].shape == (3, 64, 64)
    # padded episodes: only the valid steps count; the summary is the last valid step
    data["valid"] = torch.arange(30).expand(3, 30) < torch.tensor([[10], [20], [30]])
    tv = TrajectoryHeatmap(GU, in_key=("next", "achieved_goal"), valid_key="valid")
    outv = tv(data.clone())
    for i, n in enumerate((10, 20, 30)):
        torch.testing.assert_close(outv["heatmap"][i], draw_heatmap(data["next", "achieved_goal"][i, :n], GU))
        assert outv["step_count"][i] == data["step_count"][i, n - 1]
    with pytest.raises(ValueError, match="time dimension"):
        t(data[0, 0].clone())


def test_path_mask_and_marker_recovery_direct_calls():
    imgs = draw_goal(torch.ones(2, 3, 64, 64), torch.tensor([[8.0, 8.0], [0.0, 0.0]]), GU)
    td = TensorDict({"heatmap": imgs}, [2])
    a = PathMask(GU, k=3, seed=11)(td.clone())["mask"]
    b = PathMask(GU, k=3, seed=11)(td.clone())["mask"]
    assert a.shape == (2, 3, 1, 64, 64) and torch.equal(a, b)
    # k candidate images per heatmap, as the diffusion model returns them
    gen = TensorDict({"generated": imgs[:, None].expand(2, 4, 3, 64, 64)}, [2])
    out = MarkerRecovery(GU, U, in_key="generated", out_keys=("g", "v", "s"))(gen)
    assert out["g"].shape == (2, 4, 2) and out["v"].all() and (out["s"] == MarkerStatus.OK).all()
    drawn = torch.tensor([[8.0, 8.0], [0.0, 0.0]])[:, None].expand(2, 4, 2)
    assert (out["g"] - drawn).abs().max() <= GU.pixel_size / 2  # each image's own marker
    with pytest.raises(ValueError, match="out_keys"):
        MarkerRecovery(GU, U, out_keys=("a", "b"))
    with pytest.raises(ValueError, match="random_fraction"):
        PathMask(GU, random_fraction=3.0)
