"""`lens_core.heap`: freed large buffers stay in the heap; the render chunk default per device."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from lens_core.nerf.view_renderer import default_chunk_rays

# In a fresh process: RSS (KiB, /proc/self/statm) before, while and after a 16 MiB buffer is allocated, touched
# and freed. 16 MiB = 4096 pages of 4 KiB, above glibc's first mmap threshold (128 KiB) and below the kept
# threshold (32 MiB). Modes: "default" (nothing applied), "kept" (lens_core.heap directly), "worker" (a worker
# process's configure_process with the LENS_* environment it is given).
PROBE = """
import ctypes, os, sys
from lens_core.heap import keep_buffers_in_heap
kept = keep_buffers_in_heap() if sys.argv[1] == "kept" else None
if sys.argv[1] == "worker":
    from workers.runtime import configure_process
    from workers.settings import WorkerSettings
    configure_process(WorkerSettings())
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
page_kib = os.sysconf("SC_PAGE_SIZE") // 1024
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * page_kib
before = rss()
buffer = libc.malloc(16 << 20)
ctypes.memset(buffer, 1, 16 << 20)
during = rss()
libc.free(buffer)
print(kept, before, during, rss())
"""


def rss_around_a_freed_buffer(mode: str, env: dict[str, str] | None = None) -> tuple[str, int, int, int]:
    environment = {**os.environ, **(env or {})}
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True,
                         env=environment).stdout
    kept, before, during, after = out.split()
    return kept, int(before), int(during), int(after)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_a_freed_buffer_stays_in_the_heap_only_when_kept():
    _, before, during, after = rss_around_a_freed_buffer("default")
    assert during - before >= 16 * 1024 - 64  # all 4096 pages touched (64 KiB of slack for the interpreter)
    assert after - before < 1024  # glibc's default: the buffer was its own mmap, munmapped on free
    kept, before, during, after = rss_around_a_freed_buffer("kept")
    assert kept == "True"
    assert during - before >= 16 * 1024 - 64
    assert after - before >= 16 * 1024 - 64  # kept in the heap for the next forward pass


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")
def test_worker_processes_keep_buffers_unless_told_not_to():
    _, before, _, after = rss_around_a_freed_buffer("worker")
    assert after - before >= 16 * 1024 - 64  # LENS_KEEP_BUFFERS_IN_HEAP defaults to true
    _, before, _, after = rss_around_a_freed_buffer("worker", {"LENS_KEEP_BUFFERS_IN_HEAP": "false"})
    assert after - before < 1024


def test_render_chunk_default_per_device():
    # 1024 rays on the CPU (bench/render_chunk.py), the GPU default unchanged.
    assert default_chunk_rays("cpu") == 1024
    assert default_chunk_rays("cuda") == 8192
    assert default_chunk_rays("cuda:1") == 8192
