"""Palette: the mask-conditional inpainting diffusion model that proposes curriculum goals.

Layers (imports point down): :mod:`~pidcrl.palette.unet` (the network),
:mod:`~pidcrl.palette.diffusion` (schedule, loss, samplers), :mod:`~pidcrl.palette.model`
(the trained model with its image language, checkpoints), :mod:`~pidcrl.palette.train` and
:mod:`~pidcrl.palette.evaluate`. The TorchRL transform lives in :mod:`pidcrl.transforms`.
"""

from pidcrl.palette.diffusion import NoiseSchedule, ScheduleConfig, ddim_sample, ddpm_sample, palette_loss, sample
from pidcrl.palette.model import (
    MaskConfig,
    Palette,
    PaletteCheckpointError,
    PaletteConfig,
    SamplerConfig,
    load_palette,
)
from pidcrl.palette.unet import PaletteUNet, UNetConfig

__all__ = ["UNetConfig", "PaletteUNet", "ScheduleConfig", "NoiseSchedule", "palette_loss", "ddpm_sample",
           "ddim_sample", "sample", "MaskConfig", "SamplerConfig", "PaletteConfig", "Palette", "load_palette",
           "PaletteCheckpointError"]
