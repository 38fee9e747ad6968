"""Palette's conditional diffusion: the noise schedule, the masked training loss and the samplers.

Palette semantics (Saharia et al. 2022; paper III-C): only the masked pixels are noised; the
model sees the known pixels clean, the noisy masked pixels and the mask; the loss is the MSE of
the predicted noise over the masked pixels; during sampling the known pixels are pasted back
clean after every step, so they come out unchanged.

Samplers (each draws the ``B`` images of one call as one batch):

* :func:`ddpm_sample` - ancestral DDPM, over all ``T`` steps or a respaced chain of fewer (the
  reference sampled with 250 ancestral steps);
* :func:`ddim_sample` - deterministic DDIM with "trailing" timestep spacing (the first step is
  at ``t = T - 1``). ``clip_x0=True`` clips the predicted clean image to ``[-1, 1]`` *and
  recomputes the noise from the clipped image*; clipping while keeping the raw noise prediction
  (diffusers' ``clip_sample=True``) spoils heatmaps whose white background sits at the clip bound.

A model here is any callable ``model(cond, x_t, mask, t) -> eps`` (:class:`~pidcrl.palette.unet.PaletteUNet`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import torch
from torch import Tensor

from pidcrl.overrides import AT_LEAST_ONE, Range, check_numbers

__all__ = [
    "ScheduleConfig",
    "NoiseSchedule",
    "conditioning",
    "paste_known",
    "palette_loss",
    "ddim_timesteps",
    "ddpm_sample",
    "ddim_sample",
    "SAMPLERS",
    "sample",
]

EpsModel = Callable[[Tensor, Tensor, Tensor, Tensor], Tensor]


@dataclass
class ScheduleConfig:
    """Linear beta schedule: ``num_timesteps`` betas from ``beta_start`` to ``beta_end``."""

    num_timesteps: int = 1000
    beta_start: float = 1e-4
    beta_end: float = 0.02

    def validate(self) -> "ScheduleConfig":
        """Checks the values; raises ``ValueError`` naming the fix."""
        unit = Range(0, 1, open_low=True, open_high=True)
        check_numbers(self, "schedule.", num_timesteps=AT_LEAST_ONE, beta_start=unit, beta_end=unit)
        if not self.beta_start <= self.beta_end:
            raise ValueError(f"schedule.beta_start={self.beta_start} must not exceed schedule.beta_end={self.beta_end}")
        return self

    def to_dict(self) -> dict:
        return asdict(self)


class NoiseSchedule:
    """The forward process ``q(x_t | x_0) = N(sqrt(abar_t) x_0, (1 - abar_t) I)`` of a linear schedule.

    Attributes:
        betas, alphas_cumprod: float64 ``[T]`` tensors (``alphas_cumprod[t] = abar_t``).
    """

    def __init__(self, config: ScheduleConfig | None = None):
        self.config = config = (config or ScheduleConfig()).validate()
        self.num_timesteps = config.num_timesteps
        self.betas = torch.linspace(config.beta_start, config.beta_end, config.num_timesteps, dtype=torch.float64)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, 0)

    def abar(self, t: Tensor, like: Tensor) -> Tensor:
        """``abar_t`` for integer ``t`` ``[B]`` (``t = -1`` gives 1), shaped ``[B, 1, 1, 1]`` like ``like``."""
        t = torch.as_tensor(t, device=self.alphas_cumprod.device).long()
        a = torch.where(t >= 0, self.alphas_cumprod[t.clamp_min(0)], torch.ones((), dtype=torch.float64))
        return a.to(device=like.device, dtype=like.dtype).reshape(-1, *([1] * (like.ndim - 1)))

    def q_sample(self, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
        """``x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) noise``."""
        a = self.abar(t, x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def predict_x0(self, x_t: Tensor, t: Tensor, eps: Tensor) -> Tensor:
        a = self.abar(t, x_t)
        return (x_t - (1 - a).sqrt() * eps) / a.sqrt()

    def predict_eps(self, x_t: Tensor, t: Tensor, x0: Tensor) -> Tensor:
        a = self.abar(t, x_t)
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt()


def conditioning(x0: Tensor, mask: Tensor) -> Tensor:
    """The model's conditioning image: known pixels of ``x0``, masked pixels set to 0."""
    return x0 * (~mask).to(x0.dtype)


