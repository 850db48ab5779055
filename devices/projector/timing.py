"""Frame-timing bookkeeping shared by the projectors (thread-safe)."""

from __future__ import annotations

import collections
import threading
import time

from oetdm.devices.protocols import ProjectorTiming


class PresentClock:
    """Counts submitted/replaced/presented patterns and keeps recent present intervals.

    ``presented_seq`` is the sequence number of the newest pattern on screen;
    :meth:`wait_for` blocks until a given pattern has been presented.
    """

    def __init__(self, keep: int = 600):
        self._cond = threading.Condition()
        self._intervals: collections.deque[float] = collections.deque(maxlen=keep)
        self.presented = 0
        self.submitted = 0
        self.replaced = 0
        self.presented_seq = 0
        self.first_shown_t: dict[int, float] = {}
        self.last_t: float | None = None

    def submitted_one(self, replaced: bool) -> int:
        with self._cond:
            self.submitted += 1
            self.replaced += int(replaced)
            return self.submitted

    def presented_one(self, seq: int, t: float | None = None) -> float:
        t = time.monotonic() if t is None else t
        with self._cond:
            if self.last_t is not None:
                self._intervals.append(t - self.last_t)
            self.last_t = t
            self.presented += 1
            if seq != self.presented_seq:
                self.presented_seq = seq
                self.first_shown_t[seq] = t
                if len(self.first_shown_t) > 64:
                    self.first_shown_t.pop(next(iter(self.first_shown_t)))
            self._cond.notify_all()
        return t

    def wait_for(self, seq: int, timeout_s: float) -> float | None:
        """Present time of pattern ``seq`` (or a later one), or ``None`` on timeout."""
        with self._cond:
            ok = self._cond.wait_for(lambda: self.presented_seq >= seq, timeout_s)
            if not ok:
                return None
            return self.first_shown_t.get(seq, self.last_t)

    def timing(self) -> ProjectorTiming:
        with self._cond:
            iv = tuple(self._intervals)
            return ProjectorTiming(
                presented=self.presented,
                submitted=self.submitted,
                replaced=self.replaced,
                last_present_t=self.last_t,
                mean_interval_s=(sum(iv) / len(iv)) if iv else None,
                max_interval_s=max(iv) if iv else None,
                intervals_s=iv[-120:],
                presented_seq=self.presented_seq,
            )
