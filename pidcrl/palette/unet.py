"""A compact guided-diffusion-style UNet for Palette inpainting, in plain PyTorch.

Input: the conditioning image (known pixels, masked ones set to 0), the noisy image and the mask,
concatenated on channels (3 + 3 + 1 = 7); output: the predicted noise (3 channels). Residual
blocks with GroupNorm and a noise-level embedding added after the first convolution; self-attention
only at the lowest resolution and in the middle block (paper IV-C; shared reference section 4).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pidcrl.overrides import AT_LEAST_ONE, Range, check_numbers

__all__ = ["UNetConfig", "PaletteUNet", "timestep_embedding"]


@dataclass
class UNetConfig:
    """Architecture of :class:`PaletteUNet`.

    Attributes:
        base_channels: channels of the first level.
        channel_mult: channel multiplier per level; the image is halved between levels, so the
            image sides must be multiples of ``2 ** (len(channel_mult) - 1)``.
        num_res_blocks: residual blocks per level on the way down (one more on the way up).
        attention_heads: heads of the self-attention at the lowest level and in the middle.
        dropout: dropout inside the residual blocks.
        groups: GroupNorm groups (must divide every level's channels).
        image_channels: channels of the images (RGB).
    """

    base_channels: int = 16
    channel_mult: tuple[int, ...] = (1, 2, 2)
    num_res_blocks: int = 1
    attention_heads: int = 4
    dropout: float = 0.0
    groups: int = 8
    image_channels: int = 3

    def validate(self) -> "UNetConfig":
        """Checks the values; raises ``ValueError`` naming the fix."""
        self.channel_mult = tuple(self.channel_mult)
        check_numbers(self, "unet.", base_channels=AT_LEAST_ONE, channel_mult=AT_LEAST_ONE, num_res_blocks=AT_LEAST_ONE,
                      attention_heads=AT_LEAST_ONE, dropout=Range(0, 1, open_high=True), groups=AT_LEAST_ONE,
                      image_channels=AT_LEAST_ONE)
        if not self.channel_mult:
            raise ValueError("unet.channel_mult needs at least one level, e.g. unet.channel_mult=1,2,2")
        for m in self.channel_mult:
            if (self.base_channels * m) % self.groups:
                raise ValueError(f"UNetConfig: groups={self.groups} must divide every level's channels "
                                 f"({self.base_channels} x {self.channel_mult})")
        if (self.base_channels * self.channel_mult[-1]) % self.attention_heads:
            raise ValueError(f"UNetConfig.attention_heads={self.attention_heads} must divide the lowest level's "
                             f"{self.base_channels * self.channel_mult[-1]} channels")
        return self

    @property
    def downsampling(self) -> int:
        """Factor by which the lowest level is smaller than the input (sides must divide by it)."""
        return 2 ** (len(self.channel_mult) - 1)

    def to_dict(self) -> dict:
        return asdict(self)


def timestep_embedding(t: Tensor, dim: int, *, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal embedding ``[B, dim]`` of (possibly fractional) timesteps ``t`` ``[B]``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return F.pad(emb, (0, dim % 2))


def _zero(module: nn.Module) -> nn.Module:
    for p in module.parameters():
        nn.init.zeros_(p)
    return module


class ResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, emb_dim: int, *, groups: int, dropout: float):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups, c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.emb = nn.Linear(emb_dim, c_out)
        self.norm2 = nn.GroupNorm(groups, c_out)
        self.drop = nn.Dropout(dropout)
        self.conv2 = _zero(nn.Conv2d(c_out, c_out, 3, padding=1))
        self.skip = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, emb: Tensor) -> Tensor:
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.emb(emb)[:, :, None, None]
        h = self.conv2(self.drop(F.silu(self.norm2(h))))
        return self.skip(x) + h


class Attention(nn.Module):
    def __init__(self, channels: int, *, heads: int, groups: int):
        super().__init__()
        if channels % heads:
            raise ValueError(f"attention_heads={heads} must divide the lowest level's {channels} channels")
        self.heads = heads
        self.norm = nn.GroupNorm(groups, channels)
        self.qkv = nn.Conv2d(channels, 3 * channels, 1)
        self.proj = _zero(nn.Conv2d(channels, channels, 1))

    def forward(self, x: Tensor) -> Tensor:
        B, C, H, W = x.shape
        q, k, v = self.qkv(self.norm(x)).reshape(B, 3, self.heads, C // self.heads, H * W).transpose(-1, -2).unbind(1)
        h = F.scaled_dot_product_attention(q, k, v)  # [B, heads, HW, C / heads]
        return x + self.proj(h.transpose(-1, -2).reshape(B, C, H, W))


class PaletteUNet(nn.Module):
    """Noise-prediction UNet: ``model(cond, x_t, mask, t) -> eps``.

    Args:
        config: the architecture (:class:`UNetConfig`).

    Shapes: ``cond`` and ``x_t`` ``[B, 3, H, W]``, ``mask`` ``[B, 1, H, W]`` (1 = to inpaint),
    ``t`` ``[B]`` (training timesteps, may be fractional); returns ``[B, 3, H, W]``.
    """

    def __init__(self, config: UNetConfig | None = None):
        super().__init__()
        self.config = cfg = (config or UNetConfig()).validate()
        C, g, p = cfg.base_channels, cfg.groups, cfg.dropout
        emb_dim = 4 * C
        self.time_embed = nn.Sequential(nn.Linear(C, emb_dim), nn.SiLU(), nn.Linear(emb_dim, emb_dim))
        self.conv_in = nn.Conv2d(2 * cfg.image_channels + 1, C, 3, padding=1)
        lowest = len(cfg.channel_mult) - 1

        self.down = nn.ModuleList()
        skips = [C]
        ch = C
        for level, mult in enumerate(cfg.channel_mult):
            for _ in range(cfg.num_res_blocks):
                blocks = [ResBlock(ch, C * mult, emb_dim, groups=g, dropout=p)]
                ch = C * mult
                if level == lowest:
                    blocks.append(Attention(ch, heads=cfg.attention_heads, groups=g))
                self.down.append(nn.ModuleList(blocks))
                skips.append(ch)
            if level != lowest:
                self.down.append(nn.ModuleList([nn.Conv2d(ch, ch, 3, stride=2, padding=1)]))
                skips.append(ch)

        self.mid = nn.ModuleList([
            ResBlock(ch, ch, emb_dim, groups=g, dropout=p),
            Attention(ch, heads=cfg.attention_heads, groups=g),
            ResBlock(ch, ch, emb_dim, groups=g, dropout=p),
        ])

        self.up = nn.ModuleList()
        for level, mult in reversed(list(enumerate(cfg.channel_mult))):
            for i in range(cfg.num_res_blocks + 1):
                blocks = [ResBlock(ch + skips.pop(), C * mult, emb_dim, groups=g, dropout=p)]
                ch = C * mult
                if level == lowest:
                    blocks.append(Attention(ch, heads=cfg.attention_heads, groups=g))
                if level != 0 and i == cfg.num_res_blocks:
                    blocks.append(nn.Upsample(scale_factor=2, mode="nearest"))
                    blocks.append(nn.Conv2d(ch, ch, 3, padding=1))
                self.up.append(nn.ModuleList(blocks))

        self.out = nn.Sequential(nn.GroupNorm(g, ch), nn.SiLU(), _zero(nn.Conv2d(ch, cfg.image_channels, 3, padding=1)))

    @staticmethod
    def _run(blocks: nn.ModuleList, h: Tensor, emb: Tensor) -> Tensor:
        for b in blocks:
            h = b(h, emb) if isinstance(b, ResBlock) else b(h)
        return h

    def forward(self, cond: Tensor, x_t: Tensor, mask: Tensor, t: Tensor) -> Tensor:
        d = self.config.downsampling
        if x_t.shape[-1] % d or x_t.shape[-2] % d:
            raise ValueError(f"image sides {tuple(x_t.shape[-2:])} must be multiples of {d} for this UNet "
                             f"(channel_mult={self.config.channel_mult})")
        emb = self.time_embed(timestep_embedding(t.expand(x_t.shape[0]), self.config.base_channels))
        h = self.conv_in(torch.cat([cond, x_t, mask.to(x_t.dtype)], dim=1))
        hs = [h]
        for blocks in self.down:
            h = self._run(blocks, h, emb)
            hs.append(h)
        h = self._run(self.mid, h, emb)
        for blocks in self.up:
            h = self._run(blocks, torch.cat([h, hs.pop()], dim=1), emb)
        return self.out(h)
