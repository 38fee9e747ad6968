"""TorchRL transform: Palette inpainting of trajectory heatmaps into ``k`` candidate goals."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from pidcrl.image import MarkerStatus
from pidcrl.mazes import MazeSpec, get_maze
from pidcrl.palette.model import Palette, PaletteCheckpointError, SamplerConfig, check_sampler, load_palette
from pidcrl.transforms.heatmap import StatelessTransform

__all__ = ["PaletteInpainting"]


class PaletteInpainting(StatelessTransform):
    """Heatmap (no goal marker) -> ``k`` masks -> ``k`` inpainted images in one batch -> ``k``
    candidate goals with validity flags (paper Algorithm 1, lines 9-12).

    Reads ``in_key`` ``[..., 3, H, W]`` and writes ``candidate_goals`` ``[..., k, 2]`` (NaN
    when unreadable), ``candidate_valid`` ``[..., k]`` (exactly one marker, in bounds, in free
    space) and ``candidate_status`` ``[..., k]`` (:class:`~pidcrl.image.MarkerStatus`), plus the
    inpainted images under ``images_key`` when it is given. Works on a replay buffer or a direct
    call (the curriculum calls it on finished episodes' heatmaps) and on an env (then it runs at
    every step: costly, meant for inspection).

    The model is loaded once, at construction.

    Args:
        palette: a :class:`~pidcrl.palette.Palette` or the path of its checkpoint.
        spec: the env's maze; a model trained for another maze (or layout) is refused.
        k: candidates per heatmap.
        in_key: the heatmap entry (draw it with :meth:`heatmap_geometry`, the model's geometry).
        out_keys: (goals, valid, status) entries.
        images_key: if given, the ``[..., k, 3, H, W]`` inpainted images are written there.
        sampling: sampler override (default: the one stored with the model).
        seed: seed of the transform's generator (masks and initial noise).

    Raises:
        PaletteCheckpointError: missing, unreadable or mismatched checkpoint.
        ConfigError: a ``sampling`` override the model cannot run (more steps than its timesteps,
            an unknown sampler).
    """

    def __init__(
        self,
        palette: Palette | str | Path,
        *,
        spec: MazeSpec | str | None = None,
        k: int = 8,
        in_key: NestedKey = "heatmap",
        out_keys: tuple[NestedKey, NestedKey, NestedKey] = ("candidate_goals", "candidate_valid", "candidate_status"),
        images_key: NestedKey | None = None,
        sampling: SamplerConfig | None = None,
        seed: int | None = None,
    ):
        if int(k) < 1:
            raise ValueError(f"k must be >= 1 (candidates per heatmap), got {k!r}")
        out_keys = list(out_keys)
        if len(out_keys) != 3:
            raise ValueError(f"out_keys must name (goals, valid, status), got {out_keys!r}")
        super().__init__(in_keys=[in_key], out_keys=out_keys + ([images_key] if images_key is not None else []))
        self.palette = palette if isinstance(palette, Palette) else load_palette(palette)
        if spec is not None:
            self.palette.check_compatible(get_maze(spec))
        if sampling is not None:
            check_sampler(sampling, self.palette.schedule.num_timesteps)  # now, not at the first call
        self.k = int(k)
        self.images_key = images_key
        self.sampling = sampling
        self.seed = torch.Generator().seed() if seed is None else int(seed)
        # masks and sampling noise are drawn where the model is (on the CPU: today's generator)
        self.generator = torch.Generator(device=self.palette.device).manual_seed(self.seed)

    @property
    def geometry(self):
        """The image geometry the model works in (heatmaps must be drawn with it)."""
        return self.palette.geometry

    def _propose(self, heatmaps: torch.Tensor) -> dict[str, torch.Tensor]:
        H, W = self.geometry.shape
        if heatmaps.ndim < 3 or tuple(heatmaps.shape[-3:]) != (3, H, W):
            raise PaletteCheckpointError(
                f"{self.in_keys[0]!r} has shape {tuple(heatmaps.shape)}, the Palette model works on [..., 3, {H}, {W}] "
                f"images of {self.palette.spec.name}: build the TrajectoryHeatmap with PaletteInpainting.geometry")
        batch = heatmaps.shape[:-3]
        out = self.palette.propose(heatmaps.reshape(-1, 3, H, W), k=self.k, generator=self.generator,
                                   sampling=self.sampling)
        # back where the stream's tensors are (a no-op when the model is on their device)
        return {key: v.reshape(*batch, *v.shape[1:]).to(heatmaps.device) for key, v in out.items()}

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        heatmaps = self._input(next_tensordict)  # (put a TrajectoryHeatmap before this transform)
        if heatmaps is None:
            return next_tensordict
        out = self._propose(heatmaps.to(torch.float32))
        g, v, s = self.out_keys[:3]
        next_tensordict.set(g, out["goals"])
        next_tensordict.set(v, out["valid"])
        next_tensordict.set(s, out["status"])
        if self.images_key is not None:
            next_tensordict.set(self.images_key, out["images"])
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        src = observation_spec[self.in_keys[0]]
        batch, dev = (*src.shape[:-3], self.k), src.device
        g, v, s = self.out_keys[:3]
        observation_spec[g] = Unbounded(shape=(*batch, 2), dtype=torch.float32, device=dev)
        observation_spec[v] = Categorical(n=2, shape=batch, dtype=torch.bool, device=dev)
        observation_spec[s] = Bounded(low=0, high=max(MarkerStatus), shape=batch, dtype=torch.int64, device=dev)
        if self.images_key is not None:
            observation_spec[self.images_key] = Bounded(low=-1.0, high=1.0, shape=(*batch, *src.shape[-3:]),
                                                        dtype=torch.float32, device=dev)
        return observation_spec

    def __repr__(self) -> str:
        s = self.sampling or self.palette.config.sampling
        g = self.geometry
        return (f"{type(self).__name__}(maze={self.palette.spec.name}, k={self.k}, image={g.height}x{g.width}, "
                f"sampler={s.sampler}, steps={s.steps})")
