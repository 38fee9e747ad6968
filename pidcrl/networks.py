"""Goal-conditioned networks with the maze's input normalisation built in.

Every network reads observation and goal as separate inputs (never a ``CatTensors`` on the
env or buffer, whose output would be stale after HER relabelling) and normalises them with a
fixed affine map derived from the maze's goal bounds. Because the normalisation lives inside
the module, every caller (SAC, AIM, goal selection) feeds the network the inputs it was
trained on.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn

from pidcrl.mazes import MazeSpec

__all__ = ["InputScaler", "GoalConditionedMLP", "BoundedLogStdNormalParams", "position_scaler", "observation_scaler"]


class InputScaler(nn.Module):
    """Fixed affine normalisation ``(x - loc) / scale``.

    ``loc`` and ``scale`` are constants of the module, not buffers: torchrl's functional losses
    stack buffers of twin networks into tensors that keep a graph between calls.
    """

    def __init__(self, loc: Sequence[float], scale: Sequence[float]):
        super().__init__()
        self.loc = tuple(float(v) for v in loc)
        self.scale = tuple(float(v) for v in scale)
        self._consts: dict = {}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        key = (x.device, x.dtype)
        if key not in self._consts:
            self._consts[key] = (x.new_tensor(self.loc), x.new_tensor(self.scale).reciprocal())
        loc, inv_scale = self._consts[key]
        return (x - loc) * inv_scale

    def extra_repr(self) -> str:
        return f"loc={self.loc}, scale={self.scale}"


def position_scaler(spec: MazeSpec) -> InputScaler:
    """Maps the maze's goal bounds to ``[-1, 1]^2``."""
    lo, hi = spec.goal_low, spec.goal_high
    pairs = list(zip(lo, hi, strict=True))
    return InputScaler([(a + b) / 2 for a, b in pairs], [(b - a) / 2 for a, b in pairs])


def observation_scaler(spec: MazeSpec) -> InputScaler:
    """Observation ``(x, y, heading, dx, dy, dheading)``: position by the bounds, heading by pi."""
    pos = position_scaler(spec)
    return InputScaler(pos.loc + (0.0, 0.0, 0.0, 0.0), pos.scale + (math.pi, 1.0, 1.0, 1.0))


class GoalConditionedMLP(nn.Module):
    """An MLP over several inputs, each normalised by its own scaler, then concatenated.

    Args:
        scalers: one :class:`InputScaler` (or ``None`` for identity) per input, in call order.
        in_features: sizes of the inputs, in call order.
        out_features: output size.
        hidden: widths of the hidden layers.
        activation: activation class.
    """

    def __init__(self, *, scalers: Sequence[nn.Module | None], in_features: Sequence[int], out_features: int,
                 hidden: Sequence[int] = (256, 256), activation: type[nn.Module] = nn.ReLU):
        super().__init__()
        self.scalers = nn.ModuleList([s if s is not None else nn.Identity() for s in scalers])
        layers, width = [], sum(in_features)
        for h in hidden:
            layers += [nn.Linear(width, h), activation()]
            width = h
        layers.append(nn.Linear(width, out_features))
        self.net = nn.Sequential(*layers)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s(x) for s, x in zip(self.scalers, inputs, strict=True)], dim=-1))


class BoundedLogStdNormalParams(nn.Module):
    """Splits ``[..., 2 d]`` into ``loc`` and ``scale`` with log-std squashed into ``[min, max]``
    (pytorch_sac's parameterisation, used by OUTPACE's agent)."""

    def __init__(self, *, log_std_min: float = -10.0, log_std_max: float = 2.0):
        super().__init__()
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, log_std = x.chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(log_std) + 1)
        return loc, log_std.exp()
