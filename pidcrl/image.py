"""Trajectory heatmaps, goal markers, inpainting masks and marker recovery, as tensor functions.

Everything here is vectorised over a batch (no Python loop over pixels or time steps) and
works on any device. Images are ``[..., 3, H, W]`` float tensors in ``[-1, 1]`` (the diffusion
model's range), RGB channel order. The world <-> pixel mapping comes from
:class:`~pidcrl.geometry.PixelGeometry` only.

Colour layout (paper Fig. 2; shared reference section 2):

* unvisited pixels are white, ``(+1, +1, +1)``;
* a pixel visited with normalised frequency ``v`` in ``(0, 1]`` is ``(1, 1 - v, 1 - v)`` in
  ``[0, 1]`` RGB, i.e. ``(+1, 1 - 2v, 1 - 2v)`` here: the most visited pixel is dark red
  ``(+1, -1, -1)``; the red channel of a trajectory pixel is always ``+1``;
* the goal marker is a black square, ``(-1, -1, -1)``.

Two thresholds, each defined once here and used by every caller (training masks, inference
masks and marker recovery read the same constants, so they can never disagree):

* :data:`NON_WHITE_THRESHOLD`: a pixel belongs to the drawing (trajectory or marker) when its
  *smallest* channel is below it;
* :data:`MARKER_THRESHOLD`: a pixel belongs to a marker when its *largest* channel (the HSV
  "value", the grayscale that separates black from saturated red) is below it.
"""

from __future__ import annotations

import enum
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from pidcrl.geometry import PixelGeometry
from pidcrl.mazes import MazeSpec

__all__ = [
    "NON_WHITE_THRESHOLD",
    "MARKER_THRESHOLD",
    "MARKER_SIZE",
    "MarkerStatus",
    "disc_kernel",
    "visit_counts",
    "counts_to_heatmap",
    "draw_heatmap",
    "distance_to_drawing",
    "draw_goal",
    "trajectory_image",
    "non_white",
    "make_masks",
    "brush_strokes",
    "recover_markers",
    "to_uint8",
]

#: A pixel is part of the drawing (trajectory or marker) when min(R, G, B) < this ([-1, 1] scale).
#: A pixel visited once in an episode whose busiest pixel saw 10,000 visits is still below it.
NON_WHITE_THRESHOLD = 1.0 - 1e-4
#: A pixel is part of a marker when max(R, G, B) < this: all channels below 25 % intensity.
#: Trajectory pixels always have R = +1, so even the darkest red is never a marker pixel.
MARKER_THRESHOLD = -0.5
#: Default side of the goal marker in world units (the reference's ~2 units at 64 x 64).
MARKER_SIZE = 2.0


class MarkerStatus(enum.IntEnum):
    """Outcome of :func:`recover_markers` for one image."""

    OK = 0
    NO_MARKER = 1
    SEVERAL_MARKERS = 2
    OUT_OF_BOUNDS = 3
    IN_WALL = 4


# --------------------------------------------------------------------------- helpers
def _check_image(images: Tensor, geometry: PixelGeometry, what: str = "images") -> None:
    if images.ndim < 3 or images.shape[-3] != 3 or tuple(images.shape[-2:]) != geometry.shape:
        raise ValueError(
            f"{what} must have shape [..., 3, {geometry.height}, {geometry.width}] for this geometry, "
            f"got {tuple(images.shape)}"
        )


def _float(x, device=None) -> Tensor:
    x = torch.as_tensor(x, device=device)
    return x if x.is_floating_point() else x.to(torch.float32)


def disc_kernel(radius_px: float, *, device=None, dtype=torch.float32) -> Tensor:
    """``[1, 1, 2R+1, 2R+1]`` kernel of ones on pixels whose centre is within ``radius_px``
    pixels of the central pixel's centre (``R = floor(radius_px)``; always holds the centre)."""
    if not (radius_px >= 0 and math.isfinite(radius_px)):
        raise ValueError(f"footprint radius must be finite and >= 0, got {radius_px!r} pixels")
    r = int(math.floor(radius_px + 1e-9))
    d = torch.arange(-r, r + 1, device=device, dtype=dtype)
    k = ((d[:, None] ** 2 + d[None, :] ** 2) <= radius_px**2 + 1e-9).to(dtype)
    return k[None, None]


