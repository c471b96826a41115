"""The one place a device name becomes a ``torch.device``: CPU, CUDA (when torch sees a GPU)
or MPS; anything else (``meta``, ``xla``, a typo) is refused in one line before any work."""

from __future__ import annotations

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
