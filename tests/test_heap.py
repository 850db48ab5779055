"""Freed camera-sized blocks go back to the system when a run ends (glibc's malloc_trim);
the objects alive at start-up are frozen out of the garbage collector's walks."""

from __future__ import annotations

import ctypes.util
import gc
import sys
import weakref
from pathlib import Path

import numpy as np
import pytest
from oetdm.daemon.heap import freeze_startup_objects, trim_heap


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


@pytest.mark.skipif(
    not sys.platform.startswith("linux") or not ctypes.util.find_library("c"),
    reason="glibc's malloc_trim is Linux only",
)
def test_freed_frames_kept_by_the_heap_are_handed_back():
    frame = (2048, 2048)  # uint16: 8 MiB, as the camera's
    first = np.ones(frame, np.uint16)  # mmapped; freeing it raises glibc's mmap threshold
    del first
    frames = [np.ones(frame, np.uint16) for _ in range(24)]  # now from the heap, touched
    keep = frames.pop()  # the heap's top stays in use: free() alone cannot shrink it
    del frames
    before = rss_mib()
    assert trim_heap()
    after = rss_mib()
    assert before - after > 64.0, (before, after)  # most of the 184 MiB freed came back
    assert keep.sum() == keep.size  # the live frame is untouched


def test_startup_objects_are_frozen_and_later_garbage_is_still_collected():
    class Node:
        pass

    try:
        gc.collect()  # what an earlier test left for the collector (a numba compile leaves much) is not alive
        alive = len(gc.get_objects())
        assert freeze_startup_objects() >= alive * 0.9
        assert len(gc.get_objects()) < alive * 0.1  # the collector no longer walks them
        a, b = Node(), Node()
        a.other, b.other = b, a  # a cycle made after start-up
        probe = weakref.ref(a)
        del a, b
        gc.collect()
        assert probe() is None
    finally:
        gc.unfreeze()
