"""The memory trimmer: glibc's malloc_trim really called, on its interval, off the loop."""

from __future__ import annotations

import pytest
from conftest import wait_until

from daemon.memtrim import MemoryTrimmer, malloc_trim_function

pytestmark = pytest.mark.unit


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def test_malloc_trim_gives_freed_heap_memory_back() -> None:
    trim = malloc_trim_function()
    if trim is None:
        pytest.skip("this C library has no malloc_trim")
    import ctypes

    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    # many small blocks (below the mmap threshold: they live in the heap), the first kept so
    # the heap's top cannot shrink by itself when the rest are freed
    blocks = [libc.malloc(4096) for _ in range(20000)]
    for b in blocks:
        ctypes.memset(b, 1, 4096)
    for b in blocks[1:]:
        libc.free(b)
    before = _rss_kb()
    trim()
    after = _rss_kb()
    libc.free(blocks[0])
    assert before - after > 40_000, (before, after)  # most of the 80 MB freed is returned


def test_the_trimmer_calls_on_its_interval_and_stops() -> None:
    t = MemoryTrimmer(interval_s=0.01)
    if not t.available:
        pytest.skip("this C library has no malloc_trim")
    t.start()
    thread = t._thread
    assert thread is not None and thread.name == "memory-trim"  # its own thread, not the loop
    assert wait_until(lambda: t.trims >= 3, timeout_s=10.0)
    t.stop(timeout_s=5.0)
    assert not thread.is_alive()  # stop ends the thread: no call after it returns
