"""Give the allocator's free memory back to the system, once a minute, off the loop.

The daemon's memory in use stays flat over hours, but glibc keeps what the tracker's numpy
temporaries freed inside its heaps (one per thread), so the resident size creeps up (about
+16 MB in 20 minutes of the fault-injected soak, with in-use memory unchanged).
``malloc_trim(0)`` returns that free space (measured: 144.7 -> 134.4 MB at the first call,
then flat; each call 0.3-3 ms). It runs in a thread of its own at a fixed interval; where the
C library has no ``malloc_trim`` (musl) the trimmer is not started.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

#: seconds between two trims: a minute's creep is a few hundred kB
TRIM_INTERVAL_S = 60.0


def malloc_trim_function() -> Callable[[], int] | None:
    """glibc's ``malloc_trim(0)`` as a callable returning 1 when memory was released, or
    None where the C library lacks it."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return lambda: int(trim(0))


class MemoryTrimmer:
    """Calls ``malloc_trim(0)`` every ``interval_s`` in a daemon thread until ``stop``."""

    def __init__(self, interval_s: float = TRIM_INTERVAL_S) -> None:
        self.interval_s = interval_s
        self.trims = 0  # calls made (for tests and the debug log)
        self._trim = malloc_trim_function()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def available(self) -> bool:
        return self._trim is not None

    def start(self) -> None:
        if self._trim is None:
            log.debug("no malloc_trim in this C library: the allocator keeps its free memory")
            return
        self._thread = threading.Thread(target=self._run, name="memory-trim", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        assert self._trim is not None
        while not self._stop.wait(self.interval_s):
            self._trim()
            self.trims += 1

    def stop(self, timeout_s: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
