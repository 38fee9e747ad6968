"""The paper's baselines beyond OUTPACE (issue 20): HGG, ALP-GMM, VDS and GoalGAN, each one
curriculum; their goal semantics on small hand-made inputs, and a resume bit for bit."""

import io
import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from torch.func import functional_call
from torchrl.envs.utils import ExplorationType, set_exploration_type

from pidcrl.agent import AIMConfig, SACConfig, make_aim, make_her_replay_buffer, make_sac_agent
from pidcrl.batches import STORED_KEYS, training_batches
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.curricula import AgentNetworks, free_space_goals, make_curriculum
from pidcrl.curricula.alp_gmm import ALPGMM, ALPGMMConfig, absolute_learning_progress
from pidcrl.curricula.goal_gan import LSGAN, GoalGAN, GoalGANConfig, success_labels
from pidcrl.curricula.hgg import HGG, HGGConfig, match_goals
from pidcrl.curricula.vds import VDS, VDSConfig, disagreement_probs
from pidcrl.envs.torchrl_env import make_env
from pidcrl.mazes import get_maze
from pidcrl.transforms.goal_selection import policy_value

U = get_maze("PointUMaze")


def _episodes(paths, success=None):
    """Whole episodes [B, T] from position sequences [B, T + 1, 2] (observation: position, zeros)."""
    paths = torch.as_tensor(paths, dtype=torch.float32)
    b, n, _ = paths.shape
    obs = torch.cat([paths, torch.zeros(b, n, 4)], -1)
    ok = torch.zeros(b, n - 1, dtype=torch.bool) if success is None else torch.as_tensor(success)[:, None].expand(b, n - 1)
    return TensorDict({"achieved_goal": paths[:, :-1], "desired_goal": torch.zeros(b, n - 1, 2),
                       "observation": obs[:, :-1], ("next", "achieved_goal"): paths[:, 1:],
                       ("next", "is_success"): ok}, [b, n - 1])


def _line(start, end, n=11):
    return torch.stack([torch.linspace(start[0], end[0], n), torch.linspace(start[1], end[1], n)], -1)


def agent_networks(num_envs=2):
    env = make_env(U, num_envs=num_envs, seed=0)
    torch.manual_seed(0)
    agent = make_sac_agent(env, U, SACConfig(hidden=(16, 16)))
    aim_loss, _, _ = make_aim(U, AIMConfig(hidden=(8, 8)), SACConfig())
    return env, agent, AgentNetworks(sac_loss=agent.loss, aim_loss=aim_loss)


def _torchrl_action(loss, observation, goal):
    """The deterministic action of torchrl's actor in the SAC loss (independent of the fast path)."""
    td = TensorDict({"observation": observation, "desired_goal": goal}, observation.shape[:-1])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC), \
            loss.actor_network_params.to_module(loss.actor_network):
        return loss.actor_network(td)["action"]


# ------------------------------------------------------------------------------------ HGG
def _brute_force_matching(positions, starts, targets, target_starts, values, c, scale):
    """The min-cost assignment of targets to distinct trajectories by enumeration (pure Python)."""
    p, n = len(positions), len(targets)
    cost = [[min(math.dist(s, targets[j]) - scale * values[i][t] for t, s in enumerate(positions[i]))
             + c * math.dist(starts[i], target_starts[j]) for j in range(n)] for i in range(p)]
    best = min(itertools.permutations(range(p), n), key=lambda perm: sum(cost[perm[j]][j] for j in range(n)))
    return list(best), sum(cost[best[j]][j] for j in range(n))


