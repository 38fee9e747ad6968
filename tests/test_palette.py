import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pidcrl.cli import main
from pidcrl.dataset import TrajectoryRecorder, load_trajectories
from pidcrl.image import MarkerStatus, draw_heatmap, make_masks, non_white
from pidcrl.mazes import MAZES
from pidcrl.overrides import ConfigError, apply_overrides
from pidcrl.palette import (
    MaskConfig,
    NoiseSchedule,
    Palette,
    PaletteCheckpointError,
    PaletteConfig,
    PaletteUNet,
    SamplerConfig,
    ScheduleConfig,
    UNetConfig,
    ddim_sample,
    ddpm_sample,
    load_palette,
    palette_loss,
)
from pidcrl.palette.diffusion import ddim_timesteps
from pidcrl.palette.train import select_episodes, split_episodes, train_palette, training_batch

U = MAZES["PointUMaze"]
TINY_UNET = dict(base_channels=8, channel_mult=(1, 2), groups=4, attention_heads=2)


def tiny_config(**kw) -> PaletteConfig:
    cfg = PaletteConfig(resolution=16, unet=UNetConfig(**TINY_UNET), schedule=ScheduleConfig(num_timesteps=100, beta_start=1e-3, beta_end=0.2),
                        num_threads=1, checkpoint_every=50, bf16=False)  # fp32: the same on every CPU
    cfg.sampling.bf16 = False
    return apply_overrides(cfg, [f"{k}={v}" for k, v in kw.items()])


def oracle(schedule: NoiseSchedule, x0: torch.Tensor):
    """A 'model' that returns the true noise of x_t given the clean image x0."""
    def model(cond, x_t, mask, t):
        return schedule.predict_eps(x_t, t.round().long(), x0)
    return model


# ------------------------------------------------------------------------ schedule
def test_q_sample_statistics():
    s = NoiseSchedule()
    x0 = torch.full((20000, 1, 1, 1), 0.6)
    for t in (0, 250, 999):
        tt = torch.full((20000,), t)
        x = s.q_sample(x0, tt, torch.randn(x0.shape, generator=torch.Generator().manual_seed(t)))
        a = s.alphas_cumprod[t].item()
        assert abs(x.mean().item() - a**0.5 * 0.6) < 0.02
        assert abs(x.std().item() - (1 - a) ** 0.5) < 0.02
    assert s.alphas_cumprod[-1] < 1e-4  # x_T is (almost) pure noise


def test_trailing_timesteps_start_at_T_minus_one():
    assert ddim_timesteps(1000, 4) == [999, 749, 499, 249]
    assert ddim_timesteps(1000, 1) == [999]
    assert ddim_timesteps(10, 10) == list(range(9, -1, -1))
    with pytest.raises(ValueError, match=r"sampling steps must be in \[1, 1000\], got 0"):
        ddim_timesteps(1000, 0)


# ------------------------------------------------------------------------ samplers
@pytest.mark.parametrize("steps", [1, 4, 25])
def test_ddim_given_the_true_noise_returns_x0(steps):
    s = NoiseSchedule(ScheduleConfig(num_timesteps=100))
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand((3, 3, 8, 8), generator=g, dtype=torch.float64) * 2 - 1
    mask = torch.rand((3, 1, 8, 8), generator=g) < 0.5
    known = torch.where(mask, 0.0, x0)  # masked pixels are unknown to the sampler
    out = ddim_sample(oracle(s, x0), s, known, mask, steps=steps, generator=g)
    torch.testing.assert_close(out, x0, atol=1e-9, rtol=0)


def test_ddpm_given_the_true_noise_returns_x0():
    s = NoiseSchedule(ScheduleConfig(num_timesteps=100))
    g = torch.Generator().manual_seed(1)
    x0 = torch.rand((2, 3, 8, 8), generator=g, dtype=torch.float64) * 2 - 1
    mask = torch.ones((2, 1, 8, 8), dtype=torch.bool)
    out = ddpm_sample(oracle(s, x0), s, torch.zeros_like(x0), mask, generator=g)
    torch.testing.assert_close(out, x0, atol=1e-9, rtol=0)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_known_pixels_are_unchanged_after_sampling(sampler):
    torch.manual_seed(0)
    net = PaletteUNet(UNetConfig(**TINY_UNET))
    for p in net.parameters():  # a non-trivial (random) network: zero-initialised layers get weights too
        torch.nn.init.normal_(p, std=0.2)
    s = NoiseSchedule(ScheduleConfig(num_timesteps=20))
    g = torch.Generator().manual_seed(2)
    known = torch.rand((4, 3, 16, 16), generator=g) * 2 - 1
    mask = torch.rand((4, 1, 16, 16), generator=g) < 0.3
    fn = ddim_sample if sampler == "ddim" else ddpm_sample
    out = fn(net, s, known, mask, generator=g)
    m = mask.expand_as(known)
    assert torch.equal(out[~m], known[~m])
    assert not torch.equal(out[m], known[m])


