"""The one place a device name becomes a ``torch.device``: CPU, CUDA (when torch sees a GPU)
or MPS; anything else (``meta``, ``xla``, a typo) is refused in one line before any work."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

from mepfrnn.errors import MepfrnnError

SUPPORTED = ("cpu", "cuda", "mps")


def resolve_device(name: str) -> torch.device:
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise MepfrnnError(f"unknown torch device '{name}' (use cpu, cuda or mps)") from None
    if device.type not in SUPPORTED:
        raise MepfrnnError(f"device '{name}' cannot run the filters (use cpu, cuda or mps)")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise MepfrnnError(f"device '{name}' is not available (torch sees no CUDA GPU)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise MepfrnnError(f"device '{name}' does not exist")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise MepfrnnError(f"device '{name}' is not available")
    return device


def machine_name() -> str:
    """The CPU model and core count, e.g. 'AMD EPYC, 2 cores', written beside each epoch of a
    training run: CPU-minute budgets resumed on another machine buy different amounts of work,
    and the log says which minutes ran where."""
    name = ""
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name or platform.processor() or platform.machine()}, {os.cpu_count()} cores"
