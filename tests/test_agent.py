import torch
from tensordict import TensorDict

from pidcrl.agent import SACConfig, make_her_replay_buffer, make_sac_agent
from pidcrl.envs.torchrl_env import make_env
from pidcrl.mazes import get_maze
from pidcrl.networks import position_scaler
from pidcrl.objectives import AIMLoss, make_aim_potential
from pidcrl.train import STORED_KEYS, sample_batches


def _episode(n, goal=(9.0, 9.0), y=0.0):
    """An episode along x = 0, 1, .., n at height ``y`` (which tells episodes apart), aiming at ``goal``."""
    ag = torch.stack([torch.arange(n + 1, dtype=torch.float32), torch.full((n + 1,), float(y))], -1)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict({
        "observation": torch.zeros(n, 6), "achieved_goal": ag[:-1], "desired_goal": torch.tensor(goal).expand(n, 2),
        "action": torch.zeros(n, 2),
        "next": {"observation": torch.zeros(n, 6), "achieved_goal": ag[1:], "desired_goal": torch.tensor(goal).expand(n, 2),
                 "reward": torch.zeros(n, 1), "done": done, "terminated": torch.zeros(n, 1, dtype=torch.bool),
                 "truncated": done.clone(), "is_success": torch.zeros(n, dtype=torch.bool)},
    }, [n])


def test_her_relabels_with_future_achieved_goals():
    spec = get_maze("PointUMaze")
    rb = make_her_replay_buffer(spec, SACConfig(her_ratio=1.0, buffer_size=100, batch_size=64))
    rb.extend(_episode(10))
    rb.extend(_episode(10, goal=(-1.0, -1.0)).apply(lambda x: x))  # second episode, other goal
    batch, info = rb.sample(64, return_info=True)
    idx = torch.as_tensor(info["index"]).flatten()
    step = idx % 10  # both episodes have achieved x = 1..10 at next states
    goal_x = batch["desired_goal"][:, 0]
    assert (goal_x >= step + 1).all() and (goal_x <= 10).all()  # a future next-achieved goal of the same episode
    assert (batch["desired_goal"][:, 1] == 0).all()
    torch.testing.assert_close(batch["next", "desired_goal"], batch["desired_goal"])
    # the reward is recomputed: success exactly where the goal is this transition's next achieved goal
    expected = (goal_x == step + 1).float().unsqueeze(-1)
    torch.testing.assert_close(batch["next", "reward"], expected)


def test_her_buffer_relabels_within_the_episode_after_wrapping_around():
    """Once the storage wraps (what ``_HERReplayBuffer`` is for), overwritten and split episodes
    still relabel with future achieved goals of their own episode."""
    spec = get_maze("PointUMaze")
    rb = make_her_replay_buffer(spec, SACConfig(her_ratio=1.0, buffer_size=25))
    torch.manual_seed(0)
    for k in range(6):
        rb.extend(_episode(10, y=k))
        batch = rb.sample(200)
        assert len(rb) == min(10 * (k + 1), 25) and batch["desired_goal"].shape == (200, 2)
        own = batch["achieved_goal"]
        assert (batch["desired_goal"][:, 1] == own[:, 1]).all(), f"after episode {k}: a goal from another episode"
        assert ((batch["desired_goal"][:, 0] >= own[:, 0] + 1) & (batch["desired_goal"][:, 0] <= 10)).all()
        torch.testing.assert_close(batch["next", "reward"],
                                   (batch["desired_goal"] == batch["next", "achieved_goal"]).all(-1, keepdim=True).float())


