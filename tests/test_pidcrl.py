import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, SerialEnv
from torchrl.envs.utils import check_env_specs

from pidcrl.agent import AIMConfig, SACConfig, make_aim, make_sac_agent
from pidcrl.curricula import PIDCRL, AgentNetworks, PIDCRLConfig, make_curriculum
from pidcrl.envs.torchrl_env import make_env
from pidcrl.mazes import MAZES
from pidcrl.overrides import ConfigError
from pidcrl.palette import Palette, PaletteCheckpointError, PaletteConfig, SamplerConfig, ScheduleConfig, UNetConfig
from pidcrl.transforms import PaletteInpainting, TrajectoryHeatmap
from pidcrl.transforms.goal_selection import AverageSelection, twin_q_over_trajectory

U = MAZES["PointUMaze"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny Palette model for the U maze (shapes, keys, plumbing; not quality)."""
    cfg = PaletteConfig(resolution=16, unet=UNetConfig(base_channels=8, channel_mult=(1, 2), groups=4, attention_heads=2),
                        schedule=ScheduleConfig(num_timesteps=10, beta_start=1e-2, beta_end=0.5))
    cfg.sampling.steps, cfg.sampling.bf16 = 2, False
    return Palette(U, cfg).save(tmp_path_factory.mktemp("palette") / "palette.pt")


def chain(checkpoint, k=3):
    inpaint = PaletteInpainting(checkpoint, spec=U, k=k, seed=0)
    return Compose(TrajectoryHeatmap(inpaint.geometry), inpaint, AverageSelection(seed=0))


# ------------------------------------------------------------------ PaletteInpainting
@pytest.mark.parametrize("num_envs", [1, 2])
def test_inpainting_on_env_with_check_env_specs(checkpoint, num_envs):
    env = make_env(U, num_envs=num_envs, seed=0).append_transform(chain(checkpoint))
    check_env_specs(env)
    td = env.rollout(3)
    assert td["next", "candidate_goals"].shape == (num_envs, 3, 3, 2)
    assert td["next", "candidate_valid"].shape == (num_envs, 3, 3)
    assert td["next", "curriculum_goal"].shape == (num_envs, 3, 2)


@pytest.mark.parametrize("selector", ["progress", "novelty"])
def test_score_selector_on_env_with_check_env_specs(checkpoint, selector):
    """A score-based selector that needs no agent (the maze-progress oracle, the heatmap's novelty)
    writes its probabilities as a spec'd key of the env."""
    from pidcrl.transforms.goal_selection import MazeProgressSelection, NoveltySelection

    inpaint = PaletteInpainting(checkpoint, spec=U, k=3, seed=0)
    sel = (MazeProgressSelection(spec=U, seed=0) if selector == "progress"
           else NoveltySelection(geometry=inpaint.geometry, seed=0))
    env = make_env(U, num_envs=2, seed=0).append_transform(
        Compose(TrajectoryHeatmap(inpaint.geometry), inpaint, sel))
    check_env_specs(env)
    td = env.rollout(3)
    probs = td["next", "selection_probs"]
    assert probs.shape == (2, 3, 3) and torch.all(probs[~td["next", "candidate_valid"]] == 0)


def _inpaint_known(inpaint, monkeypatch, known, valid):
    """Palette's proposals replaced by ``known`` candidates (the untrained model's are rarely valid)."""
    propose = inpaint.palette.propose

    def replaced(*args, **kwargs):
        out = propose(*args, **kwargs)
        out["goals"], out["valid"] = known.expand_as(out["goals"]).clone(), valid.expand_as(out["valid"]).clone()
        return out

    monkeypatch.setattr(inpaint.palette, "propose", replaced)


@pytest.mark.parametrize("num_envs", [1, 2])
def test_aim_selector_on_env_with_check_env_specs(checkpoint, num_envs, monkeypatch):
    """The AIM selector reads its start from any key: on an env, the agent's position
    (``achieved_goal``), so each step ranks the candidates by AIM's distance from where the agent is.
    (The Q selectors on an env: the next test.)"""
    from pidcrl.transforms.goal_selection import AIMSelection, _aim_scores

    aim_loss, _, _ = make_aim(U, AIMConfig(hidden=(8, 8)), SACConfig())
    inpaint = PaletteInpainting(checkpoint, spec=U, k=3, seed=0)
    known = torch.tensor([[4.0, 0.0], [8.0, 8.0], [0.0, 8.0]])
    _inpaint_known(inpaint, monkeypatch, known, torch.tensor([True, True, False]))
    sel = AIMSelection(aim_loss, start_key="achieved_goal", temperature=0.0, seed=0)
    env = make_env(U, num_envs=num_envs, seed=0).append_transform(
        Compose(TrajectoryHeatmap(inpaint.geometry), inpaint, sel))
    check_env_specs(env)
    nxt = env.rollout(3)["next"]
    probs = nxt["selection_probs"].reshape(-1, 3)
    assert probs.shape == (num_envs * 3, 3) and torch.all(probs[:, 2] == 0) and torch.all(probs.amax(-1) == 1)
    # at temperature 0: of the two valid candidates, the one AIM puts farther from the agent
    far = -_aim_scores(aim_loss, nxt["achieved_goal"].reshape(-1, 2), known[:2].expand(num_envs * 3, 2, 2))
    torch.testing.assert_close(nxt["curriculum_goal"].reshape(-1, 2), known[far.argmax(-1)])
    assert not nxt["selection_fallback"].any()


@pytest.mark.parametrize("selector", ["q", "aim_q"])
@pytest.mark.parametrize("num_envs", [1, 2])
def test_q_selectors_on_env_with_check_env_specs(checkpoint, selector, num_envs, monkeypatch):
    """A step holds no episode, so on an env the Q selectors score each candidate at the step's own
    observation (``episode_key=None``): ``Q(o, g, pi(o, g))``, and AIM + Q adds ``-f(s, g)`` from
    the agent's position. At temperature 0 each step takes the best valid candidate."""
    from pidcrl.transforms.goal_selection import AIMQSelection, QSelection, _aim_scores, policy_value

    torch.manual_seed(0)
    env = make_env(U, num_envs=num_envs, seed=0)
    agent = make_sac_agent(env, U, SACConfig(hidden=(16, 16)))
    aim_loss, _, _ = make_aim(U, AIMConfig(hidden=(8, 8)), SACConfig())
    inpaint = PaletteInpainting(checkpoint, spec=U, k=3, seed=0)
    known = torch.tensor([[4.0, 0.0], [8.0, 8.0], [0.0, 8.0]])
    _inpaint_known(inpaint, monkeypatch, known, torch.tensor([True, True, False]))
    sel = (QSelection(agent.loss, episode_key=None, temperature=0.0, seed=0) if selector == "q" else
           AIMQSelection(agent.loss, aim_loss, episode_key=None, start_key="achieved_goal", temperature=0.0, seed=0))
    env = env.append_transform(Compose(TrajectoryHeatmap(inpaint.geometry), inpaint, sel))
    check_env_specs(env)
    nxt = env.rollout(4)["next"]
    obs, here = nxt["observation"].reshape(-1, 1, nxt["observation"].shape[-1]), nxt["achieved_goal"].reshape(-1, 2)
    goals = known[:2].expand(obs.shape[0], 2, 2)
    score = policy_value(agent.loss, obs.expand(-1, 2, -1), goals)
    if selector == "aim_q":
        score = 10.0 * score - _aim_scores(aim_loss, here, goals)
    assert (score[:, 0] - score[:, 1]).abs().min() > 1e-4  # a ranking to get right at every step
    torch.testing.assert_close(nxt["curriculum_goal"].reshape(-1, 2), known[score.argmax(-1)])
    probs = nxt["selection_probs"].reshape(-1, 3)
    assert torch.all(probs[:, 2] == 0) and torch.all(probs.amax(-1) == 1) and not nxt["selection_fallback"].any()


def test_inpainting_in_serial_env(checkpoint):
    env = SerialEnv(2, lambda: make_env("PointUMaze").append_transform(chain(checkpoint, k=2)))
    check_env_specs(env)
    assert env.rollout(2)["candidate_status"].shape == (2, 1, 2, 2)
    env.close()


def test_inpainting_on_replay_buffer_writes_k_candidates_and_images(checkpoint):
    inpaint = PaletteInpainting(checkpoint, k=4, images_key="inpainted", seed=1)
    rb = ReplayBuffer(storage=LazyTensorStorage(8), batch_size=2)
    rb.extend(make_env(U, num_envs=3, seed=0).rollout(20))
    rb.append_transform(TrajectoryHeatmap(inpaint.geometry, in_key=("next", "achieved_goal")))
    rb.append_transform(inpaint)
    drawn_from = inpaint.generator.get_state()
    s = rb.sample()
    H, W = inpaint.geometry.shape
    assert s["candidate_goals"].shape == (2, 4, 2) and s["inpainted"].shape == (2, 4, 3, H, W)
    # every known (unmasked) pixel of the heatmap comes out unchanged, in each candidate's own mask
    masks = inpaint.palette.masks(s["heatmap"], k=4, generator=torch.Generator().set_state(drawn_from))
    m = masks.expand_as(s["inpainted"])
    known = s["heatmap"][:, None].expand_as(s["inpainted"])
    assert (~m).any() and torch.equal(s["inpainted"][~m], known[~m])
    assert not torch.equal(s["inpainted"][m], known[m])  # and the masked ones are drawn anew


def test_inpainting_refuses_mismatched_maze_and_geometry(checkpoint, tmp_path):
    with pytest.raises(PaletteCheckpointError, match="trained on PointUMaze, not on PointSpiralMaze"):
        PaletteInpainting(checkpoint, spec="PointSpiralMaze")
    with pytest.raises(PaletteCheckpointError, match="does not exist"):
        PaletteInpainting(tmp_path / "nothing.pt")
    from pidcrl.geometry import PixelGeometry

    wrong = TrajectoryHeatmap(PixelGeometry.from_maze(U, resolution=64))
    env = make_env(U, seed=0).append_transform(Compose(wrong, PaletteInpainting(checkpoint, k=2)))
    with pytest.raises(PaletteCheckpointError, match="PaletteInpainting.geometry"):
        env.reset()
    with pytest.raises(ValueError, match="k must be >= 1"):
        PaletteInpainting(checkpoint, k=0)
    # a sampler override the model cannot run is refused at construction, not at the first call
    with pytest.raises(ConfigError, match=r"sampling.steps must be .*10"):
        PaletteInpainting(checkpoint, sampling=SamplerConfig(steps=11))
    with pytest.raises(ConfigError, match="sampling.sampler must be 'ddim' or 'ddpm'"):
        PaletteInpainting(checkpoint, sampling=SamplerConfig(sampler="euler"))
    assert PaletteInpainting(checkpoint, sampling=SamplerConfig(steps=10, sampler="ddpm")).sampling.steps == 10


# ------------------------------------------------------------------ PIDCRL curriculum
def agent_networks():
    env = make_env(U, num_envs=2, seed=0)
    agent = make_sac_agent(env, U, SACConfig(hidden=(16, 16)))
    aim_loss, _, _ = make_aim(U, AIMConfig(hidden=(8, 8)), SACConfig())
    return env, agent, AgentNetworks(sac_loss=agent.loss, aim_loss=aim_loss)


@pytest.mark.parametrize("selector", ["average", "aim", "q", "aim_q", "progress", "novelty"])
def test_pidcrl_proposes_goals_with_every_selector(checkpoint, selector):
    env, agent, nets = agent_networks()
    cur = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=4, selector=selector), seed=0)
    torch.testing.assert_close(cur.initial_goals(2), torch.tensor([U.goal] * 2))
    episodes = env.rollout(30, agent.actor)
    assert cur.walk_anchors() is None
    goals = cur.next_goals(episodes, nets)
    assert goals.shape == (2, 2) and torch.isfinite(goals).all()
    anchors = cur.walk_anchors()  # the valid candidates of that call, NaN elsewhere
    assert anchors.shape == (2, 4, 2) and int(torch.isfinite(anchors).all(-1).sum()) == cur.valid
    assert U.in_bounds(goals.double().numpy()).all()
    td = cur.propose(episodes, nets)
    assert td["candidate_goals"].shape == (2, 4, 2) and td["curriculum_goal"].shape == (2, 2)
    assert cur.calls == 1


