"""TorchRL transforms for trajectory heatmaps, inpainting masks and marker recovery.

Thin wrappers over :mod:`pidcrl.image`; they work on an env (``TransformedEnv``, ``SerialEnv``,
``Compose``) and on a replay buffer (``rb.append_transform``).

* :class:`TrajectoryHeatmap` - on a buffer, a sampled ``[B, T]`` batch of episodes becomes a
  ``[B]`` batch with one heatmap per episode; on an env, a running per-env visit count is kept
  (reset with the ``"_reset"`` mask) and the current episode's heatmap is an observation.
* :class:`PathMask` - ``k`` path-based masks per heatmap.
* :class:`MarkerRecovery` - goal coordinates, validity and :class:`~pidcrl.image.MarkerStatus`
  read from images.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from pidcrl.geometry import PixelGeometry
from pidcrl.image import (
    MARKER_SIZE,
    MarkerStatus,
    counts_to_heatmap,
    draw_goal,
    draw_heatmap,
    make_masks,
    recover_markers,
    visit_counts,
)
from pidcrl.mazes import MazeSpec

__all__ = ["TrajectoryHeatmap", "PathMask", "MarkerRecovery", "StatelessTransform"]


def _strip_next(key: NestedKey) -> NestedKey:
    """``("next", k)`` -> ``k``: the env-side name of a key (env transforms see one step)."""
    if isinstance(key, tuple) and len(key) > 1 and key[0] == "next":
        return key[1:] if len(key) > 2 else key[1]
    return key


def _reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size, device) -> Tensor:
    """``[*batch]`` bool: which envs are reset (all of them when there is no ``"_reset"`` entry)."""
    reset = None if tensordict is None else tensordict.get("_reset", None)
    if reset is None:
        return torch.ones(batch_size, dtype=torch.bool, device=device)
    reset = reset.to(device)
    if reset.ndim > len(batch_size):
        reset = reset.flatten(len(batch_size), -1).any(-1)
    return reset.expand(batch_size)


class StatelessTransform(Transform):
    """Base of the transforms whose output depends on the current tensordict only: ``_call``
    does the work, and it runs the same way on env steps, at reset and on a replay buffer."""

    def _input(self, tensordict: TensorDictBase):
        """``in_keys[0]`` of ``tensordict``; ``None`` when missing and ``missing_tolerance`` is set."""
        value = tensordict.get(self.in_keys[0], None)
        if value is None and not self.missing_tolerance:
            raise KeyError(f"{type(self).__name__}: {self.in_keys[0]!r} not found in {tensordict}")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)


class TrajectoryHeatmap(Transform):
    """Trajectory heatmap of each episode (one ``[3, H, W]`` image in ``[-1, 1]`` per episode).

    On a replay buffer (``rb.append_transform(TrajectoryHeatmap(...))`` or a direct call), the
    input is a finished episode ``[T]`` or a batch of episodes ``[B, T]`` (time last); the
    output is a ``[]`` / ``[B]`` tensordict: the entries of each episode's last (valid) step
    plus ``out_key`` (``[3, H, W]`` / ``[B, 3, H, W]``). Subsequent transforms (for example
    :class:`PathMask`) then work per image.

    On an env (``TransformedEnv(env, TrajectoryHeatmap(...))``), the transform keeps a visit
    count image per env, zeroed for the envs named by the ``"_reset"`` mask at reset, and
    updated with ``in_key`` after every reset and step; ``out_key`` is then an observation
    holding the heatmap of the episode so far.

    Args:
        geometry: the image geometry (:meth:`PixelGeometry.from_maze`).
        in_key: agent positions ``(x, y)``. ``("next", k)`` is allowed: the env side reads ``k``.
        out_key: where the heatmap is written.
        goal_key: if given, that goal ``[..., 2]`` is drawn as the black marker (on a buffer:
            its value at the episode's last valid step).
        valid_key: optional ``[..., T]`` bool entry marking real (not padded) steps (buffer only).
        footprint: diameter, in world units, of the disc each visit stamps.
        goal_size: side of the goal marker in world units.
    """

    def __init__(
        self,
        geometry: PixelGeometry,
        *,
        in_key: NestedKey = "achieved_goal",
        out_key: NestedKey = "heatmap",
        goal_key: NestedKey | None = None,
        valid_key: NestedKey | None = None,
        footprint: float = 1.0,
        goal_size: float = MARKER_SIZE,
    ):
        if not isinstance(geometry, PixelGeometry):
            raise TypeError(f"geometry must be a PixelGeometry, got {type(geometry).__name__}")
        in_keys = [in_key] + ([goal_key] if goal_key is not None else [])
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        self.geometry = geometry
        self.in_key = in_key
        self.out_key = out_key
        self.goal_key = goal_key
        self.valid_key = valid_key
        self.footprint = float(footprint)
        self.goal_size = float(goal_size)
        self._counts: Tensor | None = None  # env mode: raw visit counts [*batch, 1, H, W]

    # ------------------------------------------------------------- images
    def _image(self, counts: Tensor, goal: Tensor | None) -> Tensor:
        img = counts_to_heatmap(counts, self.geometry, footprint=self.footprint)
        if goal is not None:
            img = draw_goal(img, goal, self.geometry, size=self.goal_size)
        return img

    def _goal(self, td: TensorDictBase) -> Tensor | None:
        if self.goal_key is None:
            return None
        return td.get(_strip_next(self.goal_key))

    # ------------------------------------------------------- replay buffer
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Episodes ``[..., T]`` -> one heatmap per episode in a ``[...]`` tensordict."""
        if tensordict.batch_dims < 1:
            raise ValueError(
                "TrajectoryHeatmap.forward needs episodes with a time dimension last ([T] or [B, T]), "
                f"got batch_size {tuple(tensordict.batch_size)}"
            )
        positions = tensordict.get(self.in_key)
        valid = None if self.valid_key is None else tensordict.get(self.valid_key).reshape(tensordict.batch_size)
        img = draw_heatmap(positions, self.geometry, footprint=self.footprint, valid=valid)
        T = tensordict.batch_size[-1]
        if valid is None:
            last = tensordict[..., T - 1]
        else:
            steps = torch.arange(T, device=valid.device)
            last_idx = torch.where(valid, steps, 0).amax(-1)  # [...]
            flat = tensordict.reshape(-1, T)
            last = flat[torch.arange(flat.shape[0], device=valid.device), last_idx.reshape(-1)]
            last = last.reshape(tensordict.batch_size[:-1])
        out = last
        if self.goal_key is not None:
            img = draw_goal(img, out.get(self.goal_key), self.geometry, size=self.goal_size)
        out.set(self.out_key, img)
        return out

    # ----------------------------------------------------------------- env
    def _accumulate(self, td: TensorDictBase, *, only: Tensor | None = None) -> None:
        pos = td.get(_strip_next(self.in_key))  # [*batch, 2]
        add = visit_counts(pos.unsqueeze(-2), self.geometry, valid=None if only is None else only[..., None])
        self._counts = self._counts + add

    def _write(self, td: TensorDictBase) -> TensorDictBase:
        td.set(_strip_next(self.out_key), self._image(self._counts, self._goal(td)))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        pos = tensordict_reset.get(_strip_next(self.in_key))
        shape = (*batch, 1, *self.geometry.shape)
        if self._counts is None or self._counts.shape != shape or self._counts.device != pos.device:
            self._counts = torch.zeros(shape, device=pos.device)
        reset = _reset_mask(tensordict, batch, pos.device)
        self._counts = torch.where(reset[..., None, None, None], 0.0, self._counts)
        self._accumulate(tensordict_reset, only=reset)
        return self._write(tensordict_reset)

    def _reset_on_native_autoreset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._counts is None:
            raise RuntimeError("TrajectoryHeatmap: the env must be reset before it is stepped")
        self._accumulate(next_tensordict)
        return self._write(next_tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError(
            "TrajectoryHeatmap is stateful on an env: it runs through env.reset/env.step; "
            "call it directly (forward) on finished episodes [T] or [B, T]"
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 3, *self.geometry.shape)
        observation_spec[_strip_next(self.out_key)] = Bounded(
            low=-1.0, high=1.0, shape=shape, dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def __repr__(self) -> str:
        g = self.geometry
        return (
            f"{type(self).__name__}(in_key={self.in_key!r}, out_key={self.out_key!r}, goal_key={self.goal_key!r}, "
            f"image={g.height}x{g.width}, pixel_size={g.pixel_size:g}, footprint={self.footprint:g})"
        )


class PathMask(Transform):
    """``k`` path-based inpainting masks per heatmap (:func:`pidcrl.image.make_masks`).

    Reads ``in_key`` ``[..., 3, H, W]`` and writes bool ``out_key`` ``[..., k, 1, H, W]``, on an
    env (at every reset and step) and on a replay buffer.

    Args:
        geometry: the image geometry.
        k: masks per heatmap.
        in_key: heatmap entry.
        out_key: mask entry.
        seed: seed of the transform's own ``torch.Generator`` (``None``: a random seed).
        **mask_kwargs: other keyword arguments of :func:`~pidcrl.image.make_masks`
            (``dilate``, ``random_fraction``, ``box_prob``, ``stroke_prob``, ...).
    """

    def __init__(
        self,
        geometry: PixelGeometry,
        *,
        k: int = 8,
        in_key: NestedKey = "heatmap",
        out_key: NestedKey = "mask",
        seed: int | None = None,
        **mask_kwargs,
    ):
        if int(k) < 1:
            raise ValueError(f"k must be >= 1, got {k!r}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.geometry = geometry
        self.k = int(k)
        self.mask_kwargs = dict(mask_kwargs)
        self.seed = torch.Generator().seed() if seed is None else int(seed)
        self._generator: torch.Generator | None = None
        # fail early on bad options (not on the first step)
        make_masks(torch.ones(3, *geometry.shape), geometry, k=1, generator=torch.Generator(), **self.mask_kwargs)

    def _gen(self, device: torch.device) -> torch.Generator:
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(self.seed)
        return self._generator

    def _apply_transform(self, heatmap: Tensor) -> Tensor:
        batch = heatmap.shape[:-3]
        flat = heatmap.reshape(-1, 3, *heatmap.shape[-2:])
        masks = make_masks(flat, self.geometry, k=self.k, generator=self._gen(flat.device), **self.mask_kwargs)
        return masks.reshape(*batch, *masks.shape[1:])

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            src = observation_spec[in_key]
            shape = (*src.shape[:-3], self.k, 1, *src.shape[-2:])
            observation_spec[out_key] = Binary(shape=shape, dtype=torch.bool, device=src.device)
        return observation_spec


class MarkerRecovery(StatelessTransform):
    """Goal coordinates read from the black marker of images (:func:`pidcrl.image.recover_markers`).

    Reads ``in_key`` ``[..., 3, H, W]`` and writes ``out_keys`` = (goals ``[..., 2]`` float32,
    NaN when unreadable; valid ``[...]`` bool; status ``[...]`` int64
    :class:`~pidcrl.image.MarkerStatus`), on an env and on a replay buffer.

    Args:
        geometry: the image geometry.
        spec: the maze (bounds and walls decide validity).
        in_key: image entry (for example the diffusion model's denoised images ``[k, 3, H, W]``).
        out_keys: the three output entries.
        **recover_kwargs: other keyword arguments of :func:`~pidcrl.image.recover_markers`
            (``max_blobs``, ``min_blob_pixels``, ``marker_size``).
    """

    def __init__(
        self,
        geometry: PixelGeometry,
        spec: MazeSpec,
        *,
        in_key: NestedKey = "heatmap",
        out_keys: tuple[NestedKey, NestedKey, NestedKey] = ("candidate_goals", "candidate_valid", "candidate_status"),
        **recover_kwargs,
    ):
        out_keys = list(out_keys)
        if len(out_keys) != 3:
            raise ValueError(f"out_keys must name (goals, valid, status), got {out_keys!r}")
        super().__init__(in_keys=[in_key], out_keys=out_keys)
        self.geometry = geometry
        self.spec = spec
        self.recover_kwargs = dict(recover_kwargs)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        images = self._input(next_tensordict)
        if images is None:
            return next_tensordict
        goals, valid, status = recover_markers(images, self.geometry, self.spec, **self.recover_kwargs)
        for key, value in zip(self.out_keys, (goals, valid, status), strict=True):
            next_tensordict.set(key, value)
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        src = observation_spec[self.in_keys[0]]
        batch, dev = src.shape[:-3], src.device
        g, v, s = self.out_keys
        observation_spec[g] = Unbounded(shape=(*batch, 2), dtype=torch.float32, device=dev)
        observation_spec[v] = Categorical(n=2, shape=batch, dtype=torch.bool, device=dev)
        observation_spec[s] = Bounded(
            low=0, high=max(MarkerStatus), shape=batch, dtype=torch.int64, device=dev
        )
        return observation_spec