# --------------------------------------------------------------------------- heatmaps
def visit_counts(positions: Tensor, geometry: PixelGeometry, *, valid: Tensor | None = None) -> Tensor:
    """Raw per-pixel visit counts of trajectories (one bincount for the whole batch).

    Args:
        positions: world ``(x, y)`` ``[..., T, 2]``.
        geometry: the image geometry.
        valid: optional ``[..., T]`` bool, ``False`` for padded steps. Points outside the image
            and non-finite points are dropped as well.

    Returns:
        ``[..., 1, H, W]`` float32 counts.
    """
    positions = _float(positions)
    if positions.ndim < 2 or positions.shape[-1] != 2:
        raise ValueError(f"positions must have shape [..., T, 2], got {tuple(positions.shape)}")
    batch, T = positions.shape[:-2], positions.shape[-2]
    H, W = geometry.shape
    pos = positions.reshape(-1, T, 2)
    B = pos.shape[0]
    idx, keep = geometry.pixel_index(pos)
    keep = keep & torch.isfinite(pos).all(-1)
    if valid is not None:
        valid = torch.as_tensor(valid, device=pos.device, dtype=torch.bool)
        keep = keep & valid.expand(*batch, T).reshape(B, T)
    n = H * W
    flat = torch.arange(B, device=pos.device)[:, None] * n + idx[..., 0] * W + idx[..., 1]
    flat = torch.where(keep, flat, B * n)  # dropped points go to a spare bin
    counts = torch.bincount(flat.reshape(-1), minlength=B * n + 1)[: B * n]
    return counts.to(torch.float32).reshape(*batch, 1, H, W)


