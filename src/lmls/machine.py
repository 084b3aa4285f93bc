"""The machine a run happened on, for results JSON: CPU model, the instruction sets that decide
which kernels run, cores and threads, and the library versions.

    from lmls.machine import describe
    record = {"benchmark": "...", "machine": describe(), ...}

`lmls bench` and every script under benchmarks/ record it.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

# The flags that change which oneDNN/MKL kernels torch picks on x86.
FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def cpuinfo(path: Path = Path("/proc/cpuinfo")) -> tuple[str, set[str]]:
    """The CPU's model name and its first core's flags (platform.processor() is often empty on Linux)."""
    model, flags = platform.processor() or platform.machine(), set()
    for line in path.read_text().splitlines() if path.is_file() else []:
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    return model, flags


def describe() -> dict[str, object]:
    """CPU model and flags, logical CPUs, torch's thread count and versions."""
    import torch

    model, flags = cpuinfo()
    return {
        "cpu": model,
        "flags": [flag for flag in FLAGS if flag in flags],
        "cpus": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
    }
