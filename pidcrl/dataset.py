"""The trajectory dataset a teacher run records (input of Palette training).

On disk, a dataset is a folder with

* ``meta.json``: ``schema_version``, maze, seed, horizon and the record layout;
* ``episodes.bin``: fixed-size little-endian records appended one episode at a time, each
  flushed and fsynced. A record holds the episode's index, the env step at its end, the env
  copy, its curriculum goal, the next episode's goal and its achieved positions
  ``[horizon + 1, 2]`` (start state first).

Appending is the only write, so a run killed mid-write leaves every complete record readable;
:func:`load_trajectories` ignores a trailing partial record. Images are not stored: they are
drawn from positions when needed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

__all__ = ["SCHEMA_VERSION", "TrajectoryRecorder", "load_trajectories", "DatasetError"]

SCHEMA_VERSION = 1


class DatasetError(ValueError):
    """A missing dataset or one with another schema; the message names the fix."""


def _record_dtype(horizon: int) -> np.dtype:
    return np.dtype([
        ("episode", "<i8"), ("step", "<i8"), ("env", "<i4"),
        ("goal", "<f4", (2,)), ("next_goal", "<f4", (2,)), ("positions", "<f4", (horizon + 1, 2)),
    ])


class TrajectoryRecorder:
    """Appends finished episodes to a dataset folder.

    Args:
        path: the dataset folder (created; an existing dataset of the same maze, seed and
            horizon is appended to).

    Keyword Args:
        maze: maze name.
        seed: the run's seed.
        horizon: episode length (records are fixed-size).
    """

    def __init__(self, path: str | Path, *, maze: str, seed: int, horizon: int):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.meta = {"schema_version": SCHEMA_VERSION, "maze": maze, "seed": seed, "horizon": horizon,
                     "record": str(_record_dtype(horizon).descr)}
        meta_path = self.path / "meta.json"
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            if old != self.meta:
                raise DatasetError(f"{self.path} holds a dataset of another run ({old}); record into another folder")
        else:
            meta_path.write_text(json.dumps(self.meta, indent=2) + "\n")
        self.dtype = _record_dtype(horizon)
        self._file = open(self.path / "episodes.bin", "ab")
        size = self._file.tell()
        if size % self.dtype.itemsize:  # a partial record from an interrupted write: drop it
            self._file.truncate(size - size % self.dtype.itemsize)
            self._file.seek(0, os.SEEK_END)
        self.num_episodes = self._file.tell() // self.dtype.itemsize

    def truncate_after(self, step: int) -> None:
        """Drops the episodes recorded after env step ``step`` (used when a run resumes from the
        checkpoint at ``step``, so the dataset holds no episode twice)."""
        self._file.flush()
        raw = np.fromfile(self.path / "episodes.bin", dtype=self.dtype, count=self.num_episodes)
        keep = int(np.searchsorted(raw["step"], step, side="right"))
        if keep < self.num_episodes:
            self._file.truncate(keep * self.dtype.itemsize)
            self._file.seek(0, os.SEEK_END)
            self.num_episodes = keep

    def append(self, *, positions: torch.Tensor, goals: torch.Tensor, next_goals: torch.Tensor, step: int) -> None:
        """Appends a batch of episodes: positions ``[B, horizon + 1, 2]``, their curriculum goals
        ``[B, 2]`` and the next episodes' goals ``[B, 2]``; ``step`` is the env step at their end."""
        b = positions.shape[0]
        rec = np.zeros(b, dtype=self.dtype)
        rec["episode"] = np.arange(self.num_episodes, self.num_episodes + b)
        rec["step"] = step
        rec["env"] = np.arange(b)
        rec["goal"] = goals.detach().cpu().numpy()
        rec["next_goal"] = next_goals.detach().cpu().numpy()
        rec["positions"] = positions.detach().cpu().numpy()
        for one in rec:  # one record at a time: a kill leaves whole episodes
            self._file.write(one.tobytes())
            self._file.flush()
            os.fsync(self._file.fileno())
        self.num_episodes += b

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def load_trajectories(path: str | Path) -> TensorDict:
    """Loads a recorded dataset as a ``TensorDict`` of shape ``[num_episodes]`` with keys
    ``positions`` ``[N, horizon + 1, 2]``, ``goal``, ``next_goal``, ``episode``, ``step``,
    ``env``; the metadata (maze, seed, horizon) is in ``td["meta"]`` as non-tensor data.

    Raises:
        DatasetError: for a missing folder or a dataset written with another schema.
    """
    path = Path(path)
    meta_path = path / "meta.json"
    if not meta_path.is_file():
        raise DatasetError(f"{path} is not a pidcrl trajectory dataset (no meta.json); record one with an OUTPACE run")
    meta = json.loads(meta_path.read_text())
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"{path} has schema version {meta.get('schema_version')}, this pidcrl reads version "
                           f"{SCHEMA_VERSION}; re-record the dataset with this version")
    dtype = _record_dtype(int(meta["horizon"]))
    raw = (path / "episodes.bin").read_bytes() if (path / "episodes.bin").exists() else b""
    rec = np.frombuffer(raw[: len(raw) - len(raw) % dtype.itemsize], dtype=dtype)
    td = TensorDict({k: torch.from_numpy(rec[k].copy()) for k in dtype.names}, batch_size=[len(rec)])
    td.set_non_tensor("meta", meta)
    return td