def test_mark_success_terminal_sets_exact_flags_at_the_success_radius():
    from pidcrl.train import mark_success_terminal

    # next positions just inside, just outside, exactly at kappa = 0.5 from the goal (0, 0), and far;
    # the step before lies on the other side of the radius, and the stale env flags are the opposite
    nxt = torch.tensor([[0.499, 0.0], [0.501, 0.0], [0.0, 0.5], [3.0, 4.0]])
    batch = TensorDict({"achieved_goal": torch.tensor([[3.0, 0.0], [0.0, 0.0], [0.0, 3.0], [0.0, 0.0]]),
                        "desired_goal": torch.zeros(4, 2),
                        "next": {"achieved_goal": nxt, "desired_goal": torch.zeros(4, 2),
                                 "terminated": torch.tensor([[False], [True], [False], [True]]),
                                 "truncated": torch.tensor([[False], [False], [False], [True]]),
                                 "done": torch.tensor([[False], [True], [False], [True]])}}, [4])
    mark_success_terminal(batch, get_maze("PointUMaze").distance_threshold)
    assert batch["next", "terminated"].flatten().tolist() == [True, False, True, False]
    assert batch["next", "done"].flatten().tolist() == [True, False, True, True]  # success or truncated
    assert batch["next", "truncated"].flatten().tolist() == [False, False, False, True]  # kept


def test_sample_batches_keep_her_ratio_per_batch():
    spec = get_maze("PointUMaze")
    rb = make_her_replay_buffer(spec, SACConfig(her_ratio=0.5, buffer_size=1000, batch_size=50))
    for _ in range(20):
        rb.extend(_episode(10))
    batches = sample_batches(rb, 8, 50)
    assert len(batches) == 8 and all(len(b) == 50 for b in batches)
    # the episodes aim at (9, 9); HER's goals are achieved positions, at height 0
    relabelled = [int((b["desired_goal"][:, 1] != 9.0).sum()) for b in batches]
    assert sum(relabelled) == 200  # her_ratio of the whole sample
    assert all(10 < r < 40 for r in relabelled)  # shuffled: no batch is all-relabelled or all-original


def _chain_batch(spec, n=256):
    x = torch.rand(n) * 7.0
    s = torch.stack([x, torch.zeros(n)], -1)
    s_next = s + torch.tensor([1.0, 0.0])
    return TensorDict({"achieved_goal": s, ("next", "achieved_goal"): s_next,
                       "desired_goal": torch.tensor([8.0, 0.0]).expand(n, 2)}, [n])


def test_aim_potential_increases_towards_goal_on_a_chain():
    torch.manual_seed(0)
    spec = get_maze("PointUMaze")
    loss = AIMLoss(make_aim_potential(spec), penalty_coef=10.0, margin=0.1)
    opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
    for _ in range(400):
        opt.zero_grad()
        loss(_chain_batch(spec))["loss_aim"].backward()
        opt.step()
    xs = torch.arange(0.0, 9.0)
    f = loss.potential(torch.stack([xs, torch.zeros(9)], -1), torch.tensor([8.0, 0.0]).expand(9, 2)).squeeze(-1)
    assert (f[1:] > f[:-1]).all(), f
    # the reward's normalisation comes from the goal and policy states AIM was trained on
    batch = _chain_batch(spec)
    loss.goal_noise_std = 0.0  # exact goal samples, to check the statistics
    loss.update_reward_normalisation(batch)
    with torch.no_grad():
        f_train = loss.potential(torch.cat([batch["desired_goal"], batch["achieved_goal"]]),
                                 torch.cat([batch["desired_goal"]] * 2))
    torch.testing.assert_close(loss.reward_loc, f_train.max() + 0.1)
    torch.testing.assert_close(loss.reward_scale, f_train.std() + 0.1)
    # and the reward SAC sees is higher for a transition that lands nearer the goal
    td = TensorDict({("next", "achieved_goal"): torch.tensor([[1.0, 0.0], [7.0, 0.0]]),
                     "desired_goal": torch.tensor([[8.0, 0.0]] * 2)}, [2])
    r = loss.reward(td)["next", "reward"]
    assert r[1] > r[0] and (r <= 0).all()


