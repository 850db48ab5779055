"""Memory housekeeping that keeps a long-running daemon steady.

:func:`trim_heap`: a run allocates and frees many 8 MiB camera frames from several threads.
glibc raises its mmap threshold to the largest block freed, so later frames come from the
threads' heaps, and the freed pages stay with the process: resident memory climbs run after
run although nothing leaks. ``malloc_trim`` returns them; the daemon calls it when a run ends.

:func:`freeze_startup_objects`: the daemon holds some 300,000 objects once its libraries are
loaded (numba, Zenoh, Rerun, OR-Tools, scikit-image), and each of Python's full garbage
collections walked them all, stopping every thread (the pattern ticks too) for about
90 ms. Frozen after start-up, they are never walked again.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc

import structlog

log = structlog.get_logger(__name__)


@functools.cache
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "malloc_trim") else None


def trim_heap() -> bool:
    """Return the heaps' free pages to the system; False where there is no glibc (the call
    is then a no-op). Releases the GIL while it walks the heaps (milliseconds)."""
    libc = _libc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


def freeze_startup_objects() -> int:
    """Collect once, then move every object alive now out of the collector's sight (the
    objects that live as long as the process); returns how many were frozen. Objects
    made later are collected as usual."""
    gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    log.info("startup objects frozen for the garbage collector", objects=frozen)
    return frozen
