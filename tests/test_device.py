"""The ``device`` setting: every device-dependent path through the same code on the CPU, and the
same tests on CUDA where a GPU is present (skipped here otherwise)."""

import pytest
import torch

from pidcrl.agent import make_aim, make_her_replay_buffer, make_sac_agent
from pidcrl.config import ConfigError, TrainConfig, apply_overrides
from pidcrl.envs.torchrl_env import make_env
from pidcrl.evaluation import evaluate
from pidcrl.hardware import resolve_device
from pidcrl.mazes import get_maze
from pidcrl.palette import PaletteConfig
from pidcrl.palette.model import load_palette
from pidcrl.train import train

from test_sweep import TINY, curve

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))]
SPEC = get_maze("PointUMaze")


def test_device_names():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("gpu", "cuda:x", "cpu:0", ""):
        with pytest.raises(ConfigError, match="auto, cpu, cuda or cuda:N"):
            resolve_device(bad)
        with pytest.raises(ConfigError, match="device must be"):
            apply_overrides(TrainConfig(), [f"device={bad}"]).validate()
        with pytest.raises(ConfigError, match="device must be"):
            apply_overrides(PaletteConfig(), [f"device={bad}"]).validate()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without a GPU")
def test_cuda_without_a_gpu_names_the_fix():
    with pytest.raises(ConfigError, match="sees no GPU.*set device=cpu or auto"):
        resolve_device("cuda")
    cfg = apply_overrides(TrainConfig(), ["device=cuda:0", "total_steps=100"])
    cfg.validate()  # a config written for a GPU machine still reads here; running it says why not


@pytest.mark.parametrize("device", DEVICES)
def test_networks_buffers_and_aim_live_on_the_device(device):
    env = make_env(SPEC, num_envs=2, seed=0)
    agent = make_sac_agent(env, SPEC, apply_overrides(TrainConfig(), ["agent.update=plain"]).agent, device=device)
    dev = torch.device(device)
    assert {p.device.type for p in agent.loss.parameters()} == {dev.type}
    assert agent.loss.log_alpha.device.type == dev.type
    aim_loss, _, aim_buffer = make_aim(SPEC, device=device)
    assert {p.device.type for p in aim_loss.parameters()} == {dev.type}
    assert aim_loss.reward_loc.device.type == dev.type
    rb = make_her_replay_buffer(SPEC, capacity=500, device=device)
    data = env.rollout(SPEC.horizon, break_when_any_done=False)  # on the CPU, as the collector gives it
    from pidcrl.batches import STORED_KEYS, training_batches

    rb.extend(data.select(*STORED_KEYS).reshape(-1))
    aim_buffer.extend(data.select(*STORED_KEYS).reshape(-1))
    (batch,) = training_batches(rb, 1, batch_size=16, aim_loss=aim_loss, success_threshold=SPEC.distance_threshold)
    assert batch["next", "reward"].device.type == dev.type
    agent.update(batch)
    # evaluation: the env on the CPU, the policy on the device
    result = evaluate(make_env(SPEC, num_envs=2, continuing_task=False, seed=1), agent.policy, max_steps=20,
                      policy_device=device)
    assert 0.0 <= result["success_rate"] <= 1.0 and result["episode_length"] > 0


@pytest.mark.parametrize("device", DEVICES)
def test_palette_runs_on_the_device_and_its_checkpoint_loads_anywhere(device, tmp_path):
    from pidcrl.curricula.pidcrl import shipped_checkpoint
    from pidcrl.transforms import PaletteInpainting

    palette = load_palette(shipped_checkpoint(SPEC), SPEC, device=device)
    assert palette.device.type == torch.device(device).type
    inpainting = PaletteInpainting(palette, spec=SPEC, k=2, seed=0)
    heat = palette.heatmaps(torch.tensor(SPEC.cell_path(), dtype=torch.float32)[None])  # on the CPU
    out = inpainting._propose(heat)
    assert out["goals"].shape == (1, 2, 2) and out["goals"].device == heat.device  # back on the input's device
    palette.save(tmp_path / "palette.pt")
    assert load_palette(tmp_path / "palette.pt", SPEC).device == torch.device("cpu")


def test_device_cpu_and_the_default_give_the_same_run(tmp_path):
    """On a machine without a GPU, ``auto`` is the CPU: today's run, bit for bit."""
    if torch.cuda.is_available():
        pytest.skip("auto is CUDA here")
    base = ["total_steps=300", *TINY, "curriculum=pidcrl", "pidcrl.k=2"]
    train(apply_overrides(TrainConfig(), base), tmp_path / "auto", progress=False)
    train(apply_overrides(TrainConfig(), [*base, "device=cpu"]), tmp_path / "cpu", progress=False)
    assert curve(tmp_path / "auto") == curve(tmp_path / "cpu")


@pytest.mark.parametrize("device", DEVICES)
def test_a_whole_run_on_the_device(device, tmp_path):
    cfg = apply_overrides(TrainConfig(), ["total_steps=300", *TINY, "curriculum=pidcrl", "pidcrl.k=2",
                                          "pidcrl.selector=aim_q", f"device={device}"])
    train(cfg, tmp_path / "run", progress=False)
    assert len(curve(tmp_path / "run")) > 3
    train(apply_overrides(cfg, ["total_steps=400"]), tmp_path / "run", resume=True, progress=False)
    assert "400," in (tmp_path / "run" / "eval.csv").read_text()


@pytest.mark.parametrize("device", DEVICES)
def test_palette_training_on_the_device(device, tmp_path):
    from test_palette import line_dataset, tiny_config

    from pidcrl.palette.train import train_palette

    data = line_dataset(tmp_path / "d", n=6)
    cfg = tiny_config(steps=20, batch_size=4, holdout_fraction=0.0, device=device)
    model = load_palette(train_palette(cfg, data, tmp_path / device, progress=False))  # written there, read here
    assert model.device == torch.device("cpu") and model.config.device == device
    if device == "cpu":  # the default (auto, on a machine without a GPU) trains the same weights
        if torch.cuda.is_available():
            return
        auto = load_palette(train_palette(tiny_config(steps=20, batch_size=4, holdout_fraction=0.0), data,
                                          tmp_path / "auto", progress=False))
        for a, b in zip(model.network.state_dict().values(), auto.network.state_dict().values(), strict=True):
            assert torch.equal(a, b)
