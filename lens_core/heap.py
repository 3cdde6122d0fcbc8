"""Keep torch's large CPU buffers in the process heap instead of fresh `mmap`s.

glibc serves every allocation above its mmap threshold (128 KiB at first, adapting up to 32 MiB) with a new
`mmap` and returns it with `munmap` when freed. Rendering a view on the CPU allocates and frees buffers of
megabytes per forward pass, so each pass page-faults its buffers in again and the kernel zeroes them: a sixth of
a render worker's CPU time went to the kernel (`bench/results/render_chunk.json`), and two workers on one machine
shared the memory bandwidth that zeroing takes. Raising both thresholds keeps freed buffers in the heap for the
next pass.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from dataclasses import dataclass

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3


@dataclass(frozen=True)
class HeapConfig:
    """glibc `mallopt` thresholds for a process that reuses large buffers."""

    mmap_threshold_bytes: int = 32 << 20
    """Allocations at least this large get their own `mmap`; glibc's ceiling (HEAP_MAX_SIZE / 2 on 64-bit)."""
    trim_threshold_bytes: int = 1 << 30
    """Free memory at the top of the heap kept for reuse before glibc gives it back to the kernel."""


def keep_buffers_in_heap(config: HeapConfig = HeapConfig()) -> bool:
    """Apply `config` to this process's glibc allocator; False where the C library is not glibc (or refuses)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    libc = ctypes.CDLL(name)
    if not hasattr(libc, "mallopt") or not hasattr(libc, "gnu_get_libc_version"):
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, config.mmap_threshold_bytes)) and bool(
        libc.mallopt(M_TRIM_THRESHOLD, config.trim_threshold_bytes))