def test_aim_penalty_engages_only_past_margin():
    spec = get_maze("PointUMaze")
    potential = make_aim_potential(spec, hidden=())  # linear potential: f = w . normalised inputs
    loss = AIMLoss(potential, penalty_coef=1.0, margin=0.1, goal_noise_std=0.0)
    with torch.no_grad():
        for p in loss.parameters():
            p.zero_()
        next(iter(p for n, p in loss.named_parameters() if n.endswith("weight")))[0, 0] = 1.0
    scale_x = position_scaler(spec).scale[0]  # f(x) = (x - 4) / 6 on the U maze
    assert scale_x == 6.0

    def batch(dx):
        s = torch.zeros(4, 2)
        return TensorDict({"achieved_goal": s, ("next", "achieved_goal"): s + torch.tensor([dx, 0.0]),
                           "desired_goal": torch.zeros(4, 2)}, [4])

    assert loss(batch(0.3))["aim_penalty"] == 0  # |df| = 0.05 < margin
    torch.testing.assert_close(loss(batch(1.2))["aim_penalty"], torch.tensor(0.01))  # (0.2 - 0.1)^2


def test_sac_update_runs_and_changes_parameters():
    torch.manual_seed(0)
    spec = get_maze("PointUMaze")
    env = make_env(spec, num_envs=2, seed=0)
    agent = make_sac_agent(env, spec, SACConfig(hidden=(32, 32), batch_size=32))
    with torch.no_grad():
        data = env.rollout(100, agent.actor, break_when_any_done=False)
    rb = make_her_replay_buffer(spec, agent.config)
    rb.extend(data.select(*STORED_KEYS).reshape(-1))
    actor_before = [p.clone() for p in agent.loss.actor_network_params.values(True, True)]
    q_before = [p.clone() for p in agent.loss.qvalue_network_params.values(True, True)]
    m0 = agent.update(rb.sample(32))  # actor step (update 0)
    m1 = agent.update(rb.sample(32))  # critic-only step
    assert set(m0) == {"loss_qvalue", "loss_actor", "alpha", "entropy"} and set(m1) == {"loss_qvalue"}
    assert all(torch.isfinite(v) for v in m0.values())
    params = agent.loss.actor_network_params.values(True, True)
    assert any((a != b).any() for a, b in zip(actor_before, params, strict=True))
    params = agent.loss.qvalue_network_params.values(True, True)
    assert any((a != b).any() for a, b in zip(q_before, params, strict=True))


def _one_way_episodes(n=40, steps=40):
    """Episodes that all run the same way along the bottom corridor, from x = 0 to x = 8."""
    x = torch.linspace(0, 8, steps + 1)
    pos = torch.stack([x, torch.zeros_like(x)], -1).expand(n, steps + 1, 2) + 0.05 * torch.randn(n, steps + 1, 2)
    done = torch.zeros(n, steps, 1, dtype=torch.bool)
    done[:, -1] = True
    goal = torch.tensor([8.0, 0.0]).expand(n, steps, 2)
    return TensorDict({"achieved_goal": pos[:, :-1], "desired_goal": goal, ("next", "achieved_goal"): pos[:, 1:],
                       ("next", "desired_goal"): goal, ("next", "done"): done, ("next", "reward"): torch.zeros(n, steps, 1)},
                      [n, steps]).reshape(-1)


def test_aim_on_random_relabels_is_goal_conditioned():
    """With "future" relabels every goal lies ahead, and the potential learns "further along is
    better" whatever the goal; random relabels make it peak at the goal."""
    from pidcrl.agent import AIMConfig, make_aim

    spec = get_maze("PointUMaze")
    probe = torch.tensor([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])
    peaks = {}
    for strategy in ("random", "future"):
        torch.manual_seed(0)
        aim, opt, rb = make_aim(spec, AIMConfig(her_strategy=strategy, lr=1e-3), SACConfig(her_ratio=0.8))
        rb.extend(_one_way_episodes())
        for _ in range(300):
            opt.zero_grad()
            aim(rb.sample(256))["loss_aim"].backward()
            opt.step()
        with torch.no_grad():
            f = aim.potential(probe, torch.tensor([1.0, 0.0]).expand(5, 2)).squeeze(-1)
        peaks[strategy] = probe[f.argmax(), 0].item()
    assert peaks["random"] <= 2.0 and peaks["future"] >= 6.0, peaks