class RecordingModel:
    """A deliberately imperfect noise predictor, ``eps_hat = 0.5 x_t + 0.1 t / T``, that records
    the ``(x_t, t)`` of every call: with it every intermediate step shapes the output."""

    def __init__(self, num_timesteps):
        self.T, self.calls = num_timesteps, []

    def __call__(self, cond, x_t, mask, t):
        self.calls.append((x_t.clone().numpy(), t.numpy().copy()))
        return 0.5 * x_t + 0.1 * t[:, None, None, None] / self.T


def _numpy_schedule(cfg):
    """Betas and abar of the linear schedule, in float64 numpy (independent of NoiseSchedule)."""
    betas = np.linspace(cfg.beta_start, cfg.beta_end, cfg.num_timesteps, dtype=np.float64)
    return betas, np.cumprod(1.0 - betas)


def _trailing_timesteps(T, steps):
    """diffusers' "trailing" spacing, ``round(arange(T, 0, -T / S)) - 1``, in numpy."""
    return (np.round(np.arange(T, 0, -T / steps)).astype(np.int64) - 1).tolist()


def _sampler_inputs(seed):
    g = torch.Generator().manual_seed(seed)
    known = torch.rand((2, 3, 4, 4), generator=g, dtype=torch.float64) * 2 - 1
    mask = torch.rand((2, 1, 4, 4), generator=g) < 0.6
    return known, mask


@pytest.mark.parametrize("clip_x0", [False, True])
def test_ddim_feeds_the_model_the_closed_form_x_t_at_every_step(clip_x0):
    """Closed form (DDIM, Song et al. 2021, eq. 12 with eta = 0): ``x0_hat = (x_t - sqrt(1 - abar_t)
    eps) / sqrt(abar_t)``; with ``clip_x0`` pidcrl clips ``x0_hat`` to [-1, 1] and recomputes
    ``eps = (x_t - sqrt(abar_t) x0_hat) / sqrt(1 - abar_t)``; then ``x_t' = sqrt(abar_t') x0_hat +
    sqrt(1 - abar_t') eps`` (``abar_-1 = 1``) and the known pixels are pasted back. Timesteps:
    diffusers' "trailing" spacing, ``round(arange(T, 0, -T / S)) - 1``."""
    cfg = ScheduleConfig(num_timesteps=50, beta_start=1e-3, beta_end=0.2)
    steps, T = 7, cfg.num_timesteps
    known, mask = _sampler_inputs(0)
    model = RecordingModel(T)
    out = ddim_sample(model, NoiseSchedule(cfg), known, mask, steps=steps, generator=torch.Generator().manual_seed(5),
                      clip_x0=clip_x0)

    _, abar = _numpy_schedule(cfg)
    ts = _trailing_timesteps(T, steps)
    m, k = mask.expand_as(known).numpy(), known.numpy()
    x = np.where(m, torch.randn(known.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64).numpy(), k)
    assert [int(t[0]) for _, t in model.calls] == ts == [49, 42, 35, 28, 20, 13, 6]
    for i, t in enumerate(ts):
        np.testing.assert_allclose(model.calls[i][0], x, atol=1e-10, rtol=0, err_msg=f"x_t fed at step {i} (t={t})")
        eps = 0.5 * x + 0.1 * t / T
        x0 = (x - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t])
        if clip_x0:
            x0 = np.clip(x0, -1, 1)
            eps = (x - np.sqrt(abar[t]) * x0) / np.sqrt(1 - abar[t])
        a_prev = abar[ts[i + 1]] if i + 1 < len(ts) else 1.0
        x = np.where(m, np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps, k)
    np.testing.assert_allclose(out.numpy(), x, atol=1e-10, rtol=0)
    assert len(model.calls) == steps


