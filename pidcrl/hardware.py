"""What the CPU can do, for the choices that depend on it (bf16) and for every printed figure."""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

__all__ = ["cpu_model", "cpu_has_bf16", "code_commit", "describe", "machine_record", "resolve_device", "check_device",
           "bf16_native", "autocast_bf16"]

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


@functools.cache
def code_commit() -> dict:
    """The code pidcrl runs: ``{"pidcrl_commit": ..., "pidcrl_modified": ...}``, the git commit of
    the checkout pidcrl is imported from and whether its ``pidcrl/`` or ``recipes/`` differ from
    that commit (both ``None`` outside a git checkout).

    The first call fixes the answer for the process: :func:`pidcrl.train.train` calls it when a
    run starts, so a run records the commit of the code it loaded, not that of a checkout that
    moved on while it trained.
    """
    import subprocess

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent,
                                 capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    # only pidcrl's own checkout: an installed copy inside another project's repository is not one
    top = git("rev-parse", "--show-toplevel")
    commit = git("rev-parse", "HEAD") if top and Path(top).resolve() / "pidcrl" == Path(__file__).resolve().parent else None
    if not commit:
        return {"pidcrl_commit": None, "pidcrl_modified": None}
    # --no-optional-locks: no index refresh, so a git command of the user's at the same moment
    # never meets this one's index.lock
    changes = git("--no-optional-locks", "status", "--porcelain", "--untracked-files=no", "--", ":/pidcrl",
                  ":/recipes")
    return {"pidcrl_commit": commit, "pidcrl_modified": None if changes is None else bool(changes)}


def machine_record() -> dict:
    """Where a result was measured, for the files that keep it (a run's ``summary.json``): CPU
    model, cores, whether bf16 is native, the torch version and the code (:func:`code_commit`:
    pidcrl's git commit and whether its code was modified, ``None`` outside a checkout)."""
    import torch

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "bf16_native": cpu_has_bf16(),
            "torch": torch.__version__, **code_commit()}


def check_device(name: str, key: str = "device") -> None:
    """Checks a device setting (``auto``, ``cpu``, ``cuda`` or ``cuda:N``) without needing the
    device; raises :class:`pidcrl.overrides.ConfigError` naming the fix."""
    from pidcrl.overrides import ConfigError

    base, _, index = str(name).partition(":")
    if base not in ("auto", "cpu", "cuda") or (index and (base != "cuda" or not index.isdigit())):
        raise ConfigError(f"{key} must be auto, cpu, cuda or cuda:N, got {name!r}; set {key}=auto")


def resolve_device(name: str, key: str = "device"):
    """The ``torch.device`` of a device setting: ``auto`` is CUDA when torch sees a GPU, else the
    CPU. Asking for CUDA where there is none is refused with the fix.

    Raises:
        ConfigError: a bad name, or ``cuda`` on a machine (or torch build) without CUDA.
    """
    import torch

    from pidcrl.overrides import ConfigError

    check_device(name, key)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"{key}={name} but torch sees no GPU (torch {torch.__version__}"
                              f"{', a CPU build' if torch.version.cuda is None else ''}); set {key}=cpu or auto")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"{key}={name} but torch sees {torch.cuda.device_count()} GPU(s); set {key}=cuda:0")
    return device


def bf16_native(device) -> bool:
    """Whether ``device`` computes bf16 natively: the CPU's AMX/AVX512-BF16 flags, or the GPU's
    own support (``torch.cuda.is_bf16_supported``)."""
    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return cpu_has_bf16()


def autocast_bf16(device, enabled: bool = True):
    """bf16 autocast on ``device``'s own type (``torch.autocast("cpu" | "cuda")``), or a no-op
    context when not ``enabled``."""
    import contextlib

    import torch

    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def describe() -> str:
    """One line for the head of every benchmark: CPU model, cores, whether bf16 is native."""
    flags = set(_cpuinfo().split())
    native = [f for f in _BF16_FLAGS if f in flags]
    import torch

    return (f"CPU: {cpu_model()}, {os.cpu_count()} cores, native bf16: "
            f"{'yes (' + ', '.join(native) + ')' if native else 'no (bf16 is emulated, slower than fp32)'}; "
            f"torch {torch.__version__}")
