"""glibc's malloc thresholds, raised so that a training step reuses its big buffers instead of mapping fresh pages.

glibc serves an allocation above its mmap threshold (dynamic, at most 32 MiB) with a fresh `mmap` and returns it to
the kernel on `free`, and it trims the heap's free top above its trim threshold. A tensor of that size made in every
step (BC's first-layer weight gradient on the bench's features is 16384 x 512 floats, 33.5 MiB) then costs a page
fault per 4 KiB page each step (`benchmarks/bench_malloc.py` measures it). Raising both thresholds keeps such
buffers in the heap for the next step. The arithmetic is unchanged (torch aligns every buffer to 64 bytes either
way); the price is that up to the trim threshold of freed memory stays with the process.
"""

from __future__ import annotations

import ctypes
import logging
import os

__all__ = ["MMAP_THRESHOLD", "OPT_OUT", "TRIM_THRESHOLD", "keep_large_buffers"]

log = logging.getLogger(__name__)

MMAP_THRESHOLD = 256 << 20
"""Allocations below this come from the heap (glibc's default is dynamic, 128 KiB to 32 MiB)."""
TRIM_THRESHOLD = 512 << 20
"""Free memory at the heap's top beyond this goes back to the kernel (glibc's default: 128 KiB, dynamic)."""
OPT_OUT = "LMLS_MALLOC"
"""Set this environment variable to `system` to keep glibc's own thresholds."""

_M_TRIM_THRESHOLD = -1  # mallopt parameter numbers, from glibc's malloc.h
_M_MMAP_THRESHOLD = -3
_GLIBC_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def keep_large_buffers(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Raises glibc's mmap and trim thresholds for this process; returns whether it did.

    It does nothing, and returns False, where the C library is not glibc, where `LMLS_MALLOC=system`, or where the
    user has set either threshold through glibc's own environment variables (theirs win). Where it does, it also
    sets those variables, so that processes started from this one (spawned rollout and training workers) begin
    with the same thresholds.
    """
    for field, value in (("mmap_threshold", mmap_threshold), ("trim_threshold", trim_threshold)):
        if not 0 < value < 1 << 31:
            raise ValueError(f"keep_large_buffers: {field}={value} must be between 1 and 2**31 - 1 bytes (a C int)")
    if os.environ.get(OPT_OUT, "") == "system":
        return False
    if any(name in os.environ for name in _GLIBC_VARIABLES):
        return False
    try:  # the symbols already loaded into this process, the C library's among them (no search for its file)
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError, TypeError):  # no such symbol (not glibc), or no dlopen(NULL) (Windows)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    applied = mallopt(_M_MMAP_THRESHOLD, mmap_threshold) == 1 and mallopt(_M_TRIM_THRESHOLD, trim_threshold) == 1
    if not applied:
        log.debug("mallopt refused the thresholds (%d, %d); glibc's own stay", mmap_threshold, trim_threshold)
        return False
    os.environ.update(dict(zip(_GLIBC_VARIABLES, (str(mmap_threshold), str(trim_threshold)), strict=True)))
    return True
