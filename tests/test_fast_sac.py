"""The fast SAC update against torchrl's ``SACLoss`` path (``SACConfig.update="plain"``)."""

import contextlib
import copy

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from pidcrl.agent import SACConfig, make_her_replay_buffer, make_sac_agent
from pidcrl.envs.torchrl_env import make_env
from pidcrl.mazes import get_maze
from pidcrl.objectives import FastActor, FastSACUpdate, sac_batch
from pidcrl.train import STORED_KEYS

SPEC = get_maze("PointUMaze")
DEFAULT = dict(hidden=(256, 256), batch_size=256)
PAPER = dict(hidden=(512, 512, 512), batch_size=512)
# bf16 against fp32, same seed and batch: the losses and entropy (measured within 4e-4
# relative over 6 updates at both sizes) ...
BF16_LOSS_RTOL = 5e-3
# ... and the parameter updates, tensor by tensor: |u_bf16 - u_fp32| / |u_fp32| (L2 norms, u = the
# parameters minus their initial values). An absolute bound is no test: Adam's first steps move
# every weight by about lr whatever the data. Measured over 4 updates: at most 0.13 (default
# size) and 0.15 (paper size), at the first update, where bf16 flips the sign of some small
# gradients; with other batches of the same buffer and flipped actions, 0.95 for the twin Q's
# first layer (and up to 0.28 elsewhere).
BF16_UPDATE_RTOL = 0.25


def _agent(**cfg):
    torch.manual_seed(0)
    env = make_env(SPEC, num_envs=2, seed=0)
    return env, make_sac_agent(env, SPEC, SACConfig(**cfg))


def _batches(env, agent, n, batch_size):
    torch.manual_seed(1)
    with torch.no_grad():
        data = env.rollout(150, agent.actor, break_when_any_done=False)
    rb = make_her_replay_buffer(SPEC, agent.config)
    rb.extend(data.select(*STORED_KEYS).reshape(-1))
    batches = []
    for _ in range(n):
        batch = rb.sample(batch_size)
        batch.set(("next", "desired_goal"), batch["desired_goal"])
        batch.set(("next", "reward"), -torch.rand(batch_size, 1))  # an AIM-like negative reward
        batch.set(("next", "terminated"), torch.rand(batch_size, 1) < 0.2)  # some transitions do not bootstrap
        batches.append(batch)
    return batches


def _params(agent):
    loss = agent.loss
    out = {("log_alpha",): loss.log_alpha}
    for name in ("actor_network_params", "qvalue_network_params", "target_qvalue_network_params"):
        out.update({(name, *key): value for key, value in getattr(loss, name).items(True, True)})
    return out


def _assert_params_close(a, b, **tol):
    pa, pb = _params(a), _params(b)
    assert pa.keys() == pb.keys()
    for key in pa:
        torch.testing.assert_close(pa[key], pb[key], msg=lambda m: f"{key}: {m}", **tol)


@pytest.mark.parametrize("size, alpha_update", [(DEFAULT, "sgd"), (DEFAULT, "adam"), (PAPER, "sgd"), (PAPER, "adam")],
                         ids=["default-sgd", "default-adam", "paper-sgd", "paper-adam"])
def test_fast_update_matches_sacloss(size, alpha_update):
    env, plain = _agent(**size, alpha_update=alpha_update, update="plain")
    _, fast = _agent(**size, alpha_update=alpha_update, update="fast")
    assert plain.fast is None and isinstance(fast.fast, FastSACUpdate)
    _assert_params_close(plain, fast, atol=0.0, rtol=0.0)  # same initialisation
    for step, batch in enumerate(_batches(env, plain, 4, size["batch_size"])):
        torch.manual_seed(100 + step)  # the same noise for both: next actions, then (full steps) policy actions
        expected = plain.update(batch.clone())
        torch.manual_seed(100 + step)
        got = fast.update(batch.clone())
        full = step % 2 == 0
        assert set(got) == set(expected) == ({"loss_qvalue", "loss_actor", "alpha", "entropy"} if full else {"loss_qvalue"})
        for key in expected:
            torch.testing.assert_close(got[key], expected[key], atol=1e-5, rtol=1e-5, msg=lambda m: f"step {step} {key}: {m}")
        # critic, actor, temperature and target networks after each update (critic-only and full)
        _assert_params_close(plain, fast, atol=1e-5, rtol=1e-5)
    assert fast.num_updates == plain.num_updates == 4


