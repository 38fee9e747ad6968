"""Cost of the whole-run checkpoint (issue 7): size and write/read time of the replay buffers.

    python benchmarks/checkpoint.py

The checkpoint holds the filled part of both replay buffers (HER and AIM); this measures what
that costs at the budgets of the three mazes, against the alternative of rebuilding the buffer
on resume (re-collecting the same transitions at the measured training speed).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from pidcrl.agent import make_her_replay_buffer
from pidcrl.checkpoint import load_checkpoint, save_checkpoint
from pidcrl.mazes import get_maze
from pidcrl.train import _buffer_state, _load_buffer_state
from pidcrl.hardware import describe


def transitions(n: int) -> TensorDict:
    f = lambda *s: torch.randn(n, *s)  # noqa: E731
    b = lambda: torch.zeros(n, 1, dtype=torch.bool)  # noqa: E731
    return TensorDict({"observation": f(6), "achieved_goal": f(2), "desired_goal": f(2), "action": f(2),
                       "next": {"observation": f(6), "achieved_goal": f(2), "desired_goal": f(2), "reward": f(1),
                                "done": b(), "terminated": b(), "truncated": b(), "is_success": b()}}, [n])


def main() -> None:
    print(describe())  # every figure below is of this CPU
    spec = get_maze("PointUMaze")
    print("| steps in the buffer | checkpoint size | write | read + restore |")
    print("|---|---|---|---|")
    for n in (40_000, 300_000, 600_000):
        rb = make_her_replay_buffer(spec, capacity=max(n, 500_000))
        rb.extend(transitions(n))
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "checkpoint.pt"
            t0 = time.perf_counter()
            save_checkpoint(path, {"replay": _buffer_state(rb)})
            write = time.perf_counter() - t0
            t0 = time.perf_counter()
            fresh = make_her_replay_buffer(spec, capacity=max(n, 500_000))
            _load_buffer_state(fresh, load_checkpoint(path)["replay"])
            read = time.perf_counter() - t0
            size = os.path.getsize(path) / 2**20
        print(f"| {n:,} | {size:.1f} MiB | {write:.2f} s | {read:.2f} s |")


if __name__ == "__main__":
    main()
