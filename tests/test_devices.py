"""The machine label written beside each training epoch tells the machines apart."""

from __future__ import annotations

from pathlib import Path

import pytest

from mepfrnn.devices import cpu_info, machine_name, matmul_isa


@pytest.mark.parametrize(
    ("flags", "isa"),
    [
        ("fpu avx2 avx512f avx512_bf16 amx_tile amx_bf16", "AMX"),
        ("fpu avx2 avx512f avx512_bf16", "AVX-512 BF16"),
        ("fpu avx2 avx512f", "AVX-512"),
        ("fpu sse4_2 avx2", "AVX2"),
        ("fpu sse4_2", ""),
    ],
)
def test_the_widest_matmul_instruction_set_is_named(flags: str, isa: str) -> None:
    assert matmul_isa(set(flags.split())) == isa


def test_the_machine_label_names_this_cpus_instruction_set() -> None:
    if not Path("/proc/cpuinfo").exists():
        pytest.skip("no /proc/cpuinfo")
    label = machine_name()
    assert label.split(", ")[1].endswith("cores")
    isa = matmul_isa(cpu_info()[1])
    assert label.endswith(f", {isa}") if isa else label.endswith("cores")