def test_hgg_matching_is_the_min_cost_assignment_not_a_greedy_one():
    # trajectory 0 reaches both targets well, trajectory 1 only the first: a greedy pass that gives
    # target 0 its best trajectory (0) leaves target 1 with trajectory 1 (far); the matching swaps them
    t0 = torch.tensor([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    t1 = torch.tensor([[0.0, 0.0], [2.0, 0.75], [4.0, 1.5]])
    targets = torch.tensor([[4.0, 0.5], [4.0, -0.6]])
    goals, traj, cost = match_goals(torch.stack([t0, t1]), torch.zeros(2, 2), targets, torch.zeros(2, 2), c=3.0)
    assert traj.tolist() == [1, 0]
    torch.testing.assert_close(goals, torch.tensor([[4.0, 1.5], [4.0, 0.0]]))  # each one's arg-min state
    assert float(cost) == pytest.approx(1.0 + 0.6, abs=1e-5)


def test_hgg_matching_equals_brute_force_with_the_value_and_start_terms():
    g = torch.Generator().manual_seed(3)
    for _ in range(5):
        positions = torch.rand(5, 7, 2, generator=g) * 8
        starts = torch.rand(5, 2, generator=g)
        targets = torch.rand(3, 2, generator=g) * 8
        target_starts = torch.rand(3, 2, generator=g)
        values = -torch.rand(5, 7, generator=g) * 100
        goals, traj, cost = match_goals(positions, starts, targets, target_starts, values=values, c=3.0,
                                        value_scale=0.016)
        want, want_cost = _brute_force_matching(positions.tolist(), starts.tolist(), targets.tolist(),
                                                target_starts.tolist(), values.tolist(), 3.0, 0.016)
        assert traj.tolist() == want and float(cost) == pytest.approx(want_cost, abs=1e-6)
        for j, i in enumerate(want):  # the goal is the matched trajectory's state of lowest cost
            res = (positions[i] - targets[j]).norm(dim=-1).double() - 0.016 * values[i].double()
            torch.testing.assert_close(goals[j], positions[i, res.argmin()])


def test_hgg_value_term_picks_the_state_the_critic_values_higher():
    traj = torch.tensor([[[0.0, 0.0], [4.0, 1.0], [4.0, -1.0]]])  # two states 1 from the target
    target = torch.tensor([[4.0, 0.0]])
    for better in (1, 2):
        values = torch.full((1, 3), -50.0)
        values[0, better] = 0.0
        goals, _, _ = match_goals(traj, torch.zeros(1, 2), target, torch.zeros(1, 2), values=values, value_scale=0.1)
        torch.testing.assert_close(goals[0], traj[0, better])


def test_hgg_pads_a_pool_smaller_than_the_targets():
    t0 = _line((0, 0), (8, 0), 9)
    targets = torch.tensor([[2.0, 0.2], [6.0, -0.3], [8.0, 1.0]])
    goals, traj, _ = match_goals(t0[None], torch.zeros(1, 2), targets, torch.zeros(3, 2))
    assert traj.tolist() == [0, 0, 0]
    torch.testing.assert_close(goals, torch.tensor([[2.0, 0.0], [6.0, 0.0], [8.0, 0.0]]))


def test_hgg_cycle_targets_first_then_matched_pool_states():
    cur = HGG(U, HGGConfig(episodes=4, target_noise=0.5), seed=0)
    first = cur.initial_goals(2)
    assert ((first - torch.tensor(U.goal)).norm(dim=-1) < 2.5).all()  # targets around the final goal
    moved, still = _line((0, 0), (8, 0), 31), torch.zeros(31, 2)
    second = cur.next_goals(_episodes(torch.stack([moved, still])), AgentNetworks(None, None))
    assert cur.cycles == 1 and len(cur.pool) == 1  # the trajectory that did not move stays out
    torch.testing.assert_close(torch.cat([first, second]), cur.cycle_goals)  # the first cycle: its 4 targets
    climb = torch.cat([_line((0, 0), (8, 0)), _line((8, 0), (8, 8))[1:], _line((8, 8), (4, 8), 11)[1:]])
    third = cur.next_goals(_episodes(torch.stack([climb, moved])), AgentNetworks(None, None))
    assert cur.cycles == 2 and len(cur.pool) == 3
    goals = cur.cycle_goals
    states = torch.cat([moved, climb])
    assert all((states - g).norm(dim=-1).min() < 1e-6 for g in goals)  # achieved states, as they are
    torch.testing.assert_close(third, goals[:2])
    # every target, near (0, 8), wants the climb's end (4, 8); the pool of 3 is padded to 6 for
    # the 4 targets, so the climb's 2 copies serve 2 of them and the moved copies the others
    assert int(((goals - torch.tensor([4.0, 8.0])).norm(dim=-1) < 1e-6).sum()) == 2


def test_hgg_values_are_the_agents_policy_value_clipped():
    env, agent, nets = agent_networks()
    obs = torch.randn(3, 6)
    states = torch.rand(3, 4, 2) * 8
    cur = HGG(U, HGGConfig(value_chunk=5), seed=0)
    with torch.no_grad():  # make the critic's values span the clip range
        for p in agent.loss.qvalue_network_params.values(True, True):
            p.mul_(30.0)
    v = cur.values(obs, states, nets)
    raw = policy_value(agent.loss, obs[:, None].expand(3, 4, 6), states)
    assert ((raw < -100) | (raw > 0)).any()  # the clip to [-1 / (1 - gamma), 0] = [-100, 0] matters here
    torch.testing.assert_close(v, raw.clamp(-100.0, 0.0))
    # policy_value: the twin-Q mean at the deterministic action (the torchrl actor's tanh(loc))
    o, g = obs, states[:, 0]
    action = _torchrl_action(agent.loss, o, g)
    per_net = []
    loss = agent.loss
    for i in range(2):
        with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
            td = TensorDict({"observation": o, "desired_goal": g, "action": action}, [3])
            per_net.append(loss.qvalue_network(td)["state_action_value"][..., 0])
    torch.testing.assert_close(policy_value(loss, o, g), torch.stack(per_net).mean(0))


# -------------------------------------------------------------------------------- ALP-GMM
def test_alp_is_the_outcome_change_from_the_nearest_earlier_goal():
    earlier = torch.tensor([[0.0, 0.0], [5.0, 5.0]])
    goals = torch.tensor([[0.1, 0.0], [5.0, 5.2], [0.2, 0.0]])
    alp = absolute_learning_progress(goals, torch.tensor([1.0, 1.0, 0.0]), earlier, torch.tensor([0.0, 1.0]))
    # (0.1, 0) vs (0, 0): 1 - 0; (5, 5.2) vs (5, 5): 0; (0.2, 0) vs the batch's own (0.1, 0): |0 - 1|
    assert alp.tolist() == [1.0, 0.0, 1.0]
    first = absolute_learning_progress(goals[:2], torch.tensor([1.0, 0.0]), torch.zeros(0, 2), torch.zeros(0))
    assert first.tolist() == [0.0, 1.0]  # nothing earlier than the very first episode


def _two_components(alp_low, alp_high):
    cov = torch.diag(torch.tensor([0.1, 0.1, 0.01], dtype=torch.float64))
    return {"weights": torch.tensor([0.5, 0.5], dtype=torch.float64),
            "means": torch.tensor([[2.0, 0.0, alp_high], [8.0, 8.0, alp_low]], dtype=torch.float64),
            "covariances": torch.stack([cov, cov]), "aic": torch.tensor(0.0)}


def _near(goals, point, radius=1.5):
    return float(((goals - torch.tensor(point)).norm(dim=-1) < radius).float().mean())


def test_alp_gmm_sampling_favours_the_high_alp_component_and_mixes_in_uniform_goals():
    cur = ALPGMM(U, ALPGMMConfig(random_share=0.0), seed=0)
    cur.gmm = _two_components(0.1, 0.9)
    goals = cur.sample(4000)
    assert 0.87 < _near(goals, (2.0, 0.0)) < 0.93 and 0.07 < _near(goals, (8.0, 8.0)) < 0.13  # 0.9 : 0.1
    cur.gmm = _two_components(0.0, 0.0)  # no progress anywhere: any component
    assert 0.45 < _near(cur.sample(4000), (2.0, 0.0)) < 0.55
    mixed = ALPGMM(U, ALPGMMConfig(random_share=0.2), seed=0)
    mixed.gmm = _two_components(0.0, 1.0)
    goals = mixed.sample(4000)
    far = (goals - torch.tensor([2.0, 0.0])).norm(dim=-1) > 1.5
    assert 0.17 < float(far.float().mean()) < 0.23  # the uniform share (nearly all of it away from (2, 0))
    assert U.in_bounds(goals.numpy()).all()


def test_alp_gmm_fit_finds_where_the_learning_progress_is():
    cur = ALPGMM(U, ALPGMMConfig(fit_every=120, window=120, random_share=0.0), seed=0)
    g = torch.Generator().manual_seed(0)
    learning = torch.tensor([1.0, 1.0]) + 0.3 * torch.randn(60, 2, generator=g)
    mastered = torch.tensor([7.0, 7.0]) + 0.3 * torch.randn(60, 2, generator=g)
    outcomes = torch.randint(2, (60,), generator=g).float()  # success changes from goal to goal: ALP
    goals = torch.stack([learning, mastered], 1).reshape(-1, 2)  # interleaved
    results = torch.stack([outcomes, torch.ones(60)], 1).reshape(-1)
    for k in range(0, 120, 10):
        assert cur.gmm is None  # uniform until the first fit
        cur.observe(goals[k:k + 10], results[k:k + 10])
    assert cur.fits == 1 and len(cur.gmm["weights"]) >= 2
    sampled = cur.sample(2000)
    assert _near(sampled, (1.0, 1.0)) > 0.8 and _near(sampled, (7.0, 7.0)) < 0.1


def test_alp_gmm_refits_every_fit_every_episodes_and_starts_uniform():
    cur = ALPGMM(U, ALPGMMConfig(fit_every=4, window=4, max_components=3), seed=0)
    first = cur.initial_goals(3)
    assert not torch.equal(first[0], first[1]) and not (first == torch.tensor(U.goal)).all(-1).any()
    paths = torch.stack([_line((0, 0), (e, 0)) for e in (1.0, 2.0, 3.0)])
    fits = []
    for _ in range(4):
        cur.next_goals(_episodes(paths, success=[True, False, True]), None)
        fits.append(cur.fits)
    assert fits == [0, 1, 2, 3]  # 3, 6, 9, 12 episodes seen: one fit per multiple of 4 crossed


# ------------------------------------------------------------------------------------ VDS
def test_disagreement_probs_are_the_normalised_ensemble_std():
    values = torch.tensor([[[1.0, 0.0, 2.0, 5.0]], [[1.0, 2.0, -2.0, 5.0]], [[1.0, 1.0, 0.0, 5.0]]])
    std = values.std(0, correction=0)[0]
    torch.testing.assert_close(disagreement_probs(values)[0], std / std.sum())
    assert disagreement_probs(values)[0, 0] == 0 and disagreement_probs(values)[0, 3] == 0
    torch.testing.assert_close(disagreement_probs(torch.ones(3, 2, 4)), torch.full((2, 4), 0.25))


class _RightSideDisagreement(VDS):
    """An ensemble whose members agree everywhere except right of x = 6, where they disagree
    more the further right the candidate is."""

    def values(self, start_obs, candidates, networks):
        spread = (candidates[:, 0] - 6.0).clamp_min(0)
        members = torch.stack([-spread, torch.zeros_like(spread), spread])  # [E, C]
        return members[:, None].expand(3, start_obs.shape[0], -1)


def test_vds_favours_goals_where_the_ensemble_disagrees():
    cur = _RightSideDisagreement(U, VDSConfig(candidates=500), seed=0)
    goals = torch.cat([cur.next_goals(_episodes(torch.zeros(4, 3, 2)), None) for _ in range(50)])
    assert (goals[:, 0] > 6.0).all()  # no disagreement elsewhere: never picked
    assert U.is_free(goals.numpy(), margin=U.agent_radius - 1e-6).all()
    # more disagreement further right: uniform picks right of x = 6 would average about 7.8, picks
    # in proportion to x - 6 about 8.4
    assert float(goals[:, 0].mean()) > 8.1


def test_free_space_goals_cover_the_free_space_uniformly():
    goals = free_space_goals(U, 20000, generator=torch.Generator().manual_seed(0))
    assert U.is_free(goals.numpy(), margin=U.agent_radius - 1e-6).all() and U.in_bounds(goals.numpy()).all()
    boxes = torch.as_tensor(U.free_boxes(margin=U.agent_radius))
    area = ((boxes[:, 1] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 2]))
    inside = ((goals[:, None, 0] >= boxes[:, 0]) & (goals[:, None, 0] <= boxes[:, 1])
              & (goals[:, None, 1] >= boxes[:, 2]) & (goals[:, None, 1] <= boxes[:, 3])).float().mean(0)
    torch.testing.assert_close(inside.double(), area / area.sum(), atol=0.01, rtol=0)


def test_vds_values_are_each_members_q_at_the_policys_action():
    env, agent, nets = agent_networks()
    cur = VDS(U, VDSConfig(hidden=(8,)), seed=0)
    start, cands = torch.randn(2, 6), torch.rand(5, 2) * 8
    values = cur.values(start, cands, nets)
    assert values.shape == (3, 2, 5)
    obs, goals = start[:, None].expand(2, 5, 6), cands[None].expand(2, 5, 2)
    action = _torchrl_action(agent.loss, obs, goals)
    for e in range(3):
        params = {k: v[e] for k, v in cur.q.params.items()}
        torch.testing.assert_close(values[e], functional_call(cur.q.base, params, (obs, goals, action))[..., 0])
    assert (values.std(0) > 0).all()  # independently initialised members


def test_vds_ensemble_learns_each_members_slice_of_the_agents_batch():
    env, agent, nets = agent_networks()
    cur = VDS(U, VDSConfig(hidden=(32,), lr=1e-2, target_every=1000), seed=0)
    m = 20
    g = torch.Generator().manual_seed(0)
    batch = TensorDict({"observation": torch.randn(3 * m, 6, generator=g), "desired_goal": torch.rand(3 * m, 2, generator=g) * 8,
                        "action": torch.rand(3 * m, 2, generator=g) * 2 - 1,
                        ("next", "observation"): torch.randn(3 * m, 6, generator=g),
                        ("next", "reward"): torch.tensor([-1.0, -2.0, -3.0]).repeat_interleave(m)[:, None],
                        ("next", "terminated"): torch.ones(3 * m, 1, dtype=torch.bool)}, [3 * m])
    for _ in range(300):
        cur.learn(batch, nets)
    q = cur.q
    assert cur.updates == 300
    pred = q(batch["observation"].reshape(3, m, 6), batch["desired_goal"].reshape(3, m, 2),
             batch["action"].reshape(3, m, 2))
    # all transitions end: member e's target is its own slice's reward, -1, -2, -3
    torch.testing.assert_close(pred.mean(-1), torch.tensor([-1.0, -2.0, -3.0]), atol=0.1, rtol=0)
    # the targets have not moved (target_every=1000): the initial copies
    fresh = VDS(U, VDSConfig(hidden=(32,)), seed=0)
    fresh.learn(batch, nets)
    for k in q.target:
        torch.testing.assert_close(q.target[k], fresh.q.target[k])


def test_vds_targets_step_every_target_every_updates_and_the_global_rng_is_left_alone():
    env, agent, nets = agent_networks()
    rb = make_her_replay_buffer(U, SACConfig())
    with torch.no_grad():
        rb.extend(env.rollout(50, agent.actor, break_when_any_done=False).select(*STORED_KEYS).reshape(-1))
    batch = training_batches(rb, 1, batch_size=30, aim_loss=nets.aim_loss, success_threshold=0.5)[0]
    state = torch.get_rng_state()
    cur = VDS(U, VDSConfig(hidden=(8,), target_every=3), seed=0)
    cur.learn(batch, nets)
    assert torch.equal(torch.get_rng_state(), state)  # the ensemble is seeded from the curriculum's own seed
    t0 = {k: v.clone() for k, v in cur.q.target.items()}
    cur.learn(batch, nets)
    assert all(torch.equal(cur.q.target[k], t0[k]) for k in t0)
    cur.learn(batch, nets)  # the third update moves the targets by tau towards the members
    expected = {k: t0[k] + 0.05 * (cur.q.params[k].detach() - t0[k]) for k in t0}
    for k in t0:
        torch.testing.assert_close(cur.q.target[k], expected[k])


# -------------------------------------------------------------------------------- GoalGAN
def test_success_labels_are_the_intermediate_success_of_nearby_attempts():
    goals = torch.tensor([[0.0, 0.0], [5.0, 5.0], [9.0, 9.0], [0.0, 3.0]])
    attempts = torch.tensor([[0.1, 0.0], [0.0, 0.4], [-0.3, 0.0], [5.0, 5.0], [0.0, 3.0], [0.0, 3.2]])
    success = torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    est, good = success_labels(goals, attempts, success, radius=0.5, r_min=0.1, r_max=0.9)
    torch.testing.assert_close(est[[0, 1, 3]], torch.tensor([2 / 3, 1.0, 0.0], dtype=torch.float64))
    assert torch.isnan(est[2]) and good.tolist() == [True, False, False, False]


def test_lsgan_generates_the_goals_labelled_good():
    cfg = GoalGANConfig(generator_hidden=(64, 64), discriminator_hidden=(64, 64), goal_noise=0.0)
    gan = LSGAN(U, cfg, seed=0)
    g = torch.Generator().manual_seed(0)
    good = torch.tensor([8.0, 0.0]) + 0.5 * torch.randn(100, 2, generator=g)
    bad = torch.tensor([0.0, 8.0]) + 0.5 * torch.randn(100, 2, generator=g)
    goals = torch.cat([good, bad])
    labels = torch.cat([torch.ones(100), torch.zeros(100)]).bool()
    gan.train(goals, labels, 600, generator=g)
    sampled = gan.sample(1000, generator=g)
    assert _near(sampled, (8.0, 0.0), 2.5) > 0.6 and _near(sampled, (0.0, 8.0), 2.5) < 0.05
    assert U.in_bounds(sampled.numpy()).all()


def test_goal_gan_iterations_mix_new_and_replayed_goals_and_label_after_every_attempt():
    cfg = GoalGANConfig(new_goals=4, old_goals=2, gan_iters=3, generator_hidden=(8,), discriminator_hidden=(8,),
                        replay_distance=0.3)
    cur = GoalGAN(U, cfg, seed=0)
    torch.testing.assert_close(cur.initial_goals(1), torch.tensor([U.goal]))
    path = _line((0, 0), (4, 0))
    first = cur.next_goals(_episodes(path[None]), None)  # pretraining on the reached states, then iteration 1
    assert cur.pretrained and cur.iterations == 0 and len(cur.iteration_goals) == 4  # nothing to replay yet
    handed = [first]
    for _ in range(3):
        handed.append(cur.next_goals(_episodes(path[None], success=[True]), None))
    assert torch.equal(torch.cat(handed), cur.iteration_goals) and cur.iterations == 0
    cur.replay = torch.tensor([[1.0, 1.0], [2.0, 2.0]])  # earlier good goals
    cur.next_goals(_episodes(path[None], success=[False]), None)  # the last attempt: label, train, next iteration
    assert cur.iterations == 1 and len(cur.iteration_goals) == 6
    replayed = (cur.iteration_goals[:, None] - cur.replay[None]).norm(dim=-1).min(-1).values < 1e-6
    assert int(replayed.sum()) == 2  # 1/3 replayed, 2/3 generated
    cur.add_to_replay(torch.tensor([[1.1, 1.0], [5.0, 5.0], [5.2, 5.0], [6.0, 5.0]]))
    torch.testing.assert_close(cur.replay, torch.tensor([[1.0, 1.0], [2.0, 2.0], [5.0, 5.0], [6.0, 5.0]]))


def test_goal_gan_trains_on_the_iterations_labels(monkeypatch):
    cfg = GoalGANConfig(new_goals=2, old_goals=0, gan_iters=1, generator_hidden=(8,), discriminator_hidden=(8,),
                        label_radius=0.0)
    cur = GoalGAN(U, cfg, seed=0)
    cur.next_goals(_episodes(torch.zeros(1, 3, 2)), None)
    seen = []
    monkeypatch.setattr(cur.gan, "train", lambda goals, labels, iters, generator: seen.append((goals, labels)))
    goals = cur.iteration_goals.clone()
    for ok in (True, False):  # one success and one failure at each goal's single attempt
        cur.next_goals(_episodes(torch.zeros(1, 3, 2), success=[ok]), None)
    # the attempts were at the iteration's two goals: success 1.0 and 0.0, neither intermediate
    (trained, labels), = seen
    torch.testing.assert_close(trained, goals)
    assert labels.tolist() == [False, False] and cur.good_share == 0.0


# ------------------------------------------------------------------------- resume, config
def _make(name):
    # small enough to cycle, refit, step the targets and replay goals within 8 batches; the
    # resume (after the 4th) falls where the state carried over is used before it is renewed
    small = {"hgg": HGGConfig(episodes=3, pool_size=5),
             "alp_gmm": ALPGMMConfig(fit_every=4, window=8, max_components=3),
             "vds": VDSConfig(hidden=(8,), candidates=50, target_every=2),
             "goal_gan": GoalGANConfig(new_goals=2, old_goals=1, gan_iters=4, generator_hidden=(8,),
                                       discriminator_hidden=(8,), r_min=0.0, r_max=1.0, label_radius=20.0)}
    torch.manual_seed(0)  # as train() seeds torch before building the curriculum
    return make_curriculum(name, U, seed=0, **{name: small[name]})


@pytest.mark.parametrize("name", ["hgg", "alp_gmm", "vds", "goal_gan"])
def test_state_dict_resumes_bit_for_bit(name):
    """A resumed curriculum (its state through a file into a fresh instance) proposes the goals
    of an uninterrupted one, its networks trained on the same batches included."""
    env, agent, nets = agent_networks()
    with torch.no_grad():
        rollouts = [env.rollout(30, agent.actor, break_when_any_done=False) for _ in range(8)]
    rb = make_her_replay_buffer(U, SACConfig())
    rb.extend(torch.cat([r.select(*STORED_KEYS).reshape(-1) for r in rollouts]))
    batches = training_batches(rb, 16, batch_size=24, aim_loss=nets.aim_loss, success_threshold=0.5)

    def step(cur, i):
        for b in batches[2 * i:2 * i + 2]:
            cur.learn(b, nets)
        return cur.next_goals(rollouts[i], nets)

    reference = _make(name)
    reference.initial_goals(2)
    expected = [step(reference, i) for i in range(8)]
    interrupted = _make(name)
    interrupted.initial_goals(2)
    for i in range(4):
        step(interrupted, i)
    buf = io.BytesIO()
    torch.save(interrupted.state_dict(), buf)
    buf.seek(0)
    resumed = _make(name)
    resumed.initial_goals(2)  # train() does this before loading the checkpoint
    resumed.load_state_dict(torch.load(buf, weights_only=False))
    for i in range(4, 8):
        assert torch.equal(step(resumed, i), expected[i]), i
    assert resumed.stats() == reference.stats()


def test_configs_refuse_what_a_user_can_get_wrong():
    cases = {"alp_gmm.min_components=12": "alp_gmm.min_components=12 exceeds alp_gmm.max_components=10",
             "alp_gmm.window=1": r"alp_gmm.window must be an integer >= 2",
             "vds.ensemble=1": r"vds.ensemble must be an integer >= 2, got 1",
             "goal_gan.r_min=0.95": "goal_gan.r_min=0.95 exceeds goal_gan.r_max=0.9",
             "goal_gan.a=1": "goal_gan.a and goal_gan.b are both 1.0",
             "hgg.lipschitz=0": r"hgg.lipschitz must be a finite number > 0, got 0.0",
             "curriculum=hg": "unknown curriculum 'hg'. Did you mean 'hgg'?"}
    for override, message in cases.items():
        with pytest.raises(ConfigError, match=message):
            apply_overrides(TrainConfig(), [override]).validate()
    for name in ("hgg", "alp_gmm", "vds", "goal_gan"):
        TrainConfig(curriculum=name).validate()
    assert isinstance(make_curriculum("hgg", U), HGG) and isinstance(make_curriculum("goal_gan", U), GoalGAN)