@pytest.mark.parametrize("size", [DEFAULT, PAPER], ids=["default", "paper"])
def test_bf16_stays_close_to_fp32(size):
    env, fp32 = _agent(**size)
    _, bf16 = _agent(**size, bf16=True)
    assert bf16.fast.bf16 and not fp32.fast.bf16
    _assert_params_close(fp32, bf16, atol=0.0, rtol=0.0)  # same initialisation
    start = {key: p.detach().clone() for key, p in _params(fp32).items()}
    for step, batch in enumerate(_batches(env, fp32, 4, size["batch_size"])):
        torch.manual_seed(100 + step)
        expected = fp32.update(batch.clone())
        torch.manual_seed(100 + step)
        got = bf16.update(batch.clone())
        for key in expected:
            torch.testing.assert_close(got[key], expected[key], atol=1e-3, rtol=BF16_LOSS_RTOL,
                                       msg=lambda m: f"step {step} {key}: {m}")
        ref, low = _params(fp32), _params(bf16)
        for key, p0 in start.items():
            u_ref, u_low = ref[key] - p0, low[key] - p0
            rel = (u_low - u_ref).norm() / u_ref.norm().clamp_min(1e-30)
            assert rel <= BF16_UPDATE_RTOL or (u_low - u_ref).norm() == 0, f"step {step} {key}: {rel:.3f}"
        assert all(p.dtype == torch.float32 for p in low.values())  # fp32 masters


def test_fast_update_follows_checkpoint_loads():
    """The fast path holds the loss's own tensors: a state-dict load reaches it."""
    env, a = _agent(**DEFAULT)
    _, b = _agent(**DEFAULT)
    batch = _batches(env, a, 1, 256)[0]
    for _ in range(2):
        a.update(batch.clone())
    # deep copies, as from a checkpoint file (an optimiser's loaded state would alias a's tensors)
    b.loss.load_state_dict(copy.deepcopy(a.loss.state_dict()))
    b.optim_actor.load_state_dict(copy.deepcopy(a.optim_actor.state_dict()))
    b.optim_critic.load_state_dict(copy.deepcopy(a.optim_critic.state_dict()))
    b.num_updates = a.num_updates
    _assert_params_close(a, b, atol=0.0, rtol=0.0)
    torch.testing.assert_close(b.fast.q_layers[1][0], a.loss.qvalue_network_params["module", "net", "2", "weight"])
    torch.manual_seed(5)
    out_a = a.update(batch.clone())
    torch.manual_seed(5)
    out_b = b.update(batch.clone())
    torch.testing.assert_close(out_b, out_a, atol=0.0, rtol=0.0)
    _assert_params_close(a, b, atol=0.0, rtol=0.0)


def test_config_checks_and_batch_checks():
    env = make_env(SPEC, num_envs=1, seed=0)
    with pytest.raises(ValueError, match="bf16 needs the fast update"):
        make_sac_agent(env, SPEC, SACConfig(update="plain", bf16=True))
    with pytest.raises(ValueError, match="update must be"):
        make_sac_agent(env, SPEC, SACConfig(update="quick"))
    _, agent = _agent(hidden=(32, 32), batch_size=32)
    batch = _batches(env, agent, 1, 32)[0]
    batch.set("priority_weight", torch.ones(32))
    with pytest.raises(ValueError, match="priority_weight"):
        sac_batch(batch)


# -- FastActor: the acting twin of the torchrl actor ------------------------------------------


def _perturbed_agent(**cfg):
    """An agent whose actor is away from its initialisation (saturating some actions)."""
    env, agent = _agent(**cfg)
    with torch.no_grad():
        for p in agent.loss.actor_network_params.flatten_keys().values():
            p.add_(torch.randn_like(p) * 0.05)
    return env, agent


@pytest.mark.parametrize("mode", [ExplorationType.RANDOM, ExplorationType.DETERMINISTIC, None],
                         ids=["random", "deterministic", "default"])
@pytest.mark.parametrize("size", [DEFAULT, PAPER], ids=["default", "paper"])
def test_fast_actor_acts_as_the_torchrl_actor(mode, size):
    env, agent = _perturbed_agent(**size)
    assert isinstance(agent.policy, FastActor)
    td = env.reset()
    ctx = set_exploration_type(mode) if mode is not None else contextlib.nullcontext()
    with ctx, torch.no_grad():
        torch.manual_seed(3)
        expected = agent.actor(td.clone())["action"]
        torch.manual_seed(3)
        got = agent.policy(td.clone())
        torch.manual_seed(4)
        again = agent.policy(td.clone())["action"]
    torch.testing.assert_close(got["action"], expected, atol=0.0, rtol=0.0)
    assert got.get("action_log_prob", None) is None  # acting writes the action only
    assert env.full_action_spec["action"].is_in(got["action"])
    assert torch.equal(again, got["action"]) is (mode is not ExplorationType.RANDOM)  # only RANDOM samples