def test_training_batches_prepare_every_transition_as_a_per_batch_loop():
    from pidcrl.agent import make_aim
    from pidcrl.train import mark_success_terminal, training_batches

    spec = get_maze("PointUMaze")
    rb = make_her_replay_buffer(spec, SACConfig(her_ratio=0.5, buffer_size=1000))
    for k in range(20):
        rb.extend(_episode(10, goal=(float(k % 3), 0.0)))
    aim, _, _ = make_aim(spec)
    torch.manual_seed(3)
    got = training_batches(rb, 6, batch_size=40, aim_loss=aim, success_threshold=spec.distance_threshold)
    torch.manual_seed(3)
    expected = []
    for batch in sample_batches(rb, 6, 40):
        batch.set_(("next", "desired_goal"), batch["desired_goal"])
        mark_success_terminal(batch, spec.distance_threshold)
        expected.append(aim.reward(batch))
    assert len(got) == 6 and all(len(b) == 40 for b in got)
    for a, b in zip(got, expected, strict=True):
        for key in ("desired_goal", ("next", "desired_goal"), ("next", "terminated"), ("next", "done"), "action"):
            torch.testing.assert_close(a[key], b[key], atol=0.0, rtol=0.0)
        torch.testing.assert_close(a["next", "reward"], b["next", "reward"], atol=1e-6, rtol=1e-6)
    assert any(b["next", "terminated"].any() for b in got)  # the threshold marks some relabelled successes
    # without a threshold the stored flags are kept
    torch.manual_seed(3)
    plain = training_batches(rb, 6, batch_size=40, aim_loss=aim)
    assert not any(b["next", "terminated"].any() for b in plain)


def test_split_random_walk_keeps_whole_segments_in_order():
    from pidcrl.train import split_random_walk

    a, b = _episode(6).clone(), _episode(6).clone()
    walk_goals = torch.tensor([[1.0, 1.0], [2.0, 2.0], [2.0, 2.0]])  # after success at step 2 of episode a
    a["desired_goal"][3:] = walk_goals
    data = torch.stack([a, b])  # [2, 6]: env-major, like a collector batch
    cur, walk = split_random_walk(data)
    assert cur.shape == (9,) and walk.shape == (3,)
    torch.testing.assert_close(cur["achieved_goal"][:, 0], torch.tensor([0, 1, 2, 0, 1, 2, 3, 4, 5.0]))
    torch.testing.assert_close(walk["desired_goal"], walk_goals)
    # the curriculum part of a ends at step 2 (truncated, not terminated); each walk ends with its episode
    assert cur["next", "truncated"].flatten().tolist() == [False, False, True, False, False, False, False, False, True]
    assert cur["next", "done"].flatten().tolist() == cur["next", "truncated"].flatten().tolist()
    assert not cur["next", "terminated"].any()
    assert walk["next", "done"].flatten().tolist() == [False, False, True]
    assert not data["next", "truncated"][0, 2]  # the collector's batch is left as it was


def test_sample_batches_draw_a_share_from_the_walk_buffer():
    spec = get_maze("PointUMaze")
    rb = make_her_replay_buffer(spec, SACConfig(her_ratio=0.0, buffer_size=1000))
    walks = make_her_replay_buffer(spec, SACConfig(her_ratio=0.0, buffer_size=1000))
    for _ in range(10):
        rb.extend(_episode(10))
        walks.extend(_episode(10, goal=(-1.0, -1.0)))
    batches = sample_batches(rb, 4, 50, walk_buffer=walks, walk_share=0.2)
    from_walks = torch.cat([b["desired_goal"][:, 0] == -1.0 for b in batches])
    assert len(from_walks) == 200 and int(from_walks.sum()) == 40
    assert all(0 < int((b["desired_goal"][:, 0] == -1.0).sum()) < 50 for b in batches)  # shuffled in
    empty = make_her_replay_buffer(spec, SACConfig(buffer_size=10))
    assert all(len(b) == 50 for b in sample_batches(rb, 2, 50, walk_buffer=empty, walk_share=0.2))
