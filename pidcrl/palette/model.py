"""The trained Palette model as one object: network, schedule, image geometry, masks, sampler.

A :class:`Palette` is what a checkpoint holds and what the curriculum uses: it turns trajectory
heatmaps (no goal marker) into ``k`` inpainted images each and reads ``k`` candidate goals back
from them. Everything that must agree between training and inference (the maze, the geometry,
the heatmap footprint, the marker size, the mask settings) is stored with the weights, so that
a checkpoint cannot be used with a different image language by accident.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from pidcrl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from pidcrl.geometry import PixelGeometry
from pidcrl.hardware import autocast_bf16, bf16_native, check_device, cpu_has_bf16
from pidcrl.image import MARKER_SIZE, draw_heatmap, make_masks, recover_markers
from pidcrl.mazes import MazeSpec, get_maze
from pidcrl.overrides import (AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, SEED, UNIT, ConfigError, Range, check_numbers,
                              config_from_dict)
from pidcrl.palette.diffusion import NoiseSchedule, ScheduleConfig, sample
from pidcrl.palette.unet import PaletteUNet, UNetConfig

__all__ = ["MaskConfig", "MASK_PRESETS", "SamplerConfig", "PaletteConfig", "Palette", "load_palette", "PaletteCheckpointError",
           "CHECKPOINT_FORMAT", "cpu_has_bf16", "use_bf16", "check_sampler"]

CHECKPOINT_FORMAT = "pidcrl-palette"
CHECKPOINT_VERSION = 1


class PaletteCheckpointError(CheckpointError):
    """A Palette checkpoint that is missing, unreadable, of another format, or made for another
    maze or image geometry; the message names the fix."""


@dataclass
class MaskConfig:
    """Inpainting masks (:func:`pidcrl.image.make_masks`), the same at training and inference.

    The defaults are the reference implementation's masks (``shared/reference.md`` section 3):
    the UNION of the path (every non-white pixel), 4-8 long brush strokes redrawn until they
    cover 15-50 % of the image, and a small box in 13 % of the masks. The sampler keeps every
    unmasked pixel, so a goal can appear only inside the mask: the strokes are what lets the
    model draw a goal beyond the explored region. Named settings (:data:`MASK_PRESETS`, chosen
    with ``--palette-set mask=<name>``): ``reference`` (the default) and ``path`` (the path
    dilated by 2 pixels plus 5 % isolated pixels, this project's mask before the reference's was
    read; checkpoints saved without the stroke settings load with it).

    Attributes:
        dilate: path dilation in pixels (room around the path where a goal can be drawn).
        random_fraction: probability that any other pixel is masked.
        box_prob: probability that a mask also gets a random box.
        box_size: ``(min, max)`` side of the box as a fraction of each image side.
        stroke_prob: probability that a mask also gets brush strokes.
        strokes: ``(min, max)`` strokes per mask.
        stroke_segments: ``(min, max)`` straight segments per stroke.
        stroke_length: ``(min, max)`` segment length, as a fraction of the larger image side
            (the reference's 100-150 pixels at 64: segments cross the image and are clipped).
        stroke_width: ``(min, max)`` stroke width, as a fraction of the larger image side
            (the reference's 2-4 pixels at 64).
        stroke_cover: ``(min, max)`` share of the image one mask's strokes must cover (redrawn
            otherwise).
        mask_goal: at training, also mask the target marker's square (the paper's training mask:
            the path of the marked image, marker included). Without it the training mask comes
            from the marker-free heatmap exactly as at inference, but then only the markers that
            lie inside the dilated path (28 % of a PointUMaze OUTPACE recording at dilate 3) are
            ever drawn by the model, and it learns to leave a marker out: measured on held-out
            episodes, 47 % of 1000-step DDPM samples and 69 % of 4-step DDIM samples had none,
            against 38 % (4-step DDIM) with ``mask_goal`` (docs/benchmarks.md).
    """

    dilate: int = 0
    random_fraction: float = 0.0
    box_prob: float = 0.13
    box_size: tuple[float, float] = (0.1, 0.1)
    stroke_prob: float = 1.0
    strokes: tuple[int, int] = (4, 8)
    stroke_segments: tuple[int, int] = (1, 5)
    stroke_length: tuple[float, float] = (1.5625, 2.34375)
    stroke_width: tuple[float, float] = (0.03125, 0.0625)
    stroke_cover: tuple[float, float] = (0.15, 0.5)
    mask_goal: bool = True

    @classmethod
    def preset(cls, name: str) -> "MaskConfig":
        """The named mask setting ``name`` (:data:`MASK_PRESETS`)."""
        if name not in MASK_PRESETS:
            raise ConfigError(f"unknown mask {name!r}; known: {', '.join(MASK_PRESETS)}")
        return cls(**MASK_PRESETS[name])

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of :func:`pidcrl.image.make_masks` (all but ``mask_goal``)."""
        d = dataclasses.asdict(self)
        d.pop("mask_goal")
        return d

    def validate(self) -> "MaskConfig":
        """Checks the values; raises :class:`~pidcrl.overrides.ConfigError` naming the fix."""
        check_numbers(self, "mask.", dilate=NON_NEGATIVE, random_fraction=UNIT, box_prob=UNIT, box_size=UNIT,
                      stroke_prob=UNIT, strokes=NON_NEGATIVE, stroke_segments=AT_LEAST_ONE, stroke_length=NON_NEGATIVE,
                      stroke_width=POSITIVE, stroke_cover=UNIT)
        try:
            make_masks(torch.ones(3, 8, 8), PixelGeometry(height=8, width=8, pixel_size=0.125, x_min=0.0, y_max=1.0),
                       generator=torch.Generator(), **self.kwargs())
        except ValueError as err:
            raise ConfigError(f"mask: {err}") from None
        return self


