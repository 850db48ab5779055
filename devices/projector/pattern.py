"""Checks on the pattern images handed to a projector (DMD pixels), and their hand-over
to a simulated sample."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from oetdm.sim.world import World


def checked_pattern(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """A C-contiguous uint8 copy of ``image``; ``bool`` is mapped to 0/255.
    Raises ``ValueError`` naming what is wrong (shape, dtype)."""
    a = np.asarray(image)
    if a.shape != tuple(shape):
        raise ValueError(f"pattern must have shape {tuple(shape)} (rows, cols of the DMD), got {a.shape}")
    if a.dtype == np.bool_:
        return np.where(a, np.uint8(255), np.uint8(0))
    if a.dtype != np.uint8:
        raise ValueError(f"pattern must be uint8 (or bool), got {a.dtype}")
    return np.ascontiguousarray(a).copy()


def show_on_world(world: World, lock: threading.Lock | threading.RLock, image: np.ndarray) -> None:
    """Hand a projected image to the simulated sample. A world run in real time stamps it
    with the time of its showing and takes it without its lock, so a projector never waits
    for a chunk of physics to finish (the window used to, and missed most frames)."""
    if world.time_source is not None:
        world.show(image)
        return
    with lock:
        world.show(image)
