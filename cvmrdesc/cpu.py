"""What this CPU can do, as the operating system reports it: whether its fused int8 kernels saturate, whether it
has bfloat16 dot products, and the flags printed beside every speed figure. A leaf module: no onnxruntime, no OpenCV."""

from __future__ import annotations

import functools
import platform
from pathlib import Path

X86_MACHINES = frozenset({"x86_64", "amd64", "i386", "i686", "x86"})
VNNI_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags from /proc/cpuinfo (Linux); empty where there is no such file."""
    info = Path("/proc/cpuinfo")
    if not info.exists():
        return frozenset()
    flags = next((line for line in info.read_text().splitlines() if line.startswith("flags")), "flags:")
    return frozenset(flags.split(":", 1)[1].split())


def int8_saturates() -> bool:
    """Whether onnxruntime's fused uint8 x int8 convolutions can saturate here (the runtime then runs int8
    models unfused, :func:`cvmrdesc.runtime.unfused_int8`).

    On x86 CPUs without VNNI (AVX2, or AVX-512 without VNNI) they add pairs of products in 16 bits
    (``vpmaddubsw``), which clips. The shipped 0.5.0 int8 model was then 27% of a descriptor's length off
    fp32 at worst and 3.6% on average (1,000 SIFT keypoints of scikit-image's astronaut, a 2-core AMD EPYC
    with AVX2), and a freshly quantized one 0.43 off on the export check.
    An x86 CPU whose flags cannot be read counts as one that saturates; other architectures do not.
    """
    return platform.machine().lower() in X86_MACHINES and not cpu_flags() & VNNI_FLAGS


def has_bf16() -> bool:
    """Whether the CPU has bfloat16 dot products (AVX-512 BF16 or AMX), which make torch's bfloat16 training pay
    (``python -m train train --bf16``: 1.65-2.3x faster steps on a 2-core AVX-512 BF16 EPYC)."""
    return bool(cpu_flags() & BF16_FLAGS)
