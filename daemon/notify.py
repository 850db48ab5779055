"""systemd notifications (``sd_notify``) over an ``AF_UNIX``/``SOCK_DGRAM`` socket.

``NOTIFY_SOCKET`` names the socket (a leading ``@`` is an abstract name); when it is unset
every call is a no-op that returns False. ``WATCHDOG_USEC`` (with ``WATCHDOG_PID``, if set,
naming this process) enables :func:`watchdog_loop`, which sends ``WATCHDOG=1`` every half
period, but only while the supervisor reports every critical task healthy: a stalled task
therefore gets the service restarted by systemd.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable, Mapping

import anyio
import structlog

log = structlog.get_logger(__name__)


def socket_address(name: str) -> str | bytes:
    """``NOTIFY_SOCKET`` value -> address for ``sendto`` (abstract names start with NUL)."""
    return b"\0" + name[1:].encode() if name.startswith("@") else name


class Notifier:
    """Sends ``KEY=VALUE`` lines to systemd. Thread-safe enough (one datagram per call)."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.socket_name = env.get("NOTIFY_SOCKET") or None
        self.watchdog_usec = _watchdog_usec(env)
        self.sent = 0
        self.failed = 0
        self._sock: socket.socket | None = None
        self._warned = False

    @property
    def enabled(self) -> bool:
        return self.socket_name is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """Half of ``WATCHDOG_USEC`` in seconds, or None when the watchdog is off."""
        return self.watchdog_usec / 2e6 if self.watchdog_usec else None

    def send(self, *fields: str) -> bool:
        """Send one datagram of newline-joined ``fields``; False when disabled or failed."""
        if self.socket_name is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto("\n".join(fields).encode(), socket_address(self.socket_name))
        except OSError as exc:
            self.failed += 1
            if not self._warned:
                log.warning("sd_notify failed", socket=self.socket_name, error=str(exc))
                self._warned = True
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={_one_line(text)}")

    def stopping(self, status: str | None = None) -> bool:
        return self.send("STOPPING=1", *([f"STATUS={_one_line(status)}"] if status else []))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _watchdog_usec(env: Mapping[str, str]) -> int | None:
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    return usec if usec > 0 else None


async def watchdog_loop(
    notifier: Notifier,
    healthy: Callable[[], bool],
    interval_s: float | None = None,
    describe: Callable[[], str] | None = None,
) -> None:
    """Send ``WATCHDOG=1`` every ``interval_s`` (default: half of ``WATCHDOG_USEC``) while
    ``healthy()``; otherwise skip it (and say why in ``STATUS``, from ``describe()``).
    Returns at once when there is no watchdog."""
    interval = interval_s if interval_s is not None else notifier.watchdog_interval_s
    if not interval or not notifier.enabled:
        return
    was_healthy: bool | None = None  # unknown until the first healthy check (start-up)
    while True:
        ok = healthy()
        if ok:
            notifier.watchdog()
        if was_healthy is not None and ok != was_healthy:
            reason = describe() if describe else ""
            if ok:
                log.info("watchdog resumed")
                notifier.status("running")
            else:
                log.warning("watchdog withheld: critical task unhealthy", detail=reason)
                notifier.status(f"unhealthy: {reason}" if reason else "unhealthy")
        if ok or was_healthy is not None:
            was_healthy = ok
        await anyio.sleep(interval)
