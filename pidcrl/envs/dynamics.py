"""Kinematic point dynamics with the reference's wall reflection, batched in numpy.

The point has a heading: ``heading += a[1]``, then it moves ``a[0]`` along the heading. A move
that crosses an inflated wall face (see :meth:`pidcrl.mazes.MazeSpec.wall_segments`) is
reflected: with ``c`` the crossing nearest to the old position and ``r`` the mirror image of
the new position across that face, the point ends at ``c + 0.8 (r - c)``; if that move crosses
a face again, the point stays where it was. The heading is not changed by a collision.
"""

from __future__ import annotations

import numpy as np

__all__ = ["wrap_angle", "first_crossing", "point_step"]

BOUNCE = 0.8
_EPS = 1e-12


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wraps angles into ``[-pi, pi)``."""
    return (theta + np.pi) % (2 * np.pi) - np.pi


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def first_crossing(p: np.ndarray, q: np.ndarray, segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest crossing of moves ``p -> q`` (``[B, 2]``) with ``segments`` (``[S, 2, 2]``).

    Returns:
        ``(t, index)``: the fraction of the move at the first crossing (``inf`` when the move
        crosses nothing) and the index of the crossed segment, both of shape ``[B]``.
    """
    a, b = segments[:, 0], segments[:, 1]  # [S, 2]
    d = (q - p)[:, None, :]  # [B, 1, 2]
    e = (b - a)[None]  # [1, S, 2]
    w = a[None] - p[:, None, :]  # [B, S, 2]
    den = _cross(d, e)  # [B, S]
    ok = np.abs(den) > _EPS
    safe = np.where(ok, den, 1.0)
    t = _cross(w, e) / safe
    u = _cross(w, d) / safe
    hit = ok & (t >= 0.0) & (t <= 1.0) & (u >= 0.0) & (u <= 1.0)
    t = np.where(hit, t, np.inf)
    idx = np.argmin(t, axis=1)
    return t[np.arange(len(t)), idx], idx


def point_step(
    pos: np.ndarray, heading: np.ndarray, action: np.ndarray, segments: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One step of the point for a batch: ``pos`` ``[B, 2]``, ``heading`` ``[B]``, ``action`` ``[B, 2]``.

    Actions are clipped to ``[-1, 1]``. Returns the new ``(pos, heading)``.
    """
    a = np.clip(action, -1.0, 1.0)
    heading = wrap_angle(heading + a[:, 1])
    q = pos + a[:, :1] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    if len(segments) == 0:
        return q, heading
    t, idx = first_crossing(pos, q, segments)
    hit = np.isfinite(t)
    if not hit.any():
        return q, heading
    new = q.copy()
    p_h, q_h = pos[hit], q[hit]
    seg = segments[idx[hit]]
    c = p_h + t[hit, None] * (q_h - p_h)
    tangent = seg[:, 1] - seg[:, 0]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    r = q_h - 2.0 * np.sum((q_h - seg[:, 0]) * normal, axis=-1, keepdims=True) * normal
    bounced = c + BOUNCE * (r - c)
    t2, _ = first_crossing(p_h, bounced, segments)
    new[hit] = np.where(np.isfinite(t2)[:, None], p_h, bounced)
    return new, heading