def _replace_candidates(cur, monkeypatch, *, valid, goals=None):
    """Makes ``cur``'s Palette return these candidates (each episode the same ``goals`` ``[k, 2]``,
    else the model's own) with this validity ``[k]``, in place of what the untrained model draws."""
    propose = cur.inpainting.palette.propose

    def replaced(*args, **kwargs):
        out = propose(*args, **kwargs)
        if goals is not None:
            out["goals"] = torch.as_tensor(goals).expand_as(out["goals"]).clone()
        out["valid"] = torch.as_tensor(valid).expand_as(out["valid"]).clone()
        return out

    monkeypatch.setattr(cur.inpainting.palette, "propose", replaced)


def _known_candidates(cur, monkeypatch):
    """Four known candidates, the last invalid: the untrained model rarely yields more than one
    valid candidate, which no selector has to rank."""
    known = torch.tensor([[4.0, 0.0], [8.0, 2.0], [8.0, 8.0], [0.0, 8.0]])  # (0, 8): the final goal, invalid
    _replace_candidates(cur, monkeypatch, goals=known, valid=[True, True, True, False])
    return known


@pytest.mark.parametrize("selector", ["average", "aim", "q", "aim_q", "progress", "novelty"])
def test_every_selector_ranks_several_valid_candidates_by_its_rule(checkpoint, selector, monkeypatch):
    """With three valid candidates and an invalid one at the final goal: averaging gives their mean;
    the maze-progress oracle and novelty (farthest from where the episode went, near the start)
    pick (8, 8); at temperature 0 every score selector puts probability 1 on one valid candidate and
    returns it; at temperature 1 its probabilities are a distribution over the valid ones that
    depends on the candidate (the networks' scores differ between goals)."""
    env, agent, nets = agent_networks()
    episodes = env.rollout(30, agent.actor)
    cold = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=4, selector=selector, temperature=0.0), seed=0)
    known = _known_candidates(cold, monkeypatch)
    td = cold.propose(episodes, nets)
    goals = td["curriculum_goal"]
    assert td["candidate_valid"].sum() == 6
    if selector == "average":
        torch.testing.assert_close(goals, known[:3].mean(0).expand(2, 2))
        return
    probs = td["selection_probs"]
    assert torch.equal(probs.sum(-1), torch.ones(2)) and torch.equal(probs.amax(-1), torch.ones(2))
    assert (probs[:, 3] == 0).all()
    torch.testing.assert_close(goals, known[probs.argmax(-1)])
    if selector in ("progress", "novelty"):
        torch.testing.assert_close(goals, torch.tensor([[8.0, 8.0]] * 2))
    warm = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=4, selector=selector, temperature=1.0), seed=0)
    _known_candidates(warm, monkeypatch)
    probs = warm.propose(episodes, nets)["selection_probs"]
    torch.testing.assert_close(probs.sum(-1), torch.ones(2))
    assert (probs[:, 3] == 0).all() and (probs[:, :3] > 0).all()
    assert (probs[:, :3].amax(-1) - probs[:, :3].amin(-1) > 1e-6).all()