def counts_to_heatmap(counts: Tensor, geometry: PixelGeometry, *, footprint: float = 1.0) -> Tensor:
    """Visit counts ``[..., 1, H, W]`` -> heatmap ``[..., 3, H, W]`` in ``[-1, 1]``.

    The counts are spread under a disc of diameter ``footprint`` world units (a conv2d), divided
    by the image's maximum (min-max normalisation with the minimum pinned at zero visits, so an
    unvisited pixel is always exactly white) and coloured ``(1, 1 - v, 1 - v)``.
    """
    H, W = geometry.shape
    batch = counts.shape[:-3]
    c = counts.reshape(-1, 1, H, W).to(torch.float32)
    kernel = disc_kernel(footprint / 2 / geometry.pixel_size, device=c.device)
    c = F.conv2d(c, kernel, padding=kernel.shape[-1] // 2)
    peak = c.amax(dim=(-2, -1), keepdim=True)
    v = torch.where(peak > 0, c / peak.clamp_min(1e-12), torch.zeros_like(c))
    gb = 1.0 - 2.0 * v
    img = torch.cat((torch.ones_like(gb), gb, gb), dim=1)
    return img.reshape(*batch, 3, H, W)


def draw_heatmap(
    positions: Tensor,
    geometry: PixelGeometry,
    *,
    footprint: float = 1.0,
    valid: Tensor | None = None,
) -> Tensor:
    """Trajectory heatmaps of a batch of episodes.

    Args:
        positions: world ``(x, y)`` of the agent, ``[..., T, 2]`` (one episode per leading index).
        geometry: the image geometry (see :class:`~pidcrl.geometry.PixelGeometry`).
        footprint: diameter, in world units, of the disc each visit stamps (about one agent wide).
        valid: optional ``[..., T]`` bool mask; ``False`` steps (padding) are ignored.

    Returns:
        ``[..., 3, H, W]`` float32 in ``[-1, 1]``: white where unvisited, darkest red at the most
        visited pixel of each episode.
    """
    return counts_to_heatmap(visit_counts(positions, geometry, valid=valid), geometry, footprint=footprint)


def _marker_coverage(goals: Tensor, geometry: PixelGeometry, size: float, antialias: bool) -> Tensor:
    """Fraction of each pixel covered by the square marker(s): ``[..., H, W]`` in [0, 1]."""
    centers = geometry.pixel_centers(dtype=goals.dtype, device=goals.device)  # [H, W, 2]
    d = (centers - goals[..., None, None, :]).abs()  # [..., H, W, 2]
    half = size / 2
    if antialias:
        ps = geometry.pixel_size
        overlap = (half + ps / 2 - d).clamp(min=0.0, max=min(ps, size))  # per-axis overlap length
        cov = overlap.prod(-1) / ps**2
    else:
        cov = (d <= half).all(-1).to(goals.dtype)
    finite = torch.isfinite(goals).all(-1)[..., None, None]
    return torch.where(finite, cov, torch.zeros_like(cov))


def draw_goal(
    images: Tensor,
    goals: Tensor,
    geometry: PixelGeometry,
    *,
    size: float = MARKER_SIZE,
    antialias: bool = True,
) -> Tensor:
    """Draws a black square of side ``size`` world units centred on each goal (out of place).

    With ``antialias=True`` (default) every pixel is blended towards black by the fraction of its
    area the square covers: pixels inside are exactly ``(-1, -1, -1)``, the one-pixel rim is
    partially dark, and the coverage-weighted centroid equals the goal up to about
    ``pixel_size**2 / (8 * size)``. With ``antialias=False`` the marker is the set of pixels
    whose centre lies in the square (all black); its centroid is within half a pixel per axis.
    The marker is clipped at the image border; :func:`recover_markers` corrects for that.
    Non-finite goals draw nothing.

    Args:
        images: ``[..., 3, H, W]`` in ``[-1, 1]``.
        goals: world ``(x, y)`` ``[..., 2]``, broadcastable to the images' leading dims.
        geometry: the image geometry.
        size: side of the square in world units.
        antialias: blend the rim by area coverage (see above).

    Returns:
        The images with the markers, same shape as ``images``.
    """
    _check_image(images, geometry)
    if not size > 0:
        raise ValueError(f"marker size must be positive, got {size!r}")
    goals = _float(goals, device=images.device).to(images.dtype)
    if goals.shape[-1] != 2:
        raise ValueError(f"goals must have shape [..., 2], got {tuple(goals.shape)}")
    cov = _marker_coverage(goals, geometry, size, antialias).unsqueeze(-3)  # [..., 1, H, W]
    return images - cov * (images + 1.0)


def trajectory_image(
    positions: Tensor,
    geometry: PixelGeometry,
    goal: Tensor | None = None,
    *,
    footprint: float = 1.0,
    valid: Tensor | None = None,
    goal_size: float = MARKER_SIZE,
    antialias: bool = True,
) -> Tensor:
    """:func:`draw_heatmap` of ``positions`` ``[..., T, 2]`` plus, if given, the marker of
    ``goal`` ``[..., 2]`` (:func:`draw_goal`). Returns ``[..., 3, H, W]``."""
    img = draw_heatmap(positions, geometry, footprint=footprint, valid=valid)
    if goal is not None:
        img = draw_goal(img, goal, geometry, size=goal_size, antialias=antialias)
    return img


def to_uint8(images: Tensor) -> np.ndarray:
    """``[..., 3, H, W]`` in ``[-1, 1]`` -> numpy ``[..., H, W, 3]`` uint8 (for PNGs, matplotlib)."""
    x = ((images.detach().float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return x.movedim(-3, -1).cpu().numpy()


# --------------------------------------------------------------------------- masks
def non_white(images: Tensor) -> Tensor:
    """``[..., H, W]`` bool: pixels of the drawing (min channel < :data:`NON_WHITE_THRESHOLD`)."""
    return images.amin(dim=-3) < NON_WHITE_THRESHOLD


def distance_to_drawing(images: Tensor, points: Tensor, geometry: PixelGeometry) -> Tensor:
    """Distance in pixels from world points ``[..., k, 2]`` to the nearest drawn pixel centre
    (:func:`non_white`) of their image ``[..., 3, H, W]``: how far a point lies from where a
    heatmap's trajectory went. ``inf`` for a blank image.
    """
    _check_image(images, geometry)
    batch = images.shape[:-3]
    drawn = non_white(images).reshape(-1, geometry.height * geometry.width)  # [B, HW]
    rows = torch.arange(geometry.height, device=images.device, dtype=torch.float32) + 0.5
    cols = torch.arange(geometry.width, device=images.device, dtype=torch.float32) + 0.5
    centres = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(-1, 2)  # [HW, 2]
    px = geometry.coord_to_pixel(points.to(torch.float32)).reshape(drawn.shape[0], -1, 2)  # [B, k, 2]
    d = torch.cdist(px, centres.expand(drawn.shape[0], -1, -1))  # [B, k, HW]
    d = torch.where(drawn[:, None], d, torch.inf).amin(-1)
    return d.reshape(*batch, points.shape[-2])


def _uniform(gen: torch.Generator, shape, lo: float, hi: float, device) -> Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=gen, device=device)


def _check_range(name: str, rng, lo=0.0, hi=1.0) -> tuple[float, float]:
    a, b = (float(v) for v in rng)
    if not (lo <= a <= b <= hi):
        raise ValueError(f"{name} must be a (low, high) pair with {lo} <= low <= high <= {hi}, got {rng!r}")
    return a, b


def _int_range(name: str, rng) -> tuple[int, int]:
    a, b = (rng, rng) if isinstance(rng, (int, np.integer)) else rng
    if not (int(a) == a and int(b) == b and 1 <= a <= b):
        raise ValueError(f"{name} must be a (low, high) pair of integers with 1 <= low <= high, got {rng!r}")
    return int(a), int(b)


def brush_strokes(
    n: int,
    shape: tuple[int, int],
    *,
    generator: torch.Generator,
    strokes: tuple[int, int] = (4, 8),
    segments: tuple[int, int] = (1, 5),
    length: tuple[float, float] = (1.5625, 2.34375),
    thickness: tuple[float, float] = (0.03125, 0.0625),
    cover: tuple[float, float] = (0.15, 0.5),
    device=None,
    max_rounds: int = 64,
) -> Tensor:
    """``n`` random brush-stroke masks ``[n, H, W]`` bool (free-form inpainting masks).

    Each mask holds a uniform number of strokes in ``strokes``; a stroke is a polyline of a
    uniform number of segments in ``segments`` that starts at a uniform point of the image and
    heads in a uniform direction at every vertex; each segment's length (``length``) and each
    stroke's width (``thickness``) are fractions of the larger image side. Segments run off the
    image and are clipped by it. A mask whose share of covered pixels lies outside ``cover`` is
    redrawn, only those masks, up to ``max_rounds`` times (then the last draw is kept). Every
    pixel's distance to every segment is computed in one batched pass: no loop over pixels.
    The defaults are the reference implementation's masks (4-8 strokes of 1-5 segments, 100-150
    pixels long and 2-4 wide at 64 x 64, covering 15-50 % of the image).
    """
    s_lo, s_hi = _int_range("strokes", strokes)
    g_lo, g_hi = _int_range("stroke_segments", segments)
    l_lo, l_hi = _check_range("stroke_length", length, hi=10.0)
    w_lo, w_hi = _check_range("stroke_width", thickness)
    c_lo, c_hi = _check_range("stroke_cover", cover)
    H, W = (int(v) for v in shape)
    side = float(max(H, W))
    rows = torch.arange(H, device=device, dtype=torch.float32) + 0.5
    cols = torch.arange(W, device=device, dtype=torch.float32) + 0.5
    size = torch.tensor([H, W], device=device, dtype=torch.float32)

    def draw(m: int) -> Tensor:
        n_strokes = torch.randint(s_lo, s_hi + 1, (m, 1), generator=generator, device=device)
        n_segs = torch.randint(g_lo, g_hi + 1, (m, s_hi, 1), generator=generator, device=device)
        start = torch.rand((m, s_hi, 1, 2), generator=generator, device=device) * size
        angle = _uniform(generator, (m, s_hi, g_hi), 0.0, 2 * math.pi, device)
        seg_len = _uniform(generator, (m, s_hi, g_hi), l_lo, l_hi, device) * side
        half_w = _uniform(generator, (m, s_hi, 1), w_lo, w_hi, device) * side / 2
        steps = torch.stack((torch.sin(angle), torch.cos(angle)), -1) * seg_len[..., None]
        verts = torch.cat((start, start + steps.cumsum(2)), dim=2)  # [m, S, G + 1, 2]
        a, b = verts[:, :, :-1], verts[:, :, 1:]  # [m, S, G, 2]
        hw = half_w.expand(m, s_hi, g_hi)
        # only the segments that exist and whose (widened) bounding box meets the image
        keep = (torch.arange(g_hi, device=device) < n_segs) & (torch.arange(s_hi, device=device)[:, None]
                                                                < n_strokes[..., None])
        keep &= ((torch.minimum(a, b) - hw[..., None] < size) & (torch.maximum(a, b) + hw[..., None] > 0)).all(-1)
        which = keep.nonzero()[:, 0]  # the mask of each kept segment
        a, b, hw = a[keep], b[keep], hw[keep]  # [N, 2], [N, 2], [N]
        # a pixel is inside a stroke's segment when it lies within hw of it: inside the segment's
        # rectangle or one of its end discs; every term is a row part plus a column part
        # ([N, H, 1] + [N, 1, W]), so no [pixels, segments, 2] intermediate is ever made
        seg = b - a
        length = seg.norm(dim=-1).clamp_min(1e-9)
        along = seg / length[:, None]  # unit vector (row, col)
        dr, dc = rows[None, :] - a[:, :1], cols[None, :] - a[:, 1:]  # [N, H], [N, W]
        u = (dr * along[:, :1])[:, :, None] + (dc * along[:, 1:])[:, None, :]
        v = (dr * along[:, 1:])[:, :, None] - (dc * along[:, :1])[:, None, :]
        hw2 = hw.square()[:, None, None]
        body = (u >= 0) & (u <= length[:, None, None]) & (v.square() <= hw2)
        ends = [(dr.square()[:, :, None] + dc.square()[:, None, :]) <= hw2]
        er, ec = rows[None, :] - b[:, :1], cols[None, :] - b[:, 1:]
        ends.append((er.square()[:, :, None] + ec.square()[:, None, :]) <= hw2)
        hit = body | ends[0] | ends[1]  # [N, H, W]
        count = torch.zeros(m, H, W, device=device).index_add_(0, which, hit.to(torch.float32))
        return count > 0

    out = draw(n)
    for _ in range(max_rounds):
        share = out.float().mean((-2, -1))
        bad = torch.nonzero((share < c_lo) | (share > c_hi)).flatten()
        if bad.numel() == 0:
            break
        out[bad] = draw(bad.numel())
    return out


def make_masks(
    images: Tensor,
    geometry: PixelGeometry,
    *,
    generator: torch.Generator,
    k: int = 1,
    dilate: int = 1,
    random_fraction: float = 0.05,
    box_prob: float = 0.0,
    box_size: tuple[float, float] = (0.15, 0.5),
    stroke_prob: float = 0.0,
    strokes: tuple[int, int] = (1, 1),
    stroke_segments: tuple[int, int] = (4, 4),
    stroke_length: tuple[float, float] = (0.2, 0.5),
    stroke_width: tuple[float, float] = (0.06, 0.15),
    stroke_cover: tuple[float, float] = (0.0, 1.0),
    goals: Tensor | None = None,
    goal_size: float = MARKER_SIZE,
) -> Tensor:
    """Path-based inpainting masks (paper IV-B), ``k`` per image, one batched call.

    Mask (``True`` = to be inpainted) = every non-white pixel (trajectory and goal marker,
    :data:`NON_WHITE_THRESHOLD`) dilated by ``dilate`` pixels, OR a random subset of pixels,
    OR (with probability ``box_prob`` per mask) a random box, OR (with probability
    ``stroke_prob``) a set of random brush strokes. Sizes are fractions of the image side, so
    they mean the same at any resolution. The same function serves training and inference.

    Brush strokes (:func:`brush_strokes`): each mask that gets them draws a number of polylines
    in ``strokes``, each of a number of straight segments in ``stroke_segments``, starting at a
    uniform point of the image and turning by a uniform angle at every vertex; segments may run
    off the image and are clipped there. A mask whose strokes cover a share of the image outside
    ``stroke_cover`` is redrawn (the reference implementation's rule; its mask is
    ``strokes=(4, 8)``, ``stroke_segments=(1, 5)``, ``stroke_cover=(0.15, 0.5)``).

    Args:
        images: heatmaps ``[B, 3, H, W]`` or ``[3, H, W]`` in ``[-1, 1]``.
        geometry: the image geometry (checks the image size).
        generator: source of all randomness (on the images' device); each of the ``k`` masks
            of each image gets its own draws, and the same generator state gives the same masks.
        k: masks per image.
        dilate: path dilation radius in pixels (a square ``2 * dilate + 1`` max-pool).
        random_fraction: probability that any other pixel is masked.
        box_prob: probability that a mask also gets a random box.
        box_size: ``(min, max)`` side of the box, as a fraction of each image side.
        stroke_prob: probability that a mask also gets brush strokes.
        strokes: ``(min, max)`` number of strokes per mask (inclusive).
        stroke_segments: ``(min, max)`` straight segments per stroke (inclusive).
        stroke_length: ``(min, max)`` length of a segment, as a fraction of the larger side.
        stroke_width: ``(min, max)`` width of a stroke, as a fraction of the larger side.
        stroke_cover: ``(min, max)`` share of the image the strokes of one mask must cover;
            masks outside it are redrawn.
        goals: optional world ``(x, y)`` ``[B, 2]`` (``[2]`` unbatched): the square of side
            ``goal_size`` around each goal (every pixel it touches) is masked as well. Training
            passes the marker-free heatmap plus the target goal here: the marker must lie inside
            the mask to be learned, and it then adds only the part of its square that the
            dilated path does not already cover, so the mask's outline reveals far less of the
            goal than the path of the marked image would (at inference there is no marker).

    Returns:
        bool ``[B, k, 1, H, W]`` (``[k, 1, H, W]`` for an unbatched image).
    """
    _check_image(images, geometry)
    if images.ndim not in (3, 4):
        raise ValueError(f"images must be [B, 3, H, W] or [3, H, W], got {tuple(images.shape)}")
    if not isinstance(generator, torch.Generator):
        raise TypeError("make_masks needs generator=torch.Generator(...) so that masks are reproducible")
    if int(k) < 1 or int(dilate) < 0:
        raise ValueError(f"need k >= 1 and dilate >= 0, got k={k!r}, dilate={dilate!r}")
    for name, p in (("random_fraction", random_fraction), ("box_prob", box_prob), ("stroke_prob", stroke_prob)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {p!r}")
    unbatched = images.ndim == 3
    imgs = images[None] if unbatched else images
    B, _, H, W = imgs.shape
    dev = imgs.device
    k = int(k)

    path = non_white(imgs).unsqueeze(1).to(torch.float32)  # [B, 1, H, W]
    if dilate > 0:
        path = F.max_pool2d(path, kernel_size=2 * dilate + 1, stride=1, padding=dilate)
    path = path > 0
    if goals is not None:
        g = _float(goals, device=dev).reshape(B, 2)
        path = path | (_marker_coverage(g, geometry, float(goal_size), antialias=True) > 0).unsqueeze(1)
    mask = path.unsqueeze(1).expand(B, k, 1, H, W)
    if random_fraction > 0:
        mask = mask | (torch.rand((B, k, 1, H, W), generator=generator, device=dev) < random_fraction)

    rows = torch.arange(H, device=dev, dtype=torch.float32) + 0.5
    cols = torch.arange(W, device=dev, dtype=torch.float32) + 0.5
    if box_prob > 0:
        lo, hi = _check_range("box_size", box_size)
        u = torch.rand((B, k, 5), generator=generator, device=dev)
        bh = (lo + (hi - lo) * u[..., 1]) * H
        bw = (lo + (hi - lo) * u[..., 2]) * W
        top = u[..., 3] * (H - bh)
        left = u[..., 4] * (W - bw)
        in_r = (rows >= top[..., None]) & (rows < (top + bh)[..., None])  # [B, k, H]
        in_c = (cols >= left[..., None]) & (cols < (left + bw)[..., None])  # [B, k, W]
        box = in_r[..., :, None] & in_c[..., None, :] & (u[..., 0] < box_prob)[..., None, None]
        mask = mask | box.unsqueeze(2)
    if stroke_prob > 0:
        use = torch.rand((B, k), generator=generator, device=dev) < stroke_prob
        drawn = brush_strokes(B * k, (H, W), generator=generator, device=dev, strokes=strokes,
                              segments=stroke_segments, length=stroke_length, thickness=stroke_width,
                              cover=stroke_cover)
        mask = mask | (drawn.reshape(B, k, 1, H, W) & use[..., None, None, None])
    mask = mask.contiguous()
    return mask[0] if unbatched else mask


# --------------------------------------------------------------------------- marker recovery
def _max3x3(x: Tensor) -> Tensor:
    """3 x 3 maximum filter of ``[B, H, W]`` (zero padding), as two separable 1-D passes
    (several times faster than ``max_pool2d`` on CPU, and works on integer tensors)."""
    p = F.pad(x, (1, 1, 1, 1))
    a = torch.maximum(torch.maximum(p[..., :-2], p[..., 1:-1]), p[..., 2:])
    return torch.maximum(torch.maximum(a[..., :-2, :], a[..., 1:-1, :]), a[..., 2:, :])


def _components(core: Tensor, max_iters: int) -> Tensor:
    """8-connected component labels of ``core`` ``[B, H, W]`` bool by max-label propagation.

    Each pixel starts with a unique id (1..HW), background 0; a 3 x 3 maximum filter spreads the
    largest id through each component. At most ``max_iters`` rounds (convergence checked every
    4); a component that did not converge keeps several labels, so it reads as several markers.
    Returns int64 labels ``[B, H, W]``.
    """
    B, H, W = core.shape
    ids = torch.arange(1, H * W + 1, device=core.device, dtype=torch.int32).reshape(1, H, W)
    m = core.to(torch.int32)
    lab = ids * m
    for it in range(max_iters):
        new = _max3x3(lab) * m
        if it % 4 == 3 and torch.equal(new, lab):
            break
        lab = new
    return lab.to(torch.int64)


def _edge_centre(profile: Tensor, centroid: Tensor, size_px: float | None) -> Tensor:
    """Per-axis centre of a marker clipped by the image border.

    ``profile`` ``[B, N]`` is the marker's coverage along one axis (1 inside, fractional on the
    rim). If the marker reaches the low border, its centre is its high edge minus half its
    known size (and vice versa); otherwise the weighted centroid is kept.
    """
    if size_px is None:
        return centroid
    N = profile.shape[-1]
    pos = torch.arange(N, device=profile.device, dtype=profile.dtype)
    on = profile > 1e-3
    first = torch.where(on, pos, float(N)).amin(-1)
    last = torch.where(on, pos, -1.0).amax(-1)
    p_first = profile.gather(-1, first.clamp(0, N - 1).long()[:, None])[:, 0]
    p_last = profile.gather(-1, last.clamp(0, N - 1).long()[:, None])[:, 0]
    lo_edge = first + 1 - p_first
    hi_edge = last + p_last
    at_lo = profile[:, 0] > 0.5
    at_hi = profile[:, -1] > 0.5
    out = torch.where(at_lo & ~at_hi, hi_edge - size_px / 2, centroid)
    return torch.where(at_hi & ~at_lo, lo_edge + size_px / 2, out)


def recover_markers(
    images: Tensor,
    geometry: PixelGeometry,
    spec: MazeSpec,
    *,
    max_blobs: int = 1,
    min_blob_pixels: int = 1,
    marker_size: float | None = MARKER_SIZE,
    max_iters: int | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Reads the goal marker(s) back from images (the paper's ``PixelToCoord`` procedure).

    Marker pixels are those whose largest channel is below :data:`MARKER_THRESHOLD` (black; dark
    red keeps a high red channel). They are grouped into 8-connected components (vectorised label
    propagation, at most ``max_iters`` rounds). Components smaller than ``min_blob_pixels`` are
    ignored as noise. With exactly one component (or up to ``max_blobs``: the largest one is
    used) the goal is the darkness-weighted centroid of that component grown by one pixel (which
    takes in the antialiased rim), corrected for markers clipped by the image border using the
    known ``marker_size``, and mapped back through ``geometry.pixel_to_coord``.

    Args:
        images: ``[..., 3, H, W]`` in ``[-1, 1]`` (for example the diffusion model's outputs).
        geometry: the image geometry.
        spec: the maze (goal bounds and walls, for validity).
        max_blobs: more components than this -> ``SEVERAL_MARKERS``.
        min_blob_pixels: components with fewer pixels are ignored.
        marker_size: side of the drawn marker in world units, used only for markers that touch
            the image border; ``None`` disables that correction.
        max_iters: bound on label-propagation rounds (default ``H + W``).

    Returns:
        ``(goals, valid, status)``: world ``(x, y)`` ``[..., 2]`` float32 (NaN when there is no
        usable marker; the read position when it is out of bounds or in a wall), bool ``[...]``
        (status is ``OK``) and int64 ``[...]`` :class:`MarkerStatus` codes.
    """
    _check_image(images, geometry)
    if max_blobs < 1 or min_blob_pixels < 1:
        raise ValueError(f"need max_blobs >= 1 and min_blob_pixels >= 1, got {max_blobs!r}, {min_blob_pixels!r}")
    batch = images.shape[:-3]
    H, W = geometry.shape
    imgs = images.detach().reshape(-1, 3, H, W).to(torch.float32)
    B = imgs.shape[0]
    dev = imgs.device
    value = imgs.amax(dim=1)  # [B, H, W]
    core = value < MARKER_THRESHOLD
    labels = _components(core, H + W if max_iters is None else int(max_iters))

    sizes = torch.zeros(B, H * W + 1, device=dev).scatter_add_(1, labels.reshape(B, -1), core.reshape(B, -1).float())
    sizes[:, 0] = 0
    n_blobs = (sizes >= min_blob_pixels).sum(1)
    best = sizes.argmax(1)  # label of the largest component
    blob = (labels == best[:, None, None]) & core & (n_blobs > 0)[:, None, None]
    region = _max3x3(blob.to(torch.int32)) > 0
    w = ((1.0 - value) / 2).clamp(0, 1) * region  # darkness = covered fraction
    mass = w.sum((-2, -1)).clamp_min(1e-12)
    r_prof, c_prof = w.sum(-1), w.sum(-2)  # [B, H], [B, W]
    r_idx = torch.arange(H, device=dev, dtype=torch.float32) + 0.5
    c_idx = torch.arange(W, device=dev, dtype=torch.float32) + 0.5
    row = (r_prof * r_idx).sum(-1) / mass
    col = (c_prof * c_idx).sum(-1) / mass
    size_px = None if marker_size is None else marker_size / geometry.pixel_size
    # coverage profiles along each axis: normalised so that a fully covered line reads 1
    r_cov = w.amax(-1)  # [B, H]
    c_cov = w.amax(-2)  # [B, W]
    row = _edge_centre(r_cov, row, size_px)
    col = _edge_centre(c_cov, col, size_px)
    goals = geometry.pixel_to_coord(torch.stack((row, col), -1))

    status = torch.full((B,), int(MarkerStatus.OK), dtype=torch.int64, device=dev)
    g_np = goals.cpu().double().numpy()
    in_bounds = torch.as_tensor(spec.in_bounds(g_np), device=dev)
    free = torch.as_tensor(spec.is_free(g_np), device=dev)
    status = torch.where(~free, int(MarkerStatus.IN_WALL), status)
    status = torch.where(~in_bounds, int(MarkerStatus.OUT_OF_BOUNDS), status)
    status = torch.where(n_blobs > max_blobs, int(MarkerStatus.SEVERAL_MARKERS), status)
    status = torch.where(n_blobs == 0, int(MarkerStatus.NO_MARKER), status)
    no_read = (status == MarkerStatus.NO_MARKER) | (status == MarkerStatus.SEVERAL_MARKERS)
    goals = torch.where(no_read[:, None], float("nan"), goals)
    valid = status == MarkerStatus.OK
    return goals.reshape(*batch, 2), valid.reshape(batch), status.reshape(batch)
