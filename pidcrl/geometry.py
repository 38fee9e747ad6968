"""World <-> pixel geometry of trajectory heatmaps: the ONLY place that mapping lives.

A :class:`PixelGeometry` is built from a :class:`~pidcrl.mazes.MazeSpec` alone
(:meth:`PixelGeometry.from_maze`). The image covers the maze's goal-space bounds
(``goal_low .. goal_high``, not the walls' outer extent) with square pixels: the larger side
has ``resolution`` pixels, the smaller side is rounded *up* to a multiple of 8 and its bounds are
padded symmetrically, so the aspect ratio is kept (PointNMaze, 12 x 20 world units, gives a
64 x 40 image) and never squashed.

Pixel convention (used everywhere in pidcrl):

* the image has ``height`` rows and ``width`` columns; row 0 is the top (largest ``y``),
  column 0 the left (smallest ``x``);
* continuous pixel coordinates are ``(row, col)`` floats; pixel ``(i, j)`` covers
  ``[i, i + 1) x [j, j + 1)`` and its centre is at ``(i + 0.5, j + 0.5)``;
* ``row = (y_max - y) / pixel_size`` and ``col = (x - x_min) / pixel_size``, so the integer
  pixel holding a point is ``floor(coord_to_pixel(xy))``.

:func:`coord_to_pixel` / :func:`pixel_to_coord` (aliases ``CoordToPixel`` / ``PixelToCoord``,
the names used in the paper) are exact inverses of each other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from pidcrl.mazes import MazeSpec

__all__ = [
    "PixelGeometry",
    "coord_to_pixel",
    "pixel_to_coord",
    "CoordToPixel",
    "PixelToCoord",
    "SIZE_MULTIPLE",
]

#: Image sides are multiples of this (a UNet with 3 downsamplings needs multiples of 8).
SIZE_MULTIPLE = 8

# Relative slack when rounding a side up to a multiple of 8, so that 12 / 0.1875 = 64.0000001
# does not become 72.
_ROUND_EPS = 1e-9


@dataclass(frozen=True)
class PixelGeometry:
    """Square-pixel raster of a rectangle of the world.

    Attributes:
        height: number of pixel rows ``H``.
        width: number of pixel columns ``W``.
        pixel_size: world units per pixel (pixels are square).
        x_min: world ``x`` of the image's left edge.
        y_max: world ``y`` of the image's top edge.
    """

    height: int
    width: int
    pixel_size: float
    x_min: float
    y_max: float

    def __post_init__(self):
        for name in ("height", "width"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"PixelGeometry.{name} must be a positive int, got {v!r}")
        if not (math.isfinite(self.pixel_size) and self.pixel_size > 0):
            raise ValueError(f"PixelGeometry.pixel_size must be a positive finite float, got {self.pixel_size!r}")

    # ------------------------------------------------------------ factory
    @classmethod
    def from_maze(
        cls,
        spec: MazeSpec,
        *,
        pixels_per_unit: float | None = None,
        resolution: int = 64,
    ) -> "PixelGeometry":
        """The heatmap geometry of a maze: its goal bounds, square pixels, sides multiple of 8.

        Args:
            spec: the maze.
            pixels_per_unit: pixels per world unit. When given, it takes precedence over
                ``resolution`` and both sides are rounded up to a multiple of 8.
            resolution: number of pixels of the *larger* side (used when ``pixels_per_unit`` is
                ``None``); must be a positive multiple of 8.

        Raises:
            ValueError: for a resolution that is not a positive multiple of 8, a non-positive
                ``pixels_per_unit`` or empty goal bounds.
        """
        low = np.asarray(spec.goal_low, dtype=np.float64)
        high = np.asarray(spec.goal_high, dtype=np.float64)
        span = high - low  # (x, y)
        if not np.all(span > 0):
            raise ValueError(f"maze {spec.name!r}: goal bounds {spec.goal_low}..{spec.goal_high} are empty")
        if pixels_per_unit is None:
            if not isinstance(resolution, (int, np.integer)) or resolution <= 0 or resolution % SIZE_MULTIPLE:
                raise ValueError(
                    f"resolution must be a positive multiple of {SIZE_MULTIPLE} (the UNet downsamples 3 times), "
                    f"got {resolution!r}; try {max(SIZE_MULTIPLE, SIZE_MULTIPLE * round(float(resolution) / SIZE_MULTIPLE))}"
                )
            pixel_size = float(span.max()) / int(resolution)
        else:
            if not (pixels_per_unit > 0 and math.isfinite(pixels_per_unit)):
                raise ValueError(f"pixels_per_unit must be positive and finite, got {pixels_per_unit!r}")
            pixel_size = 1.0 / float(pixels_per_unit)
        n = np.ceil(span / pixel_size * (1 - _ROUND_EPS) / SIZE_MULTIPLE).astype(np.int64) * SIZE_MULTIPLE
        n = np.maximum(n, SIZE_MULTIPLE)
        pad = (n * pixel_size - span) / 2  # symmetric padding, >= 0
        width, height = int(n[0]), int(n[1])
        return cls(
            height=height,
            width=width,
            pixel_size=pixel_size,
            x_min=float(low[0] - pad[0]),
            y_max=float(high[1] + pad[1]),
        )

    # --------------------------------------------------------- properties
    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return (self.height, self.width)

    @property
    def x_max(self) -> float:
        """World ``x`` of the image's right edge."""
        return self.x_min + self.width * self.pixel_size

    @property
    def y_min(self) -> float:
        """World ``y`` of the image's bottom edge."""
        return self.y_max - self.height * self.pixel_size

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)``: matplotlib's ``imshow(..., extent=...)`` with
        ``origin="upper"`` puts every pixel at its world position."""
        return (self.x_min, self.x_max, self.y_min, self.y_max)

    # ------------------------------------------------------------ mapping
    def coord_to_pixel(self, xy: Tensor) -> Tensor:
        """World ``(x, y)`` ``[..., 2]`` -> continuous pixel ``(row, col)`` ``[..., 2]``.

        Pixel ``(i, j)``'s centre maps to ``(i + 0.5, j + 0.5)``; ``floor`` gives the pixel index.
        Floating inputs keep their dtype; others become float32.
        """
        xy = _as_float(xy)
        row = (self.y_max - xy[..., 1]) / self.pixel_size
        col = (xy[..., 0] - self.x_min) / self.pixel_size
        return torch.stack((row, col), dim=-1)

    def pixel_to_coord(self, pixels: Tensor) -> Tensor:
        """Continuous pixel ``(row, col)`` ``[..., 2]`` -> world ``(x, y)`` ``[..., 2]``.

        The exact inverse of :meth:`coord_to_pixel`; pass ``index + 0.5`` for pixel centres.
        """
        pixels = _as_float(pixels)
        x = self.x_min + pixels[..., 1] * self.pixel_size
        y = self.y_max - pixels[..., 0] * self.pixel_size
        return torch.stack((x, y), dim=-1)

    def pixel_index(self, xy: Tensor) -> tuple[Tensor, Tensor]:
        """Integer pixel ``(row, col)`` ``[..., 2]`` (int64) holding each point, and whether it
        lies inside the image ``[...]`` (bool).

        The image is the closed rectangle :attr:`extent`: a point on its bottom or right edge
        (for example a goal exactly on ``goal_low``) belongs to the last row / column. Indices of
        outside points are clamped (check ``inside``).
        """
        px = self.coord_to_pixel(xy)
        size = torch.tensor([self.height, self.width], device=px.device, dtype=px.dtype)
        inside = ((px >= 0) & (px <= size)).all(-1)
        idx = torch.floor(px).to(torch.int64)
        hi = torch.tensor([self.height - 1, self.width - 1], device=idx.device)
        return torch.minimum(idx.clamp_min(0), hi), inside

    def pixel_centers(self, *, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
        """World coordinates of every pixel centre, ``[H, W, 2]`` (``(x, y)`` last)."""
        rows = torch.arange(self.height, dtype=torch.float64, device=device) + 0.5
        cols = torch.arange(self.width, dtype=torch.float64, device=device) + 0.5
        grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)
        return self.pixel_to_coord(grid).to(dtype)

    def free_mask(self, spec: MazeSpec, *, device=None) -> Tensor:
        """``[H, W]`` bool: pixels whose centre is in free space (``spec.is_free``)."""
        centers = self.pixel_centers(dtype=torch.float64).numpy()
        return torch.as_tensor(spec.is_free(centers), device=device)


def _as_float(x) -> Tensor:
    x = torch.as_tensor(x)
    return x if x.is_floating_point() else x.to(torch.float32)


def coord_to_pixel(xy: Tensor, geometry: PixelGeometry) -> Tensor:
    """Function form of :meth:`PixelGeometry.coord_to_pixel` (the paper's ``CoordToPixel``)."""
    return geometry.coord_to_pixel(xy)


def pixel_to_coord(pixels: Tensor, geometry: PixelGeometry) -> Tensor:
    """Function form of :meth:`PixelGeometry.pixel_to_coord` (the paper's ``PixelToCoord``)."""
    return geometry.pixel_to_coord(pixels)


CoordToPixel = coord_to_pixel
PixelToCoord = pixel_to_coord
