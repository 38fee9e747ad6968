"""What the CPU can do, for the choices that depend on it (bf16) and for every printed figure."""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

__all__ = ["cpu_model", "cpu_has_bf16", "describe"]

_BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@functools.cache
def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown CPU"


@functools.cache
def cpu_has_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AMX or AVX512-BF16, read from ``/proc/cpuinfo``);
    elsewhere bf16 autocast is emulated and slower than fp32."""
    flags = set(_cpuinfo().split())
    return any(f in flags for f in _BF16_FLAGS)


def describe() -> str:
    """One line for the head of every benchmark: CPU model, cores, whether bf16 is native."""
    flags = set(_cpuinfo().split())
    native = [f for f in _BF16_FLAGS if f in flags]
    import torch

    return (f"CPU: {cpu_model()}, {os.cpu_count()} cores, native bf16: "
            f"{'yes (' + ', '.join(native) + ')' if native else 'no (bf16 is emulated, slower than fp32)'}; "
            f"torch {torch.__version__}")