@pytest.mark.parametrize("clip_x0", [False, True])
def test_ddpm_feeds_the_model_the_closed_form_x_t_at_every_step(clip_x0):
    """Closed form (DDPM, Ho et al. 2020, eqs. 6-7): the posterior ``q(x_{t-1} | x_t, x0_hat)`` has
    mean ``beta_t sqrt(abar_{t-1}) / (1 - abar_t) x0_hat + (1 - abar_{t-1}) sqrt(alpha_t) / (1 -
    abar_t) x_t`` and variance ``beta_t (1 - abar_{t-1}) / (1 - abar_t)`` (no noise at t = 0);
    ``x0_hat`` as in DDIM (clipped to [-1, 1] with ``clip_x0``); known pixels pasted back after
    every step. The generator gives the initial noise, then one draw per step t = T-1 .. 1."""
    cfg = ScheduleConfig(num_timesteps=12, beta_start=1e-2, beta_end=0.3)
    T = cfg.num_timesteps
    known, mask = _sampler_inputs(1)
    model = RecordingModel(T)
    out = ddpm_sample(model, NoiseSchedule(cfg), known, mask, generator=torch.Generator().manual_seed(7),
                      clip_x0=clip_x0)

    betas, abar = _numpy_schedule(cfg)
    g = torch.Generator().manual_seed(7)
    draw = lambda: torch.randn(known.shape, generator=g, dtype=torch.float64).numpy()  # noqa: E731
    m, k = mask.expand_as(known).numpy(), known.numpy()
    x = np.where(m, draw(), k)
    assert [int(t[0]) for _, t in model.calls] == list(range(T - 1, -1, -1))
    for i, t in enumerate(range(T - 1, -1, -1)):
        np.testing.assert_allclose(model.calls[i][0], x, atol=1e-10, rtol=0, err_msg=f"x_t fed at t={t}")
        eps = 0.5 * x + 0.1 * t / T
        x0 = (x - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t])
        if clip_x0:
            x0 = np.clip(x0, -1, 1)
        a_prev = abar[t - 1] if t > 0 else 1.0
        mean = betas[t] * np.sqrt(a_prev) / (1 - abar[t]) * x0 + (1 - a_prev) * np.sqrt(1 - betas[t]) / (1 - abar[t]) * x
        x = mean + np.sqrt(betas[t] * (1 - a_prev) / (1 - abar[t])) * draw() if t > 0 else mean
        x = np.where(m, x, k)
    np.testing.assert_allclose(out.numpy(), x, atol=1e-10, rtol=0)


@pytest.mark.parametrize("clip_x0", [False, True])
def test_respaced_ddpm_feeds_the_model_the_closed_form_x_t_at_every_step(clip_x0):
    """Respaced DDPM (Nichol & Dhariwal 2021, section 4): the chain visits the trailing timesteps
    ``ts`` and each jump ``t -> t'`` uses the posterior of the forward step with ``beta = 1 -
    abar_t / abar_t'``; the last jump (to ``abar = 1``) lands on ``x0_hat`` without noise."""
    cfg = ScheduleConfig(num_timesteps=40, beta_start=1e-3, beta_end=0.2)
    steps, T = 6, cfg.num_timesteps
    known, mask = _sampler_inputs(2)
    model = RecordingModel(T)
    out = ddpm_sample(model, NoiseSchedule(cfg), known, mask, steps=steps, generator=torch.Generator().manual_seed(9),
                      clip_x0=clip_x0)

    _, abar = _numpy_schedule(cfg)
    ts = _trailing_timesteps(T, steps)
    g = torch.Generator().manual_seed(9)
    draw = lambda: torch.randn(known.shape, generator=g, dtype=torch.float64).numpy()  # noqa: E731
    m, k = mask.expand_as(known).numpy(), known.numpy()
    x = np.where(m, draw(), k)
    assert [int(t[0]) for _, t in model.calls] == ts and len(ts) == steps
    for i, t in enumerate(ts):
        np.testing.assert_allclose(model.calls[i][0], x, atol=1e-10, rtol=0, err_msg=f"x_t fed at step {i} (t={t})")
        eps = 0.5 * x + 0.1 * t / T
        x0 = (x - np.sqrt(1 - abar[t]) * eps) / np.sqrt(abar[t])
        if clip_x0:
            x0 = np.clip(x0, -1, 1)
        a_prev = abar[ts[i + 1]] if i + 1 < len(ts) else 1.0
        beta = 1 - abar[t] / a_prev
        mean = beta * np.sqrt(a_prev) / (1 - abar[t]) * x0 + (1 - a_prev) * np.sqrt(1 - beta) / (1 - abar[t]) * x
        x = mean + np.sqrt(beta * (1 - a_prev) / (1 - abar[t])) * draw() if i + 1 < len(ts) else mean
        x = np.where(m, x, k)
    np.testing.assert_allclose(out.numpy(), x, atol=1e-10, rtol=0)


def test_ddpm_with_every_step_is_the_full_chain_and_respaced_ddpm_returns_x0_given_the_true_noise():
    s = NoiseSchedule(ScheduleConfig(num_timesteps=30))
    known, mask = _sampler_inputs(3)
    full = ddpm_sample(RecordingModel(30), s, known, mask, generator=torch.Generator().manual_seed(4))
    same = ddpm_sample(RecordingModel(30), s, known, mask, steps=30, generator=torch.Generator().manual_seed(4))
    assert torch.equal(full, same)
    g = torch.Generator().manual_seed(1)
    x0 = torch.rand((2, 3, 8, 8), generator=g, dtype=torch.float64) * 2 - 1
    ones = torch.ones((2, 1, 8, 8), dtype=torch.bool)
    out = ddpm_sample(oracle(s, x0), s, torch.zeros_like(x0), ones, steps=7, generator=g)
    torch.testing.assert_close(out, x0, atol=1e-9, rtol=0)


