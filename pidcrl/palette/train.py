"""Palette training from a recorded trajectory dataset (paper IV-C).

Each training image pairs episode ``i``'s trajectory heatmap with the curriculum goal of episode
``i + 1`` drawn as the black marker; images and masks are drawn on the fly from the recorded
positions with the tensor functions of :mod:`pidcrl.image` (the same functions the
``TrajectoryHeatmap`` and ``PathMask`` transforms wrap). AdamW with a linear warm-up, gradient
clipping, EMA weights with warm-up (sampling uses them), a progress bar, a CSV log, and
resumable checkpoints written atomically every ``checkpoint_every`` steps.

Output directory::

    config.json       the PaletteConfig
    train_log.csv     step, loss, lr, wall_time_s
    checkpoint.pt     resumable: EMA and raw weights, optimiser, generator, step
    palette.pt        the inference checkpoint (EMA weights only), written at the end
"""

from __future__ import annotations

import copy
import csv
import json
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import Tensor

from pidcrl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pidcrl.csvfiles import append_rows, truncate_rows_after
from pidcrl.dataset import load_trajectories
from pidcrl.hardware import autocast_bf16, resolve_device
from pidcrl.image import draw_goal
from pidcrl.mazes import get_maze
from pidcrl.overrides import ConfigError
from pidcrl.palette.diffusion import palette_loss
from pidcrl.palette.model import Palette, PaletteConfig, use_bf16

__all__ = ["train_palette", "select_episodes", "split_episodes", "training_batch"]

LOG_COLUMNS = ["step", "loss", "lr", "wall_time_s"]  # train_log.csv


def select_episodes(dataset: TensorDict, max_step: int) -> TensorDict:
    """The episodes recorded up to env step ``max_step`` (all of them for 0).

    Raises:
        ConfigError: if no episode is that early.
    """
    if max_step == 0:
        return dataset
    kept = dataset[dataset["step"] <= max_step]
    if kept.shape[0] == 0:
        raise ConfigError(f"max_step={max_step}: the dataset's first episode ends at step "
                          f"{int(dataset['step'].min()) if dataset.shape[0] else 0}; raise max_step or set it to 0 (all)")
    return kept


def split_episodes(num_episodes: int, holdout_fraction: float) -> tuple[Tensor, Tensor]:
    """``(train, held_out)`` episode indices; the held-out ones are spread evenly over the
    recording (so they cover the whole curriculum, early and late)."""
    n_hold = int(round(num_episodes * holdout_fraction))
    if n_hold == 0:
        return torch.arange(num_episodes), torch.zeros(0, dtype=torch.long)
    held = torch.linspace(0, num_episodes - 1, n_hold + 2)[1:-1].round().long().unique()
    keep = torch.ones(num_episodes, dtype=torch.bool)
    keep[held] = False
    return torch.nonzero(keep).flatten(), held