@pytest.mark.parametrize("selector", ["average", "aim_q"])
def test_pidcrl_without_a_valid_candidate_keeps_the_episodes_curriculum_goal(checkpoint, selector, monkeypatch):
    """No valid candidate: the next goal is the finished episode's curriculum goal (its first
    step's, not a random-walk goal it got after success), and each such episode is counted."""
    env, agent, nets = agent_networks()
    cur = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=3, selector=selector), seed=0)
    _replace_candidates(cur, monkeypatch, valid=[False] * 3)
    episodes = env.rollout(10, agent.actor)
    first, walk = torch.tensor([[1.0, 2.0], [6.0, 0.5]]), torch.tensor([[7.0, 7.0], [3.0, 9.0]])
    goals = torch.cat([first[:, None].expand(2, 4, 2), walk[:, None].expand(2, 6, 2)], 1)  # changes at step 4
    episodes["desired_goal"], episodes["next", "desired_goal"] = goals.clone(), goals.clone()
    assert torch.equal(cur.next_goals(episodes, nets), first)
    assert cur.fallbacks == 2 and cur.stats()["fallbacks"] == 2 and cur.valid == 0
    assert torch.equal(cur.next_goals(episodes, nets), first) and cur.stats()["fallbacks"] == 4


@pytest.mark.parametrize("project", [False, True])
def test_pidcrl_project_to_free_moves_an_average_out_of_the_wall(checkpoint, project, monkeypatch):
    env, agent, nets = agent_networks()
    cur = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=2, selector="average", project_to_free=project), seed=0)
    # one candidate in each corridor: their mean (2, 3.5) is inside the U's wall
    _replace_candidates(cur, monkeypatch, goals=[[2.0, 0.5], [2.0, 6.5]], valid=[True, True])
    goals = cur.next_goals(env.rollout(5, agent.actor), nets)
    torch.testing.assert_close(goals, torch.tensor([[2.0, 1.6 if project else 3.5]] * 2))
    PIDCRLConfig(selector="aim", project_to_free=True).validate()  # the others ignore it (see below)