def test_ddim_matches_diffusers_scheduler():
    diffusers = pytest.importorskip("diffusers")  # in the test extra (pip install -e '.[test]')
    s = NoiseSchedule()
    sched = diffusers.DDIMScheduler(num_train_timesteps=1000, beta_start=1e-4, beta_end=0.02, beta_schedule="linear",
                                    clip_sample=False, timestep_spacing="trailing", set_alpha_to_one=True)
    sched.set_timesteps(5)
    assert [int(t) for t in sched.timesteps] == ddim_timesteps(1000, 5)

    def model(cond, x_t, mask, t):  # any deterministic function of (x_t, t)
        return torch.sin(3 * x_t + t[:, None, None, None] / 100)

    g = torch.Generator().manual_seed(0)
    mask = torch.ones((2, 1, 8, 8), dtype=torch.bool)
    ours = ddim_sample(model, s, torch.zeros(2, 3, 8, 8, dtype=torch.float64), mask, steps=5, generator=g,
                       clip_x0=False)
    x = torch.randn((2, 3, 8, 8), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for t in sched.timesteps:
        x = sched.step(model(None, x, None, torch.full((2,), float(t), dtype=torch.float64)), t, x).prev_sample
    torch.testing.assert_close(ours, x, atol=1e-6, rtol=1e-4)  # diffusers keeps its schedule in float32


# ------------------------------------------------------------------------ loss and net
def test_loss_counts_masked_pixels_only():
    s = NoiseSchedule(ScheduleConfig(num_timesteps=10))
    x0 = torch.zeros(2, 3, 8, 8)
    mask = torch.zeros(2, 1, 8, 8, dtype=torch.bool)
    mask[..., :4] = True

    def make(outside):
        def model(cond, x_t, m, t):
            assert torch.equal(x_t[~m.expand_as(x_t)], x0[~m.expand_as(x0)])  # known pixels enter clean
            assert torch.equal(cond[m.expand_as(cond)], torch.zeros(int(m.sum()) * 3))
            return torch.where(m, 0.0, outside)
        return model

    a = palette_loss(make(0.0), s, x0, mask, generator=torch.Generator().manual_seed(0))
    b = palette_loss(make(123.0), s, x0, mask, generator=torch.Generator().manual_seed(0))
    assert a.item() == b.item() and 0.7 < a.item() < 1.3  # E[noise^2] = 1 over the masked pixels


def test_unet_shapes_zero_init_and_size_check():
    net = PaletteUNet(UNetConfig(base_channels=16, channel_mult=(1, 2, 2)))
    x = torch.randn(2, 3, 32, 24)
    out = net(x, x, torch.ones(2, 1, 32, 24), torch.tensor([3.0, 900.0]))
    assert out.shape == x.shape and torch.equal(out, torch.zeros_like(out))  # zero-initialised output layer
    with pytest.raises(ValueError, match="multiples of 4"):
        net(torch.randn(1, 3, 30, 32), torch.randn(1, 3, 30, 32), torch.ones(1, 1, 30, 32), torch.ones(1))
    with pytest.raises(ValueError, match="groups"):
        PaletteUNet(UNetConfig(base_channels=12, groups=8))


def test_config_errors_name_the_fix():
    with pytest.raises(ConfigError, match="multiple of 8"):
        PaletteConfig(resolution=30).validate()
    with pytest.raises(ConfigError, match="sampling.steps"):
        tiny_config(**{"sampling.steps": 0}).validate()
    with pytest.raises(ConfigError, match="Did you mean 'unet.base_channels'"):
        tiny_config(**{"unet.base_channel": 4})
    cfg = tiny_config(**{"unet.channel_mult": "1,2,2", "sampling.sampler": "ddpm"})
    assert cfg.unet.channel_mult == (1, 2, 2) and PaletteConfig.from_dict(cfg.to_dict()) == cfg


# ------------------------------------------------------------------------ data
def line_dataset(path, n=12, horizon=20, seed=0):
    """A recording of straight runs along the U maze's bottom corridor, the next goal at the run's end."""
    g = torch.Generator().manual_seed(seed)
    ends = torch.rand(n, generator=g) * 7 + 1.0
    with TrajectoryRecorder(path, maze=U.name, seed=seed, horizon=horizon) as rec:
        frac = torch.linspace(0, 1, horizon + 1)
        pos = torch.stack([frac[None] * ends[:, None], torch.zeros(n, horizon + 1)], -1)
        nxt = torch.stack([ends, torch.zeros(n)], -1)
        rec.append(positions=pos, goals=nxt, next_goals=nxt, step=n * horizon)
    return path


def test_split_is_spread_and_disjoint():
    train, held = split_episodes(100, 0.1)
    assert len(held) == 10 and len(train) == 90 and not set(train.tolist()) & set(held.tolist())
    assert held.min() < 20 and held.max() > 80
    assert len(split_episodes(5, 0.0)[1]) == 0


def test_max_step_selects_the_early_episodes(tmp_path):
    path = tmp_path / "d"
    with TrajectoryRecorder(path, maze=U.name, seed=0, horizon=4) as rec:
        for step in (100, 200, 300):
            rec.append(positions=torch.zeros(2, 5, 2), goals=torch.zeros(2, 2), next_goals=torch.zeros(2, 2), step=step)
    data = load_trajectories(path)
    assert select_episodes(data, 0).shape[0] == 6  # 0: all
    early = select_episodes(data, 250)
    assert early.shape[0] == 4 and early["step"].max() == 200 and early["meta"]["maze"] == U.name
    with pytest.raises(ConfigError, match="first episode ends at step 100; raise max_step"):
        select_episodes(data, 50)
    with pytest.raises(ConfigError, match="max_step must be an integer >= 0"):
        tiny_config(max_step=-1).validate()


def test_recipe_trains_palette_until_the_teacher_first_succeeds(tmp_path, monkeypatch):
    """``palette_until_teacher_success`` reads the teacher's eval.csv: max_step = its first
    evaluation at success 1.0, or every episode when there is none."""
    from pidcrl.config import TrainConfig
    from pidcrl.palette import train as palette_train
    from pidcrl.recipe import Recipe, run_recipe

    teacher = tmp_path / "root" / "teacher" / "seed0"
    line_dataset(teacher / "dataset")
    seen = []
    monkeypatch.setattr(palette_train, "train_palette", lambda cfg, data, out, **kw: seen.append(cfg.max_step) or out)
    recipe = Recipe(rl=TrainConfig(), palette=tiny_config(), palette_until_teacher_success=True)
    for rows, expected in ((["1000,0.5", "2000,1.0", "3000,1.0"], 2000), (["1000,0.5"], 0)):
        (teacher / "eval.csv").write_text("step,success_rate\n" + "\n".join(rows) + "\n")
        run_recipe(recipe, ["palette", "--out", str(tmp_path / "root"), "--no-progress"])
        assert seen[-1] == expected
    (teacher / "eval.csv").write_text("step,success_rate\n2000,1.0\n")
    run_recipe(recipe, ["palette", "--out", str(tmp_path / "root"), "--no-progress", "--palette-set", "max_step=0"])
    assert seen[-1] == 0  # an explicit max_step wins: 0 is every episode
    recipe.palette_until_teacher_success = False
    run_recipe(recipe, ["palette", "--out", str(tmp_path / "root"), "--no-progress"])
    assert seen[-1] == 0


def test_training_batch_marks_next_goal_inside_mask(tmp_path):
    data = load_trajectories(line_dataset(tmp_path / "d"))
    palette = Palette(U, tiny_config(resolution=32))
    palette.config.marker_weight = 5.0
    x0, masks, weight = training_batch(palette, data[:4], torch.Generator().manual_seed(0))
    assert x0.shape == (4, 3, *palette.geometry.shape) and masks.shape == (4, 1, *palette.geometry.shape)
    marker = x0.amax(1, keepdim=True) < -0.5
    assert marker.any() and not (marker & ~masks).any()  # the whole marker is to be inpainted
    assert (weight[marker] == 5.0).all() and weight.min() == 1.0
    # the mask is the shared mask function of the marker-free heatmap plus the marker's square
    heat = draw_heatmap(data["positions"][:4], palette.geometry)
    assert (non_white(heat)[:, None] <= masks).all()


# ------------------------------------------------------------------------ training
def test_tiny_model_overfits_and_inpaints_the_marker(tmp_path):
    data = line_dataset(tmp_path / "d", n=4)
    cfg = tiny_config(resolution=16, steps=1500, batch_size=4, lr=2e-3, warmup_steps=10, ema_decay=0.95,
                      holdout_fraction=0.0, **{"mask": "path", "mask.random_fraction": 0.0, "sampling.steps": 10,
                                               "unet.base_channels": 16})
    path = train_palette(cfg, data, tmp_path / "run", progress=False)
    palette = load_palette(path, U)
    episodes = load_trajectories(data)
    heat = draw_heatmap(episodes["positions"], palette.geometry)
    out = palette.propose(heat, k=4, generator=torch.Generator().manual_seed(0))
    err = (out["goals"] - episodes["next_goal"][:, None]).norm(dim=-1)
    assert out["valid"].all(), out["status"]
    assert (err <= palette.geometry.pixel_size).all(), err  # within one pixel
    log = (tmp_path / "run" / "train_log.csv").read_text().splitlines()
    assert log[0] == "step,loss,lr,wall_time_s" and float(log[-1].split(",")[1]) < float(log[1].split(",")[1])


def test_resume_equals_uninterrupted_and_refusals(tmp_path):
    data = line_dataset(tmp_path / "d", n=6)
    cfg = tiny_config(steps=60, batch_size=4, holdout_fraction=0.0)
    full = load_palette(train_palette(cfg, data, tmp_path / "full", progress=False))
    half = tiny_config(steps=60, batch_size=4, holdout_fraction=0.0)
    half.steps = 50  # a run that "crashed" after its checkpoint at step 50 ...
    train_palette(half, data, tmp_path / "half", progress=False)
    (tmp_path / "half" / "config.json").write_text(json.dumps(cfg.to_dict()))
    resumed = load_palette(train_palette(cfg, data, tmp_path / "half", resume=True, progress=False))
    for a, b in zip(full.network.state_dict().values(), resumed.network.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b)
    rows = [r.split(",")[0] for r in (tmp_path / "half" / "train_log.csv").read_text().splitlines()[1:]]
    assert rows == ["50", "60"]
    lines = (tmp_path / "half" / "train_log.csv").read_bytes().splitlines(keepends=True)
    assert all(ln.endswith(b"\r\n") for ln in lines)  # one kind of line end, the header's too, after the resume
    before = (tmp_path / "full" / "palette.pt").read_bytes()
    with pytest.raises(ConfigError, match="--resume .* --overwrite"):
        train_palette(cfg, data, tmp_path / "full", progress=False)
    with pytest.raises(ConfigError, match="different config"):
        train_palette(tiny_config(steps=70), data, tmp_path / "full", resume=True, progress=False)
    assert (tmp_path / "full" / "palette.pt").read_bytes() == before


def test_checkpoint_refusals(tmp_path):
    palette = Palette(U, tiny_config())
    path = palette.save(tmp_path / "palette.pt")
    with pytest.raises(PaletteCheckpointError, match="trained on PointUMaze, not on PointNMaze"):
        load_palette(path, "PointNMaze")
    with pytest.raises(PaletteCheckpointError, match="does not exist"):
        load_palette(tmp_path / "missing.pt")
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:500])
    with pytest.raises(PaletteCheckpointError, match="truncated"):
        load_palette(tmp_path / "cut.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(PaletteCheckpointError, match="not a Palette checkpoint"):
        load_palette(tmp_path / "other.pt")


def test_mask_presets_and_their_overrides():
    cfg = PaletteConfig()
    assert cfg.mask == MaskConfig.preset("reference") and cfg.mask.strokes == (4, 8)
    assert cfg.mask.stroke_cover == (0.15, 0.5) and cfg.mask.dilate == 0 and cfg.mask.random_fraction == 0.0
    path = apply_overrides(PaletteConfig(), ["mask=path"]).mask
    assert (path.dilate, path.random_fraction, path.stroke_prob, path.box_prob) == (2, 0.05, 0.0, 0.0)
    cover = apply_overrides(PaletteConfig(), ["mask.stroke_cover=0.2,0.3"]).mask.stroke_cover
    assert cover == (0.2, 0.3)
    with pytest.raises(ConfigError, match="unknown mask 'paht'"):
        apply_overrides(PaletteConfig(), ["mask=paht"])
    with pytest.raises(ConfigError, match="stroke_cover"):
        apply_overrides(PaletteConfig(), ["mask.stroke_cover=0.6,0.2"]).validate()


def test_training_masks_are_the_inference_masks_plus_the_marker():
    palette = Palette(U, tiny_config(resolution=32))
    episodes = load_trajectories(line_dataset_for_masks())
    heat = palette.heatmaps(episodes["positions"])
    _, train_masks, _ = training_batch(palette, episodes, torch.Generator().manual_seed(3))
    infer = palette.masks(heat, k=1, generator=torch.Generator().manual_seed(3))[:, 0]
    square = palette.masks(torch.ones_like(heat), k=1, generator=torch.Generator().manual_seed(3),
                           goals=episodes["next_goal"])[:, 0]
    blank = palette.masks(torch.ones_like(heat), k=1, generator=torch.Generator().manual_seed(3))[:, 0]
    marker = square & ~blank  # the marker's square alone (same strokes on both)
    assert marker.any() and torch.equal(train_masks, infer | marker)
    # one function: the model's masks are make_masks with the stored settings
    direct = make_masks(heat, palette.geometry, k=1, generator=torch.Generator().manual_seed(3),
                        **palette.config.mask.kwargs())[:, 0]
    assert torch.equal(direct, infer)


def line_dataset_for_masks():
    import tempfile
    from pathlib import Path

    return line_dataset(Path(tempfile.mkdtemp()) / "d", n=6)


def test_checkpoints_keep_the_mask_they_were_trained_with(tmp_path):
    ref = Palette(U, tiny_config(**{"mask.stroke_cover": "0.2,0.4"}))
    assert load_palette(ref.save(tmp_path / "ref.pt")).config.mask == ref.config.mask
    # a checkpoint written before the stroke settings existed (its mask has five keys) was trained
    # with the path mask, and loads with it
    old = Palette(U, tiny_config(mask="path"))
    state = old.state()
    state["config"]["mask"] = {k: state["config"]["mask"][k]
                               for k in ("dilate", "random_fraction", "box_prob", "stroke_prob", "mask_goal")}
    torch.save(state, tmp_path / "old.pt")
    loaded = load_palette(tmp_path / "old.pt")
    assert loaded.config.mask == MaskConfig.preset("path")
    heat = loaded.heatmaps(torch.zeros(1, 5, 2))
    a = loaded.masks(heat, k=4, generator=torch.Generator().manual_seed(0))
    b = make_masks(heat, loaded.geometry, k=4, generator=torch.Generator().manual_seed(0), dilate=2,
                   random_fraction=0.05)  # the path mask's call before the reference mask existed
    assert torch.equal(a, b)


def test_bf16_sampling_runs_and_keeps_known_pixels():
    palette = Palette(U, tiny_config(resolution=32))
    heat = draw_heatmap(torch.tensor([[[0.0, 0.0], [4.0, 0.0], [8.0, 0.0]]]), palette.geometry)
    out = palette.propose(heat, k=3, generator=torch.Generator().manual_seed(0),
                          sampling=SamplerConfig(steps=2, bf16=True))
    assert out["images"].dtype == torch.float32 and out["goals"].shape == (1, 3, 2)
    m = out["masks"][0].expand(3, 3, *palette.geometry.shape)
    assert torch.equal(out["images"][0][~m], heat.expand(3, -1, -1, -1)[~m])
    assert set(out["status"].flatten().tolist()) <= {int(s) for s in MarkerStatus}
    assert torch.equal(out["valid"], out["status"] == MarkerStatus.OK) and torch.isfinite(out["goals"][out["valid"]]).all()


def test_eval_metrics_say_where_the_candidates_and_the_teacher_goals_lie(tmp_path):
    from pidcrl.palette.evaluate import evaluate_palette

    episodes = load_trajectories(line_dataset(tmp_path / "d", n=4))  # runs along the bottom corridor
    palette = Palette(U, tiny_config(resolution=32, mask="path", **{"mask.random_fraction": 0.0}))
    real = palette.propose
    candidates = torch.tensor([[1.0, 0.0], [0.0, 8.0]])  # one on the path, one in the unvisited top cell

    def fixed(heat, *, k, generator, sampling=None):
        out = real(heat, k=k, generator=generator, sampling=sampling)
        out["goals"] = candidates[None].expand(heat.shape[0], k, 2)
        out["valid"] = torch.ones(heat.shape[0], k, dtype=torch.bool)
        return out

    palette.propose = fixed
    metrics, _ = evaluate_palette(palette, episodes, k=2)
    assert metrics["goal_in_mask"] == 1.0  # the next goal is the run's end, on the masked path
    assert metrics["valid_off_path"] == 0.5 and metrics["valid_new_cell"] == 0.5
    far = episodes.clone()
    far["next_goal"] = torch.tensor([0.0, 8.0]).expand(4, 2).clone()
    assert evaluate_palette(palette, far, k=2)[0]["goal_in_mask"] == 0.0
    # how far along the U (0 in the start's cell, 1/6 a cell on to 1 in the goal's): the next goal is
    # the run's end, its frontier; the candidates lie in the start's cell and the goal's
    assert metrics["progress_next_goal"] == metrics["progress_frontier"] > 0
    assert metrics["progress_candidates"] == 0.5 and metrics["progress_best_candidate"] == 1.0
    assert metrics["progress_novelty"] == 1.0  # the candidate off the path is the one the novelty selector takes
    candidates = torch.tensor([[8.0, 0.0], [8.0, 8.0]])  # before and after the U's bend: their mean is on it
    metrics, _ = evaluate_palette(palette, episodes, k=2)
    assert metrics["progress_candidates"] == pytest.approx(0.5) and metrics["progress_best_candidate"] == pytest.approx(4 / 6)
    assert metrics["progress_average"] == pytest.approx(0.5)
    candidates = torch.tensor([[0.0, 0.0], [0.0, 9.0]])  # their mean (0, 4.5) lies in the wall: moved to the goal's corridor
    assert evaluate_palette(palette, episodes, k=2)[0]["progress_average"] == 1.0


def test_shipped_checkpoints_load_with_their_masks_and_propose_goals():
    from pathlib import Path

    from pidcrl.curricula import shipped_checkpoint

    u = load_palette(shipped_checkpoint(MAZES["PointUMaze"]), "PointUMaze")
    assert u.config.mask == MaskConfig.preset("reference") and u.config.max_step == 0  # the whole U recording
    n = load_palette(shipped_checkpoint(MAZES["PointNMaze"]), "PointNMaze")
    assert n.config.mask == MaskConfig.preset("reference") and n.config.max_step == 82_000
    episodes = load_trajectories(Path(__file__).parents[1] / "data" / "teacher" / "PointNMaze-outpace-seed0")[:400:100]
    out = n.propose(n.heatmaps(episodes["positions"]), k=4, generator=torch.Generator().manual_seed(0))
    assert out["goals"].shape == (4, 4, 2) and out["valid"].any(1).all()
    spiral = load_palette(shipped_checkpoint(MAZES["PointSpiralMaze"]), "PointSpiralMaze")
    assert spiral.config.mask == MaskConfig.preset("reference") and spiral.config.max_step == 797_000  # first success
    episodes = load_trajectories(Path(__file__).parents[1] / "data" / "teacher" / "PointSpiralMaze-outpace-seed0")
    assert len(episodes) == 4357
    out = spiral.propose(spiral.heatmaps(episodes[2000:3250:250]["positions"]), k=8, generator=torch.Generator().manual_seed(0))
    assert out["goals"].shape == (5, 8, 2) and out["valid"].any(1).all()


# ------------------------------------------------------------------------ the shipped model
ROOT = Path(__file__).parents[1]
TEACHER = ROOT / "data" / "teacher" / "PointUMaze-outpace-seed0"


@pytest.fixture
def one_thread():
    """Batch-1 sampling of a small UNet: one thread is as fast, and much faster on a busy CPU."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_shipped_checkpoint_inpaints_valid_candidates(one_thread):
    """The model `make demo` uses (reference mask), with its own sampler (DDIM, 4 steps), on 6 of
    its 40 held-out episodes: 73 % valid on all 40 (97 % of them with a valid candidate); measured
    60-73 % on these 6 over generator seeds 0-3, with a valid candidate on 5 or 6 of them. (The
    earlier path-mask model: 92 %; its masks leave the model no room to draw a goal off the path.)"""
    from pidcrl.curricula.pidcrl import shipped_checkpoint
    from pidcrl.palette.evaluate import evaluate_palette, held_out_episodes

    palette = load_palette(shipped_checkpoint(U), U)
    assert (palette.config.sampling.sampler, palette.config.sampling.steps) == ("ddim", 4)
    held = held_out_episodes(palette, TEACHER)
    assert len(held) == 40
    metrics, per_episode = evaluate_palette(palette, held[::7][:6], k=8, seed=0)
    assert metrics["valid_fraction"] >= 0.5, metrics
    assert metrics["episodes_with_valid"] >= 5 / 6 - 1e-6
    assert U.is_free(per_episode["goals"][per_episode["valid"]]).all()


def test_palette_eval_cli_writes_its_metrics_and_grid(tmp_path, one_thread):
    """``pidcrl palette eval``, the source of the README's validity figures."""
    from pidcrl.curricula.pidcrl import shipped_checkpoint
    from pidcrl.palette.evaluate import evaluate_palette, held_out_episodes

    checkpoint = shipped_checkpoint(U)
    torch.set_num_threads(2)  # --threads 1 must take it back to one (the fixture restores the caller's)
    assert main(["palette", "eval", "--checkpoint", str(checkpoint), "--data", str(TEACHER), "--out",
                 str(tmp_path / "eval"), "--episodes", "2", "--k", "2", "--threads", "1"]) == 0
    assert torch.get_num_threads() == 1
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    statuses = {f"status_{s.name.lower()}" for s in MarkerStatus}
    assert set(metrics) == {"episodes", "k", "valid_fraction", "episodes_with_valid", "distance_mean", "distance_min",
                            "diversity", "goal_in_mask", "valid_off_path", "valid_new_cell", "progress_next_goal",
                            "progress_frontier", "progress_candidates", "progress_best_candidate", "progress_average",
                            "progress_novelty", "latency_ms",
                            "sampler", "steps"} | statuses
    assert (metrics["episodes"], metrics["k"], metrics["sampler"], metrics["steps"]) == (2.0, 2.0, "ddim", 4)
    assert sum(metrics[s] for s in statuses) == pytest.approx(1.0)
    # the figures are evaluate_palette's on the first two held-out episodes (wall time aside)
    palette = load_palette(checkpoint)
    expected, _ = evaluate_palette(palette, held_out_episodes(palette, TEACHER)[:2], k=2, seed=0)
    for key, value in expected.items():
        if key != "latency_ms":
            assert metrics[key] == pytest.approx(value, nan_ok=True), key
    assert (tmp_path / "eval" / "grid.png").read_bytes()[:4] == b"\x89PNG"
    assert "| valid_fraction |" in (tmp_path / "eval" / "metrics.md").read_text()


def test_palette_eval_cli_refuses_a_bad_thread_count(tmp_path, capsys):
    assert main(["palette", "eval", "--checkpoint", "x.pt", "--data", str(TEACHER), "--out", str(tmp_path),
                 "--threads", "0"]) == 2
    assert "--threads must be at least 1" in capsys.readouterr().err