def training_batch(palette: Palette, data: TensorDict, generator: torch.Generator
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """Images (episode's heatmap + next goal's marker) ``[B, 3, H, W]``, their training masks
    ``[B, 1, H, W]`` (the inference masks of the marker-free heatmap, plus the marker's square
    with ``mask.mask_goal``) and the loss weights ``[B, 1, H, W]`` (``marker_weight`` on the
    marker's pixels) for a batch of recorded episodes ``data`` ``[B]``."""
    cfg = palette.config
    heat = palette.heatmaps(data["positions"])
    goals = data["next_goal"]
    x0 = draw_goal(heat, goals, palette.geometry, size=cfg.marker_size)
    masks = palette.masks(heat, k=1, generator=generator, goals=goals if cfg.mask.mask_goal else None)[:, 0]
    weight = 1.0 + (cfg.marker_weight - 1.0) * (heat - x0).abs().amax(1, keepdim=True).clamp(0, 1)
    return x0, masks, weight


def _prepare(out: Path, cfg: PaletteConfig, *, resume: bool, overwrite: bool) -> dict | None:
    cfg_path, ckpt = out / "config.json", out / "checkpoint.pt"
    if resume:
        if not ckpt.exists():
            raise CheckpointError(f"nothing to resume in {out} (no checkpoint.pt); start without --resume")
        # the saved config with today's defaults for keys added since (device, ...)
        saved = json.loads(json.dumps(PaletteConfig.from_dict(json.loads(cfg_path.read_text())).to_dict()))
        now = json.loads(json.dumps(cfg.to_dict()))
        if saved != now:
            diff = [k for k in set(saved) | set(now) if saved.get(k) != now.get(k)]
            raise ConfigError(f"{out} was started with a different config (differs in {sorted(diff)}); resume with "
                              "the same settings, or start afresh with --overwrite")
        return load_checkpoint(ckpt)
    if (cfg_path.exists() or ckpt.exists()) and not overwrite:
        raise ConfigError(f"{out} already holds a Palette run; pass --resume to continue it or --overwrite to replace it")
    if overwrite:
        for name in ("checkpoint.pt", "palette.pt", "train_log.csv", "config.json"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
    return None


def train_palette(
    config: PaletteConfig,
    data: str | Path,
    out: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Trains a Palette model on a recorded dataset; returns the path of ``palette.pt``.

    Args:
        config: the configuration.
        data: a dataset folder written by :class:`~pidcrl.dataset.TrajectoryRecorder`.
        out: the output directory.
        resume: continue from ``out/checkpoint.pt`` (same config required).
        overwrite: replace a run already in ``out``.
        progress: show a progress bar.

    Raises:
        ConfigError: bad config, or ``out`` already holds a run (without ``resume``/``overwrite``).
        DatasetError: missing dataset or wrong schema version.
        CheckpointError: ``resume`` without a readable checkpoint.
    """
    cfg = config.validate()
    out = Path(out)
    dataset = load_trajectories(data)
    meta = dataset["meta"]
    spec = get_maze(meta["maze"])
    dataset = select_episodes(dataset, cfg.max_step)
    train_idx, _ = split_episodes(dataset.shape[0], cfg.holdout_fraction)
    if len(train_idx) == 0:
        raise ConfigError(f"{data} holds {dataset.shape[0]} episodes: nothing left to train on")

    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    palette = Palette(spec, cfg).to(device)  # checks the image geometry before anything is written
    dataset = dataset.to(device)  # moved once: batches, masks and noise are drawn where the network is
    net = palette.network.train()
    ema = copy.deepcopy(net).eval().requires_grad_(False)
    palette.network = ema
    # the parameter lists are taken once: walking the modules for them at every step took about
    # 5 % of a step of a small network (docs/benchmarks.md section 5)
    params, ema_params = list(net.parameters()), list(ema.parameters())
    buffers = list(zip(ema.buffers(), net.buffers(), strict=True))
    # fused AdamW: one kernel over all parameters, where the default on the CPU loops over them in
    # Python (docs/benchmarks.md section 5); a checkpoint written before it resumes with the
    # optimiser it was written with (its parameter group says so)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay,
                            fused=True if device.type in ("cpu", "cuda") else None)
    state = _prepare(out, cfg, resume=resume, overwrite=overwrite)
    gen = torch.Generator().manual_seed(cfg.seed)  # the data order (and everything, on the CPU)
    # on another device, masks and noise come from a generator there (on the CPU: the same one)
    dgen = gen if device.type == "cpu" else torch.Generator(device=device).manual_seed(cfg.seed)
    step, order = 0, torch.zeros(0, dtype=torch.long)
    if state is not None:
        net.load_state_dict(state["train"]["network"])
        ema.load_state_dict(state["network"])
        opt.load_state_dict(state["train"]["optimizer"])
        gen.set_state(state["train"]["generator"])
        if dgen is not gen and "device_generator" in state["train"]:
            dgen.set_state(state["train"]["device_generator"])
        step, order = state["train"]["step"], state["train"]["order"]

    log_path = out / "train_log.csv"
    if state is None or not log_path.exists():
        append_rows(log_path, [LOG_COLUMNS], mode="w")
    else:  # drop rows logged after the checkpoint (a crash between checkpoints)
        truncate_rows_after(log_path, step)

    bf16 = use_bf16(cfg.bf16, device)
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.num_threads)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, initial=step, desc=f"Palette {spec.name}", unit="step")
    t0 = time.perf_counter() - (state["train"]["wall_time_s"] if state else 0.0)
    running = 0.0
    try:
        with log_path.open("a", newline="") as f:
            log = csv.writer(f)
            while step < cfg.steps:
                if len(order) < cfg.batch_size:
                    order = torch.cat([order, train_idx[torch.randperm(len(train_idx), generator=gen)]])
                idx, order = order[: cfg.batch_size], order[cfg.batch_size:]
                x0, masks, weight = training_batch(palette, dataset[idx.to(device)], dgen)
                lr = cfg.lr * min(1.0, (step + 1) / max(1, cfg.warmup_steps))
                for group in opt.param_groups:
                    group["lr"] = lr
                with autocast_bf16(device, bf16):
                    loss = palette_loss(net, palette.schedule, x0, masks, generator=dgen,
                                        weight=None if cfg.marker_weight == 1.0 else weight)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"Palette loss is {loss.item()} at step {step}; the last good checkpoint "
                                             f"is {out / 'checkpoint.pt'} (try a lower lr)")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
                opt.step()
                step += 1
                decay = min(cfg.ema_decay, (1 + step) / (10 + step))
                with torch.no_grad():
                    torch._foreach_lerp_(ema_params, params, 1 - decay)
                    for b_ema, b in buffers:
                        b_ema.copy_(b)
                running = loss.item() if step == 1 else 0.98 * running + 0.02 * loss.item()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{running:.4f}")
                if step % 50 == 0 or step == cfg.steps:
                    log.writerow([step, f"{loss.item():.6f}", f"{lr:.3g}", f"{time.perf_counter() - t0:.2f}"])
                    f.flush()
                if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                    f.flush()
                    ckpt = palette.state()
                    ckpt["train"] = {"network": net.state_dict(), "optimizer": opt.state_dict(),
                                     "generator": gen.get_state(), "step": step, "order": order,
                                     **({} if dgen is gen else {"device_generator": dgen.get_state()}),
                                     "wall_time_s": time.perf_counter() - t0, "data": str(data)}
                    save_checkpoint(out / "checkpoint.pt", ckpt)
    finally:
        torch.set_num_threads(threads)
        if bar is not None:
            bar.close()
    return palette.save(out / "palette.pt")

