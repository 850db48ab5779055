"""Real-time scheduling for the threads that pace light patterns (Linux, best effort)."""

from __future__ import annotations

import os


def request_fifo_priority(priority: int | None) -> str:
    """Ask for ``SCHED_FIFO`` at ``priority`` (1-99) for the calling thread.

    Returns what the thread got, for status and logs: ``"normal"`` when nothing was asked
    (``None`` or 0) or the platform has no such policy, ``"SCHED_FIFO <p>"`` when granted,
    ``"normal (SCHED_FIFO refused: ...)"`` without ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO``
    (the shipped systemd unit forbids it; ``deploy/README.md`` has the drop-in)."""
    if not priority or not hasattr(os, "sched_setscheduler"):
        return "normal"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, ValueError) as exc:
        return f"normal (SCHED_FIFO refused: {exc})"
    return f"SCHED_FIFO {int(priority)}"