def test_pidcrl_every_n_keeps_goals_between_calls(checkpoint):
    env, agent, nets = agent_networks()
    cur = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=2, selector="average", every=3), seed=0)
    episodes = env.rollout(10, agent.actor)
    first = cur.next_goals(episodes, nets)
    assert torch.equal(cur.next_goals(episodes, nets), first) and torch.equal(cur.next_goals(episodes, nets), first)
    cur.next_goals(episodes, nets)
    assert cur.calls == 2 and cur.batches == 4


def test_pidcrl_stats_survive_a_checkpoint(checkpoint):
    """A resumed run's summary counts the curriculum's time before the checkpoint too."""
    env, agent, nets = agent_networks()
    cur = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=2, selector="average"), seed=0)
    cur.next_goals(env.rollout(10, agent.actor), nets)
    assert cur.time_s > 0
    resumed = PIDCRL(U, PIDCRLConfig(checkpoint=str(checkpoint), k=2, selector="average"), seed=0)
    resumed.load_state_dict(cur.state_dict())
    assert resumed.stats() == cur.stats()


def test_pidcrl_channels_last_proposes_the_same_candidates():
    """``pidcrl.channels_last`` changes the UNet's memory layout, not its goals (the shipped model).

    One UNet call agrees to float rounding. A whole proposal agrees only approximately: the
    convolution kernels of the two layouts round differently (by how much depends on the CPU's
    vector unit), and the sampler's denoising steps carry those differences into the inpainted
    marker. On an AMD EPYC with AVX-512 markers moved by up to 0.04 world units (about a tenth of
    a pixel) and a candidate near the validity test's edge could be valid in one layout only; on
    CPUs with AVX2 only or with AMX they had agreed to 1e-4. So the test asks for the same pixel
    (half a pixel's tolerance) and the same validity for most candidates.
    """
    torch.manual_seed(0)  # the networks' initialisation, hence the episodes: fixed, so the test is too
    env, agent, nets = agent_networks()
    episodes = env.rollout(30, agent.actor)
    out, eps = {}, {}
    for layout in (False, True):
        cur = PIDCRL(U, PIDCRLConfig(k=4, selector="average", channels_last=layout), seed=0)
        network = cur.inpainting.palette.network
        weight = next(p for p in network.parameters() if p.dim() == 4)
        assert weight.is_contiguous(memory_format=torch.channels_last) == layout
        out[layout] = cur.propose(episodes, nets)
        g = torch.Generator().manual_seed(0)
        shape = (2, network.config.image_channels, *cur.inpainting.geometry.shape)
        cond, x_t = torch.randn(shape, generator=g), torch.randn(shape, generator=g)
        mask = torch.rand(shape[:1] + (1,) + shape[2:], generator=g) < 0.3
        with torch.no_grad():
            eps[layout] = network(cond, x_t, mask, torch.full((2,), 500.0))
        pixel_size = cur.inpainting.geometry.pixel_size
    torch.testing.assert_close(eps[True], eps[False], atol=1e-4, rtol=1e-4)
    same_validity = out[True]["candidate_valid"] == out[False]["candidate_valid"]
    assert same_validity.float().mean() >= 0.75
    valid = out[False]["candidate_valid"] & out[True]["candidate_valid"]
    assert valid.any()
    torch.testing.assert_close(out[True]["candidate_goals"][valid], out[False]["candidate_goals"][valid],
                               atol=0.5 * pixel_size, rtol=0)


