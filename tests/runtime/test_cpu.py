import platform

import pytest

from cvmrdesc import cpu


@pytest.mark.parametrize(
    ("machine", "flags", "saturates"),
    [
        ("x86_64", {"avx2", "fma"}, True),  # AVX2 alone: vpmaddubsw's 16-bit sums clip
        ("x86_64", {"avx2", "avx512f", "avx512bw"}, True),  # AVX-512 without VNNI: the same
        ("x86_64", {"avx2", "avx512f", "avx512_vnni"}, False),
        ("AMD64", {"avx2", "avx_vnni"}, False),  # AVX-VNNI (Alder Lake and later)
        ("x86_64", set(), True),  # flags unknown: assume the worst
        ("aarch64", set(), False),
        ("arm64", set(), False),
    ],
)
def test_int8_saturates_on_x86_without_vnni(monkeypatch, machine, flags, saturates):
    monkeypatch.setattr(platform, "machine", lambda: machine)
    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(flags))
    assert cpu.int8_saturates() is saturates


@pytest.mark.parametrize(
    ("flags", "bf16"),
    [
        ({"avx2", "avx512f", "avx512_vnni"}, False),
        ({"avx512f", "avx512_bf16"}, True),
        ({"amx_bf16"}, True),
        (set(), False),
    ],
)
def test_bf16_needs_avx512_bf16_or_amx(monkeypatch, flags, bf16):
    monkeypatch.setattr(cpu, "cpu_flags", lambda: frozenset(flags))
    assert cpu.has_bf16() is bf16


def test_cpu_flags_are_read_from_proc_cpuinfo():
    flags = cpu.cpu_flags()
    assert isinstance(flags, frozenset)
    if platform.system() == "Linux" and platform.machine() == "x86_64":
        assert "sse2" in flags  # every x86-64 CPU has it