def paste_known(x: Tensor, known: Tensor, mask: Tensor) -> Tensor:
    """``x`` inside the mask, the clean ``known`` image outside it."""
    return torch.where(mask, x, known)


def palette_loss(
    model: EpsModel,
    schedule: NoiseSchedule,
    x0: Tensor,
    mask: Tensor,
    *,
    generator: torch.Generator | None = None,
    weight: Tensor | None = None,
) -> Tensor:
    """Masked noise-prediction loss of one batch (random ``t`` and noise per image).

    Args:
        model: the noise predictor.
        schedule: the forward process.
        x0: clean images ``[B, C, H, W]`` in ``[-1, 1]``.
        mask: bool ``[B, 1, H, W]``, ``True`` where the model inpaints.
        generator: source of ``t`` and the noise.
        weight: optional per-pixel weights ``[B, 1, H, W]`` (``None``: 1); the loss is then the
            weighted mean over the masked pixels.

    Returns:
        The scalar MSE of the predicted noise over the masked pixels.
    """
    B = x0.shape[0]
    t = torch.randint(0, schedule.num_timesteps, (B,), generator=generator, device=x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x_t = paste_known(schedule.q_sample(x0, t, noise), x0, mask)
    eps = model(conditioning(x0, mask), x_t, mask, t.to(x0.dtype)).float()
    m = mask.to(eps.dtype) if weight is None else mask.to(eps.dtype) * weight.to(eps.dtype)
    m = m.expand_as(x0)
    return ((eps - noise) ** 2 * m).sum() / m.sum().clamp_min(1e-12)


def _begin(known: Tensor, mask: Tensor, generator: torch.Generator | None) -> tuple[Tensor, Tensor, Tensor]:
    """Checks the shapes and starts a sampler: ``(mask as bool, the model's conditioning image,
    x_T = noise inside the mask and the known pixels outside it)``."""
    if known.ndim != 4 or mask.ndim != 4 or mask.shape[1] != 1 or mask.shape[0] != known.shape[0] \
            or mask.shape[-2:] != known.shape[-2:]:
        raise ValueError(f"need cond [B, C, H, W] and mask [B, 1, H, W], got {tuple(known.shape)} and {tuple(mask.shape)}")
    mask = mask.to(torch.bool)
    noise = torch.randn(known.shape, generator=generator, device=known.device, dtype=known.dtype)
    return mask, conditioning(known, mask), paste_known(noise, known, mask)


@torch.no_grad()
def ddpm_sample(
    model: EpsModel,
    schedule: NoiseSchedule,
    known: Tensor,
    mask: Tensor,
    *,
    steps: int | None = None,
    generator: torch.Generator | None = None,
    clip_x0: bool = True,
) -> Tensor:
    """Ancestral DDPM (posterior ``q(x_{t'} | x_t, x0_hat)``), over all ``T`` steps or respaced.

    With ``steps < T`` the chain visits the trailing-spaced timesteps of :func:`ddim_timesteps`
    and each step's posterior uses the effective beta ``1 - abar_t / abar_t'`` of the jump from
    ``t`` to the next visited ``t'`` ("respacing", Nichol & Dhariwal 2021, section 4): the same
    marginals ``q(x_t | x_0)`` as the full chain with ``steps`` model calls.

    Args:
        model: the noise predictor.
        schedule: the forward process.
        known: ``[B, C, H, W]`` image whose unmasked pixels are kept (masked ones are ignored).
        mask: bool ``[B, 1, H, W]``.
        steps: model calls; ``None`` (or ``T``): every timestep.
        generator: source of the initial noise and of every step's noise.
        clip_x0: clip the predicted clean image to ``[-1, 1]`` before the posterior.

    Returns:
        ``[B, C, H, W]``: the inpainted images (unmasked pixels equal to ``known``).
    """
    T = schedule.num_timesteps
    ts = ddim_timesteps(T, steps or T)  # with every step, trailing spacing is T - 1, ..., 0
    mask, cond, x = _begin(known, mask, generator)
    betas = schedule.betas
    ac = schedule.alphas_cumprod
    for i, t in enumerate(ts):
        t_prev = ts[i + 1] if i + 1 < len(ts) else -1
        tt = torch.full((x.shape[0],), t, device=x.device)
        eps = model(cond, x, mask, tt.to(x.dtype)).to(x.dtype)
        x0 = schedule.predict_x0(x, tt, eps)
        if clip_x0:
            x0 = x0.clamp(-1, 1)
        a_t, a_prev = float(ac[t]), float(ac[t_prev]) if t_prev >= 0 else 1.0
        b = float(betas[t]) if t_prev == t - 1 else 1.0 - a_t / a_prev  # the full chain's own beta
        c0 = a_prev**0.5 * b / (1 - a_t)
        ct = (1 - b) ** 0.5 * (1 - a_prev) / (1 - a_t)
        x = c0 * x0 + ct * x
        if t_prev >= 0:
            var = b * (1 - a_prev) / (1 - a_t)
            x = x + var**0.5 * torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        x = paste_known(x, known, mask)
    return x


def ddim_timesteps(num_timesteps: int, steps: int) -> list[int]:
    """"Trailing" spacing: ``steps`` timesteps from ``T - 1`` down, evenly ``T / steps`` apart
    (diffusers' ``timestep_spacing="trailing"``)."""
    if not 1 <= steps <= num_timesteps:
        raise ValueError(f"sampling steps must be in [1, {num_timesteps}], got {steps!r}")
    ratio = num_timesteps / steps
    return [int(round(num_timesteps - i * ratio)) - 1 for i in range(steps)]


@torch.no_grad()
def ddim_sample(
    model: EpsModel,
    schedule: NoiseSchedule,
    known: Tensor,
    mask: Tensor,
    *,
    steps: int = 4,
    generator: torch.Generator | None = None,
    clip_x0: bool = True,
) -> Tensor:
    """Deterministic DDIM (eta = 0) with trailing spacing; the last step lands on ``x_0``.

    Args:
        model: the noise predictor.
        schedule: the forward process.
        known: ``[B, C, H, W]`` image whose unmasked pixels are kept.
        mask: bool ``[B, 1, H, W]``.
        steps: number of model calls.
        generator: source of the initial noise (the only randomness).
        clip_x0: clip the predicted clean image to ``[-1, 1]`` and recompute the noise from it.

    Returns:
        ``[B, C, H, W]``: the inpainted images (unmasked pixels equal to ``known``).
    """
    mask, cond, x = _begin(known, mask, generator)
    ts = ddim_timesteps(schedule.num_timesteps, steps)
    for i, t in enumerate(ts):
        t_prev = ts[i + 1] if i + 1 < len(ts) else -1
        tt = torch.full((x.shape[0],), t, device=x.device)
        eps = model(cond, x, mask, tt.to(x.dtype)).to(x.dtype)
        x0 = schedule.predict_x0(x, tt, eps)
        if clip_x0:
            x0 = x0.clamp(-1, 1)
            eps = schedule.predict_eps(x, tt, x0)
        a_prev = schedule.abar(torch.full_like(tt, t_prev), x)
        x = paste_known(a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps, known, mask)
    return x


SAMPLERS = {"ddpm": ddpm_sample, "ddim": ddim_sample}


def sample(
    model: EpsModel,
    schedule: NoiseSchedule,
    known: Tensor,
    mask: Tensor,
    *,
    sampler: str = "ddim",
    steps: int = 4,
    generator: torch.Generator | None = None,
    clip_x0: bool = True,
) -> Tensor:
    """Dispatches to :func:`ddim_sample` or :func:`ddpm_sample`, each with ``steps`` model calls."""
    if sampler == "ddim":
        return ddim_sample(model, schedule, known, mask, steps=steps, generator=generator, clip_x0=clip_x0)
    if sampler == "ddpm":
        return ddpm_sample(model, schedule, known, mask, steps=steps, generator=generator, clip_x0=clip_x0)
    raise ValueError(f"unknown sampler {sampler!r}; known: {sorted(SAMPLERS)}")