def test_fast_actor_in_a_rollout_and_a_collector():
    """Same rollouts as the torchrl actor, by env.rollout (deterministic) and by a collector
    (random exploration), on a single env."""
    from torchrl.collectors import Collector

    env, agent = _perturbed_agent(**DEFAULT)
    rollouts = []
    for policy in (agent.actor, agent.policy):
        env.set_seed(0)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollouts.append(env.rollout(20, policy, break_when_any_done=False))
    torch.testing.assert_close(rollouts[1]["next", "observation"], rollouts[0]["next", "observation"], atol=0, rtol=0)

    single = make_env(SPEC, num_envs=1, seed=0)
    collected = []
    for policy in (agent.actor, agent.policy):
        single.set_seed(0)
        torch.manual_seed(7)
        collector = Collector(single, policy, frames_per_batch=20, total_frames=40, auto_register_policy_transforms=False)
        collected.append(torch.cat([d["action"] for d in collector]))
        collector.shutdown()
    torch.testing.assert_close(collected[1], collected[0], atol=0, rtol=0)


def test_fast_actor_follows_updates_and_checkpoint_loads():
    env, a = _perturbed_agent(**DEFAULT)
    _, b = _agent(**DEFAULT)
    td = env.reset()
    before = b.policy(td.clone())["action"]
    b.loss.load_state_dict(copy.deepcopy(a.loss.state_dict()))
    after = b.policy(td.clone())["action"]
    assert not torch.equal(after, before)
    torch.testing.assert_close(after, a.policy(td.clone())["action"], atol=0, rtol=0)
    batch = _batches(env, a, 1, 256)[0]
    a.update(batch)  # a full step: the actor moves, and so does what acts
    with torch.no_grad():
        torch.testing.assert_close(a.policy(td.clone())["action"], a.actor(td.clone())["action"], atol=0, rtol=0)


def test_plain_path_acts_with_the_torchrl_actor():
    _, agent = _agent(update="plain", **DEFAULT)
    assert agent.policy is agent.actor


def test_direct_fused_adam_step_is_the_optimizer_step():
    from pidcrl.objectives.fast_sac import _adam_step

    def setup():
        torch.manual_seed(0)
        params = [torch.nn.Parameter(torch.randn(2, 8, 5)), torch.nn.Parameter(torch.randn(2, 8))]
        return params, torch.optim.Adam(params, lr=1e-3, fused=True)

    (pa, oa), (pb, ob) = setup(), setup()
    for step in range(4):
        grads = [torch.randn_like(p) for p in pa]
        for p, q, g in zip(pa, pb, grads, strict=True):
            p.grad, q.grad = g.clone(), g.clone()
        oa.step()
        _adam_step(ob)  # the first call falls back on step(), which creates the state
        for p, q in zip(pa, pb, strict=True):
            torch.testing.assert_close(q, p, atol=0.0, rtol=0.0, msg=lambda m: f"step {step}: {m}")
    assert ob.state[pb[0]]["step"].item() == 4
    # a loaded state dict is followed (the state tensors are looked up at each call)
    ob.load_state_dict(copy.deepcopy(oa.state_dict()))
    for p, q in zip(pa, pb, strict=True):
        p.grad = q.grad = torch.ones_like(p)
    oa.step()
    _adam_step(ob)
    for p, q in zip(pa, pb, strict=True):
        torch.testing.assert_close(q, p, atol=0.0, rtol=0.0)
    # a parameter without a gradient: optimizer.step() skips it, and so does the fallback
    pb[1].grad = None
    before = pb[1].detach().clone()
    _adam_step(ob)
    torch.testing.assert_close(pb[1].detach(), before, atol=0.0, rtol=0.0)


def test_direct_adam_step_falls_back_on_other_optimisers():
    from pidcrl.objectives.fast_sac import _adam_step

    for make in (lambda p: torch.optim.Adam(p, lr=1e-3), lambda p: torch.optim.Adam(p, lr=1e-3, fused=True, amsgrad=True),
                 lambda p: torch.optim.SGD(p, lr=1e-3)):
        torch.manual_seed(0)
        pa, pb = [torch.nn.Parameter(torch.randn(4, 3))], [torch.nn.Parameter(torch.randn(4, 3))]
        with torch.no_grad():
            pb[0].copy_(pa[0])
        oa, ob = make(pa), make(pb)
        for _ in range(3):
            g = torch.randn(4, 3)
            pa[0].grad, pb[0].grad = g.clone(), g.clone()
            oa.step()
            _adam_step(ob)
        torch.testing.assert_close(pb[0], pa[0], atol=0.0, rtol=0.0)