def test_recipes_project_to_free_leaves_the_other_selectors_usable():
    """The U and N recipes turn project_to_free on; ``--set pidcrl.selector=aim`` must still run."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("point_umaze", Path(__file__).parents[1] / "recipes" / "point_umaze.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    assert recipe.RECIPE.rl.pidcrl.project_to_free
    env, agent, nets = agent_networks()
    episodes = env.rollout(10, agent.actor)
    for selector in ("aim", "q", "aim_q"):
        cfg = recipe.RECIPE.train_config("pidcrl", seed=0, overrides=[f"pidcrl.selector={selector}"])
        cfg.validate()
        cur = PIDCRL(U, PIDCRLConfig(k=2, selector=selector, project_to_free=True), seed=0)
        assert cur.next_goals(episodes, nets).shape == (2, 2)


def test_twin_q_matches_sac_loss_q_values():
    env, agent, nets = agent_networks()
    episodes = env.rollout(5, agent.actor)
    goals = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]] * 2)
    q = twin_q_over_trajectory(agent.loss, episodes, goals)
    loss = agent.loss
    expected = []
    for j in range(2):
        td = episodes.clone()
        td["desired_goal"] = goals[:, j, None].expand(2, 5, 2)
        per_net = []
        for i in range(2):
            with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
                per_net.append(loss.qvalue_network(td.clone())["state_action_value"])
        expected.append(torch.stack(per_net).mean(0)[..., 0].mean(-1))
    torch.testing.assert_close(q, torch.stack(expected, -1))


def test_pidcrl_config_errors(checkpoint, unshipped_maze):
    with pytest.raises(ConfigError, match="unknown pidcrl.selector"):
        PIDCRLConfig(selector="best").validate()
    with pytest.raises(ConfigError, match="does not exist"):
        PIDCRLConfig(checkpoint="/no/such/palette.pt").validate()
    with pytest.raises(ConfigError, match="pidcrl.k must be an integer >= 1"):
        PIDCRLConfig(k=0).validate()
    with pytest.raises(PaletteCheckpointError, match="ships no Palette checkpoint for MediumTest"):
        make_curriculum("pidcrl", unshipped_maze, pidcrl=PIDCRLConfig())