#: Named mask settings: ``reference`` (the reference implementation's union of path, strokes and
#: box; the default) and ``path`` (path dilated by 2 pixels and 5 % isolated pixels).
MASK_PRESETS: dict[str, dict[str, Any]] = {
    "reference": {},
    "path": dict(dilate=2, random_fraction=0.05, box_prob=0.0, stroke_prob=0.0),
}


@dataclass
class SamplerConfig:
    """How candidates are sampled.

    Attributes:
        sampler: ``"ddim"`` (deterministic) or ``"ddpm"`` (ancestral, stochastic).
        steps: model calls of either sampler; DDPM with ``steps`` below the schedule's
            ``num_timesteps`` runs a respaced chain (:func:`~pidcrl.palette.diffusion.ddpm_sample`).
        clip_x0: clip the predicted clean image to ``[-1, 1]`` (DDIM recomputes the noise from it).
        bf16: run the network under bf16 autocast where the CPU supports bf16 natively
            (:func:`cpu_has_bf16`; elsewhere fp32).
    """

    sampler: str = "ddim"
    steps: int = 4
    clip_x0: bool = True
    bf16: bool = True

    def with_overrides(self, *, sampler: str | None = None, steps: int | None = None) -> "SamplerConfig":
        """A copy with ``sampler`` and ``steps`` replaced where given (empty / 0 / ``None``: kept)."""
        return dataclasses.replace(self, sampler=sampler or self.sampler, steps=steps or self.steps)


