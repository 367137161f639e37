"""The machine a benchmark ran on: CPU model and the instruction sets that decide inference speed."""

from __future__ import annotations

import platform
from pathlib import Path

from cvmrdesc.cpu import cpu_flags

FLAGS = ("avx2", "avx512f", "avx_vnni", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


def cpu_description() -> str:
    """e.g. ``Intel(R) Xeon(R) Processor, 2 cores (avx2, avx512f, avx512_vnni, amx_tile)``."""
    info = Path("/proc/cpuinfo")
    if not info.exists():
        return platform.processor() or platform.machine()
    lines = info.read_text().splitlines()
    model = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "?")
    cores = sum(line.startswith("processor") for line in lines)
    return f"{model}, {cores} cores ({', '.join(f for f in FLAGS if f in cpu_flags()) or 'no AVX2'})"
