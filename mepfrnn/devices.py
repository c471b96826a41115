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
    """The CPU model, core count and matmul instruction set, e.g. 'AMD EPYC, 2 cores, AVX2',
    written beside each epoch of a training run: CPU-minute budgets resumed on another machine
    buy different amounts of work (two 2-core AMD EPYCs of this project's sessions differ 3-4x
    per training epoch: AVX2 against AVX-512 BF16), and the log says which minutes ran where."""
    name, flags = cpu_info()
    label = f"{name or platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    isa = matmul_isa(flags)
    return f"{label}, {isa}" if isa else label


def cpu_info() -> tuple[str, set[str]]:
    """The first CPU's model name and flags from ``/proc/cpuinfo`` ('' and none where absent)."""
    name, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not name:
                name = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    return name, flags


def matmul_isa(flags: set[str]) -> str:
    """The widest matmul instruction set among a CPU's ``/proc/cpuinfo`` flags ('' if none
    known): AMX, AVX-512 BF16 (native bfloat16), AVX-512, AVX2."""
    for flag, isa in (
        ("amx_bf16", "AMX"),
        ("avx512_bf16", "AVX-512 BF16"),
        ("avx512f", "AVX-512"),
        ("avx2", "AVX2"),
    ):
        if flag in flags:
            return isa
    return ""