@dataclass
class PaletteConfig:
    """Palette training and its image language.

    Attributes:
        resolution: pixels of the image's larger side (a multiple of the UNet's downsampling).
        footprint: heatmap disc diameter in world units.
        marker_size: goal marker side in world units.
        unet: the network.
        schedule: the noise schedule.
        mask: the masks.
        sampling: sampling defaults stored with the model.
        steps: optimiser steps.
        batch_size: images per step.
        lr: AdamW learning rate (after a linear warm-up).
        warmup_steps: learning-rate warm-up.
        weight_decay: AdamW weight decay.
        grad_clip: gradient-norm clip (0: none).
        marker_weight: loss weight of the pixels the goal marker covers (the rest of the mask
            weighs 1). The marker is a few percent of the masked pixels but the only thing the
            curriculum reads back; weighting it keeps the minimiser (the per-pixel conditional
            mean of the noise) and gives its pixels more of the gradient. Measured on PointUMaze
            (valid 4-step candidates): weight 1: 45 %, 3: 89 %, 5: 92 %, 10: 87 % (more
            weight, fewer missing markers but more second ones).
        ema_decay: decay of the EMA weights used for sampling, with warm-up
            ``min(ema_decay, (1 + n) / (10 + n))``.
        holdout_fraction: fraction of the recorded episodes kept out of training (evaluation),
            spread evenly over the recording (:func:`pidcrl.palette.train.split_episodes`).
        max_step: train (and evaluate) on the episodes recorded up to this env step only (0: all).
            A teacher that keeps running after it has converged records mostly episodes that end
            on the final goal, whose next goal is that same goal: on PointNMaze (teacher at
            success 1.0 from 70k of 200k steps) the model learned to put the marker where the
            trajectory ends, and PIDCRL's goals never moved past the agent's reach
            (``docs/results.md``). The recipes' ``palette_until_teacher_success`` sets it to
            the teacher's first evaluation at success 1.0.
        checkpoint_every: steps between resumable checkpoints.
        seed: seed of the data order, masks, noise and initial weights.
        num_threads: torch threads.
        bf16: train under bf16 autocast (fp32 master weights) where the device supports bf16
            natively (:func:`pidcrl.hardware.bf16_native`).
        device: where training runs: ``auto`` (CUDA when torch sees a GPU, else the CPU),
            ``cpu``, ``cuda`` or ``cuda:N``. The model it writes loads on any device.
    """

    resolution: int = 32
    footprint: float = 1.0
    marker_size: float = MARKER_SIZE
    unet: UNetConfig = field(default_factory=UNetConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    mask: MaskConfig = field(default_factory=MaskConfig)
    sampling: SamplerConfig = field(default_factory=SamplerConfig)
    steps: int = 3000
    batch_size: int = 32
    lr: float = 3e-4
    warmup_steps: int = 100
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    marker_weight: float = 5.0
    ema_decay: float = 0.999
    holdout_fraction: float = 0.1
    max_step: int = 0
    checkpoint_every: int = 500
    seed: int = 0
    num_threads: int = 2
    bf16: bool = True
    device: str = "auto"

    def validate(self) -> "PaletteConfig":
        """Checks the values a user can get wrong; raises :class:`~pidcrl.overrides.ConfigError`."""
        try:
            self.unet.validate()
            self.schedule.validate()
        except ValueError as err:
            raise ConfigError(str(err)) from None
        below_one = Range(0, 1, open_high=True)
        check_numbers(self, resolution=AT_LEAST_ONE, footprint=POSITIVE, marker_size=POSITIVE, steps=AT_LEAST_ONE,
                      batch_size=AT_LEAST_ONE, lr=POSITIVE, warmup_steps=NON_NEGATIVE, weight_decay=NON_NEGATIVE,
                      grad_clip=NON_NEGATIVE, marker_weight=POSITIVE, ema_decay=below_one, holdout_fraction=below_one,
                      max_step=NON_NEGATIVE, checkpoint_every=AT_LEAST_ONE, seed=SEED, num_threads=AT_LEAST_ONE)
        d = self.unet.downsampling
        if self.resolution % max(d, 8):
            raise ConfigError(f"resolution={self.resolution} must be a positive multiple of {max(d, 8)} "
                              f"(the UNet halves the image {len(self.unet.channel_mult) - 1} times and the "
                              f"geometry rounds sides to multiples of 8); try {max(8, 8 * round(self.resolution / 8))}")
        check_sampler(self.sampling, self.schedule.num_timesteps)
        self.mask.validate()
        check_device(self.device)
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PaletteConfig":
        return config_from_dict(cls, data)


def use_bf16(requested: bool, device="cpu") -> bool:
    """bf16 autocast when requested and ``device`` computes bf16 natively (:func:`bf16_native`)."""
    return bool(requested) and bf16_native(device)


def check_sampler(s: SamplerConfig, num_timesteps: int, *, prefix: str = "sampling.") -> None:
    """Checks sampler settings against a model's schedule; raises ``ConfigError`` naming the key
    (``prefix`` + ``steps`` / ``sampler``) and the fix."""
    check_numbers(s, prefix, steps=Range(1, num_timesteps))
    if s.sampler not in ("ddim", "ddpm"):
        raise ConfigError(f"{prefix}sampler must be 'ddim' or 'ddpm', got {s.sampler!r}")


def maze_signature(spec: MazeSpec) -> dict[str, Any]:
    """What must match between a checkpoint's maze and an env's: the layout and the goal space."""
    return {"name": spec.name, "maze_map": [list(r) for r in spec.maze_map], "cell_size": spec.cell_size,
            "offset": list(spec.offset), "goal_low": list(spec.goal_low), "goal_high": list(spec.goal_high)}


class Palette:
    """A Palette inpainting model for one maze and image geometry.

    Args:
        spec: the maze.
        config: the configuration it was (or is being) trained with.
        network: the noise predictor (the EMA weights for sampling); built from ``config`` if ``None``.
    """

    def __init__(self, spec: MazeSpec, config: PaletteConfig, network: PaletteUNet | None = None):
        self.spec = spec
        self.config = config.validate()
        self.geometry = PixelGeometry.from_maze(spec, resolution=config.resolution)
        d = config.unet.downsampling
        if self.geometry.height % d or self.geometry.width % d:
            raise ConfigError(f"the {spec.name} image is {self.geometry.height}x{self.geometry.width} at resolution "
                              f"{config.resolution}: both sides must be multiples of {d} for unet.channel_mult="
                              f"{config.unet.channel_mult}; use fewer levels or another resolution")
        self.network = (network or PaletteUNet(config.unet)).eval()
        self.schedule = NoiseSchedule(config.schedule)

    @property
    def device(self) -> torch.device:
        """Where the network (and so the sampling) lives."""
        return next(self.network.parameters()).device

    def to(self, device) -> "Palette":
        """Moves the network to ``device`` (``"cpu"``, ``"cuda"``, ...); returns ``self``."""
        self.network.to(device)
        return self

    @property
    def min_marker_pixels(self) -> int:
        """Dark blobs smaller than a quarter of the drawn marker's area are sampling noise, not markers."""
        return max(1, int(0.25 * (self.config.marker_size / self.geometry.pixel_size) ** 2))

    # --------------------------------------------------------------- images
    def heatmaps(self, positions: Tensor) -> Tensor:
        """Marker-free heatmaps ``[..., 3, H, W]`` of trajectories ``[..., T, 2]`` in this model's
        geometry and footprint (what it was trained on and inpaints)."""
        return draw_heatmap(positions, self.geometry, footprint=self.config.footprint)

    def masks(self, heatmaps: Tensor, *, k: int, generator: torch.Generator, goals: Tensor | None = None) -> Tensor:
        """``k`` masks per heatmap ``[B, 3, H, W]`` -> bool ``[B, k, 1, H, W]`` (the config's settings)."""
        return make_masks(heatmaps, self.geometry, generator=generator, k=k, goals=goals,
                          goal_size=self.config.marker_size, **self.config.mask.kwargs())

    @torch.no_grad()
    def inpaint(
        self,
        heatmaps: Tensor,
        masks: Tensor,
        *,
        generator: torch.Generator | None = None,
        sampling: SamplerConfig | None = None,
    ) -> Tensor:
        """Inpaints ``heatmaps`` ``[B, 3, H, W]`` under ``masks`` ``[B, k, 1, H, W]`` (all ``B * k``
        images in one batch) -> ``[B, k, 3, H, W]``."""
        s = sampling or self.config.sampling
        check_sampler(s, self.schedule.num_timesteps)
        B, k = masks.shape[:2]
        H, W = self.geometry.shape
        if tuple(heatmaps.shape[-2:]) != (H, W):
            raise ValueError(f"heatmaps are {tuple(heatmaps.shape[-2:])}, this Palette model works on {H}x{W} images "
                             f"of {self.spec.name}; draw them with Palette.geometry")
        known = heatmaps[:, None].expand(B, k, 3, H, W).reshape(B * k, 3, H, W).float()
        m = masks.reshape(B * k, 1, H, W)
        with autocast_bf16(self.device, use_bf16(s.bf16, self.device)):
            out = sample(self.network, self.schedule, known, m, sampler=s.sampler, steps=s.steps,
                         generator=generator, clip_x0=s.clip_x0)
        return out.float().reshape(B, k, 3, H, W)

    def propose(
        self,
        heatmaps: Tensor,
        *,
        k: int,
        generator: torch.Generator,
        sampling: SamplerConfig | None = None,
    ) -> dict[str, Tensor]:
        """Heatmaps ``[B, 3, H, W]`` -> ``k`` candidate goals each.

        Returns:
            A dict with ``masks`` ``[B, k, 1, H, W]``, ``images`` ``[B, k, 3, H, W]``, ``goals``
            ``[B, k, 2]``, ``valid`` ``[B, k]`` and ``status`` ``[B, k]``
            (:class:`~pidcrl.image.MarkerStatus`).
        """
        heatmaps = heatmaps.to(self.device)  # the one transfer of a call, where the model is not on the CPU
        masks = self.masks(heatmaps, k=k, generator=generator)
        images = self.inpaint(heatmaps, masks, generator=generator, sampling=sampling)
        goals, valid, status = recover_markers(images, self.geometry, self.spec, marker_size=self.config.marker_size,
                                               min_blob_pixels=self.min_marker_pixels)
        return {"masks": masks, "images": images, "goals": goals, "valid": valid, "status": status}

    # ----------------------------------------------------------- checkpoint
    def state(self) -> dict[str, Any]:
        """The inference checkpoint: format tag, maze, geometry, config and the (EMA) weights."""
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "maze": maze_signature(self.spec),
            "geometry": dataclasses.asdict(self.geometry),
            "config": self.config.to_dict(),
            "network": self.network.state_dict(),
        }

    def save(self, path: str | Path) -> Path:
        """Writes the inference checkpoint atomically; returns ``path``."""
        save_checkpoint(path, self.state())
        return Path(path)

    def check_compatible(self, spec: MazeSpec, geometry: PixelGeometry | None = None) -> None:
        """Raises :class:`PaletteCheckpointError` when this model was made for another maze or geometry."""
        if maze_signature(spec) != maze_signature(self.spec):
            raise PaletteCheckpointError(
                f"this Palette model was trained on {self.spec.name}, not on {spec.name} (or on a different layout "
                f"or goal space): train one on {spec.name}'s recording (`pidcrl palette train --data ...`)")
        if geometry is not None and geometry != self.geometry:
            raise PaletteCheckpointError(
                f"image geometry {geometry} differs from the model's {self.geometry}: draw heatmaps with "
                "Palette.geometry (the checkpoint's resolution)")


