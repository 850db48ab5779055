"""The serial link to a ProScan: one command, one CR-terminated reply, thread-safe.

Blocking; the async driver calls it from worker threads. Errors are the ones in
:mod:`devices.errors`: ``E,n`` → :class:`DeviceReplyError`, no reply in time →
:class:`DeviceTimeout`, bytes that are not a reply → :class:`DeviceProtocolError`, the
port gone → :class:`DeviceDisconnected` (the port is then closed; :meth:`open` again).
"""

from __future__ import annotations

import termios
import threading
import time

import serial
from oetdm.devices.errors import DeviceDisconnected, DeviceProtocolError, DeviceReplyError, DeviceTimeout
from oetdm.devices.stage import proscan_protocol as proto

POLL_S = 0.02
#: What a vanished port raises (termios.error comes from tcflush on a dead pty).
PORT_ERRORS = (serial.SerialException, OSError, termios.error)


class ProScanLink:
    def __init__(self, url: str, baud: int = proto.BAUD):
        self.url = url
        self.baud = baud
        self._port: serial.SerialBase | None = None
        self._buf = b""
        self.lock = threading.RLock()

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        with self.lock:
            self.close()
            try:
                self._port = serial.serial_for_url(
                    self.url,
                    baudrate=self.baud,
                    bytesize=8,
                    parity="N",
                    stopbits=1,
                    timeout=POLL_S,
                    write_timeout=1.0,
                )
            except (*PORT_ERRORS, ValueError) as e:
                raise DeviceDisconnected(f"cannot open ProScan port {self.url}: {e}") from e
            self._buf = b""

    def close(self) -> None:
        with self.lock:
            if self._port is not None:
                try:
                    self._port.close()
                except PORT_ERRORS:
                    pass
            self._port = None
            self._buf = b""

    # ------------------------------------------------------------ commands
    def command(self, cmd: str, timeout_s: float) -> str:
        """Send ``cmd`` and return its one-line reply (without CR)."""
        with self.lock:
            self.discard_input()
            self.write(cmd)
            return self.read_reply(cmd, time.monotonic() + timeout_s)

    def write(self, cmd: str) -> None:
        port = self._require_port()
        try:
            port.write(cmd.encode("ascii") + proto.TERMINATOR)
            port.flush()
        except PORT_ERRORS as e:
            self._lost(e)

    def read_reply(self, cmd: str, deadline: float, abort: threading.Event | None = None) -> str:
        """One reply line before ``deadline`` (monotonic s), checked for errors and garbage."""
        raw = self._read_line(cmd, deadline, abort)
        try:
            text = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            text = None
        if text is None or any(not (0x20 <= ord(c) < 0x7F) for c in text):
            self.discard_input(quiet_s=0.05)
            raise DeviceProtocolError(f"ProScan sent garbage in reply to {cmd!r}: {raw!r}")
        code = proto.parse_error(text)
        if code is not None:
            raise DeviceReplyError(f"ProScan refused {cmd!r}: E,{code} ({proto.error_meaning(code)})", code)
        return text

    def _read_line(self, cmd: str, deadline: float, abort: threading.Event | None) -> bytes:
        port = self._require_port()
        while proto.TERMINATOR not in self._buf:
            if abort is not None and abort.is_set():
                raise DeviceTimeout(f"wait for the reply to {cmd!r} was abandoned")
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"ProScan did not answer {cmd!r} in time")
            try:
                chunk = port.read(max(1, port.in_waiting))
            except PORT_ERRORS as e:
                self._lost(e)
            self._buf += chunk
        line, self._buf = self._buf.split(proto.TERMINATOR, 1)
        return line

    def discard_input(self, quiet_s: float = 0.0) -> None:
        """Drop stale bytes (late replies, garbage); with ``quiet_s``, until the line is quiet."""
        port = self._require_port()
        self._buf = b""
        try:
            port.reset_input_buffer()
            end = time.monotonic() + quiet_s
            while time.monotonic() < end:
                if port.read(max(1, port.in_waiting)):
                    end = time.monotonic() + quiet_s
        except PORT_ERRORS as e:
            self._lost(e)

    def _require_port(self) -> serial.SerialBase:
        if self._port is None:
            raise DeviceDisconnected(f"ProScan port {self.url} is not open")
        return self._port

    def _lost(self, e: BaseException) -> None:
        self.close()
        raise DeviceDisconnected(f"ProScan port {self.url} lost: {e}") from e