def upgrade_config(config: dict[str, Any]) -> dict[str, Any]:
    """A saved :class:`PaletteConfig` dict in today's layout: a checkpoint written before the
    brush-stroke settings existed (its mask has no ``stroke_cover``) was trained with the
    ``path`` mask, and keeps it."""
    mask = config.get("mask")
    if isinstance(mask, dict) and "stroke_cover" not in mask:
        config = dict(config, mask={**dataclasses.asdict(MaskConfig.preset("path")), **mask})
    return config


def load_palette(path: str | Path, spec: MazeSpec | str | None = None, *, device="cpu") -> Palette:
    """Loads a Palette checkpoint (an inference ``palette.pt`` or a resumable training checkpoint),
    whichever device it was written on.

    Args:
        path: the checkpoint file.
        spec: if given, the maze the model must match (refused otherwise).
        device: where the model goes (``"cpu"``, ``"cuda"``, a ``torch.device``).

    Raises:
        PaletteCheckpointError: missing, truncated, foreign or mismatched checkpoint.
    """
    try:
        state = load_checkpoint(path)
    except CheckpointError as err:
        raise PaletteCheckpointError(str(err)) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise PaletteCheckpointError(f"{path} is not a Palette checkpoint; pass the palette.pt written by "
                                     "`pidcrl palette train`")
    if state.get("version") != CHECKPOINT_VERSION:
        raise PaletteCheckpointError(f"{path} is Palette checkpoint version {state.get('version')}, this pidcrl "
                                     f"reads version {CHECKPOINT_VERSION}; retrain it with this version")
    state = dict(state, config=upgrade_config(state.get("config", {})))
    sig = state["maze"]
    try:
        own = get_maze(sig["name"])
    except ValueError:
        own = None
    if own is None or maze_signature(own) != sig:
        raise PaletteCheckpointError(f"{path} was trained on a maze {sig['name']!r} whose layout is not the "
                                     "registered one; register that maze or retrain")
    try:
        config = PaletteConfig.from_dict(state["config"])
        palette = Palette(own, config)
        palette.network.load_state_dict(state["network"])
    except (ConfigError, RuntimeError, KeyError, TypeError) as err:
        raise PaletteCheckpointError(f"{path} does not match this pidcrl's Palette network ({err}); retrain it") from None
    if dataclasses.asdict(palette.geometry) != state["geometry"]:
        raise PaletteCheckpointError(f"{path}: its image geometry {state['geometry']} is not what this pidcrl draws "
                                     f"for {own.name} ({palette.geometry}); retrain it")
    if spec is not None:
        palette.check_compatible(get_maze(spec))
    return palette.to(device)
