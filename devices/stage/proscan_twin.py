"""A simulated Prior ProScan controller: the same serial protocol, over a pty or TCP.

It runs on its own thread, moves its stage over time with a trapezoidal profile at the
speed and acceleration it was told (``SMS``/``SAS``, percent of full scale) and, when it
has a world, places the world's stage (:meth:`sim.world.World.set_stage_offset_um`) as it
goes. Faults (``twin.faults.inject(kind, times=None, **params)``):

* ``"error"`` (``code=n``): the next commands are answered ``E,n`` and not executed.
* ``"garbage"``: the next replies are replaced by non-protocol bytes (ending in CR).
* ``"silence"``: commands are swallowed, nothing is answered (moves still finish, silently).
* ``"unplug"``: the link is closed (pty master closed / socket closed); clearing it opens
  a fresh link at the same address (the pty path is a symlink, like ``/dev/serial/by-id``).
"""

from __future__ import annotations

import math
import os
import select
import socket
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from oetdm.devices.faults import FaultSwitch
from oetdm.devices.stage import proscan_protocol as proto
from oetdm.devices.stage.motion import LineProfile, braking, trapezoid

if TYPE_CHECKING:
    from oetdm.sim.world import World

FAULT_KINDS = ("error", "garbage", "silence", "unplug")
GARBAGE = b"\x8f\xff#q\x00\xa7"


@dataclass(frozen=True)
class ProScanTwinSettings:
    """The simulated controller and stage. Speeds µm/s, accelerations µm/s², travel µm."""

    full_speed_um_s: float = 10_000.0  # SMS,100
    full_accel_um_s2: float = 100_000.0  # SAS,100
    speed_percent: int = 50
    accel_percent: int = 50
    steps_per_um: float = 1.0
    travel_um: tuple[float, float, float, float] = (-60_000.0, -40_000.0, 60_000.0, 40_000.0)
    tick_s: float = 0.004  # the motion is stepped this often while the stage moves
    #: standing still, the controller only waits for a command (and checks its faults this
    #: often): polling at ``tick_s`` then cost a few % of a core through every simulated run
    idle_poll_s: float = 0.05
    version: str = "100"


@dataclass
class _Move:
    start: tuple[float, float]
    direction: tuple[float, float]
    profile: LineProfile
    t0: float
    reply: bool  # send "R" at the end

    def position(self, t: float) -> tuple[float, float]:
        s = self.profile.distance_at(t - self.t0)
        return (self.start[0] + self.direction[0] * s, self.start[1] + self.direction[1] * s)

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.profile.duration_s


class _PtyLink:
    """A raw pty pair; the driver side is reached through a stable symlink."""

    def __init__(self, link_path: str):
        self.link_path = link_path
        self.master: int | None = None
        self.slave: int | None = None

    def open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        tmp = self.link_path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.link_path)

    @property
    def url(self) -> str:
        return self.link_path

    def fds(self) -> list[int]:
        return [self.master] if self.master is not None else []

    def readable(self, ready: list[int]) -> bytes | None:
        if self.master is None or self.master not in ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except OSError:  # driver side closed: nothing to read until it opens again
            return b""

    def write(self, data: bytes) -> None:
        if self.master is not None:
            try:
                os.write(self.master, data)
            except OSError:
                pass

    def close(self) -> None:
        for fd in (self.master, self.slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = None


class _TcpLink:
    """A TCP listener on 127.0.0.1 with one client at a time (``socket://`` in pyserial)."""

    def __init__(self, port: int = 0):
        self.port = port
        self.listener: socket.socket | None = None
        self.client: socket.socket | None = None

    def open(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(1)
        self.port = s.getsockname()[1]
        self.listener = s

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def fds(self) -> list:
        return [x for x in (self.listener, self.client) if x is not None]

    def readable(self, ready: list) -> bytes | None:
        if self.listener is not None and self.listener in ready:
            conn, _ = self.listener.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self.client is not None:
                self.client.close()
            self.client = conn
        if self.client is not None and self.client in ready:
            try:
                data = self.client.recv(4096)
            except OSError:
                data = b""
            if not data:
                self.client.close()
                self.client = None
            return data
        return b""

    def write(self, data: bytes) -> None:
        if self.client is not None:
            try:
                self.client.sendall(data)
            except OSError:
                pass

    def close(self) -> None:
        for s in (self.client, self.listener):
            if s is not None:
                s.close()
        self.client = self.listener = None


class ProScanTwin:
    """The simulated controller. ``start()`` returns the URL a driver opens
    (a pty path, or ``socket://127.0.0.1:port`` with ``transport="tcp"``)."""

    def __init__(
        self,
        world: World | None = None,
        settings: ProScanTwinSettings | None = None,
        transport: str = "pty",
        world_lock: threading.Lock | threading.RLock | None = None,
        port: int = 0,
    ):
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        self.settings = settings or ProScanTwinSettings()
        self.world = world
        self._world_lock = world_lock or threading.RLock()
        self.faults = FaultSwitch(FAULT_KINDS)
        self._lock = threading.RLock()
        start = world.stage_offset_um if world is not None else (0.0, 0.0)
        self._raw_um = (float(start[0]), float(start[1]))  # what the world sees
        self._shift_um = (0.0, 0.0)  # PS: reported = raw - shift
        self._move: _Move | None = None
        self.speed_percent = self.settings.speed_percent
        self.accel_percent = self.settings.accel_percent
        self.commands_seen = 0
        self._rx = b""
        self._tmpdir: str | None = None
        if transport == "pty":
            self._tmpdir = tempfile.mkdtemp(prefix="proscan-twin-")
            self._link: _PtyLink | _TcpLink = _PtyLink(os.path.join(self._tmpdir, "ttyProScan"))
        else:
            self._link = _TcpLink(port)
        self._unplugged = False
        self._link_follows = threading.Condition()  # notified each time the link follows "unplug"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> str:
        self._link.open()
        self._thread = threading.Thread(target=self._run, name="proscan-twin", daemon=True)
        self._thread.start()
        return self.url

    @property
    def url(self) -> str:
        return self._link.url

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._link.close()
        if self._tmpdir is not None:
            for name in os.listdir(self._tmpdir):
                os.unlink(os.path.join(self._tmpdir, name))
            os.rmdir(self._tmpdir)
            self._tmpdir = None

    def __enter__(self) -> ProScanTwin:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------- true state
    @property
    def speed_um_s(self) -> float:
        return self.settings.full_speed_um_s * self.speed_percent / 100.0

    @property
    def accel_um_s2(self) -> float:
        return self.settings.full_accel_um_s2 * self.accel_percent / 100.0

    def true_position_um(self) -> tuple[float, float]:
        """Where the stage is (controller frame, after ``PS``), µm."""
        with self._lock:
            raw = self._position_now(time.monotonic())
            return (raw[0] - self._shift_um[0], raw[1] - self._shift_um[1])

    @property
    def moving(self) -> bool:
        with self._lock:
            return self._move is not None

    # ------------------------------------------------------------ the loop
    def _run(self) -> None:
        while not self._stop.is_set():
            self._follow_unplug_fault()
            fds = self._link.fds()
            wait_s = self.settings.tick_s if self.moving else self.settings.idle_poll_s
            if fds:
                ready, _, _ = select.select(fds, [], [], wait_s)
            else:
                ready = []
                time.sleep(wait_s)
            data = self._link.readable(ready) if ready else b""
            if data:
                self._rx += data
                self._handle_lines()
            self._advance_motion(time.monotonic())

    def _follow_unplug_fault(self) -> None:
        # Under the condition's lock, so :meth:`wait_link` never sees the link closed but
        # not yet marked so: a driver notices the closed pty at once, and a test that
        # cleared the fault then found the link "as the fault says" and opened a dangling
        # symlink (seen once in CI at idle).
        with self._link_follows:
            want = self.faults.active("unplug")
            if want and not self._unplugged:
                self._link.close()
                self._rx = b""
                self._unplugged = True
            elif not want and self._unplugged:
                self._link.open()
                self._unplugged = False
            self._link_follows.notify_all()

    def wait_link(self, timeout_s: float = 60.0) -> None:
        """Block until the link is as the ``unplug`` fault says: closed while it is set,
        open (listening, for TCP) once it is cleared. The twin's thread follows the fault
        switch on its next turn, which on a busy machine can be well after the switch was
        thrown; a test waits here instead of sleeping. Raises ``TimeoutError`` after
        ``timeout_s`` (a hang guard: the twin's thread is stuck or gone)."""
        with self._link_follows:
            done = self._link_follows.wait_for(lambda: self._unplugged == self.faults.active("unplug"), timeout_s)
        if not done:
            raise TimeoutError(f"the ProScan twin's link did not follow the unplug fault within {timeout_s} s")

    def _handle_lines(self) -> None:
        while proto.TERMINATOR in self._rx:
            line, self._rx = self._rx.split(proto.TERMINATOR, 1)
            text = line.replace(b"\n", b"").decode("ascii", "replace").strip()
            if not text:
                continue
            self.commands_seen += 1
            if self.faults.active("silence"):
                continue
            err = self.faults.take("error")
            if err is not None:
                self._reply(f"E,{int(err.get('code', 4))}")
                continue
            try:
                answer = self._execute(text)
            except (ValueError, IndexError):
                answer = "E,4"
            if answer is not None:
                self._reply(answer)

    def _reply(self, text: str) -> None:
        if self.faults.take("garbage") is not None:
            self._link.write(GARBAGE + proto.TERMINATOR)
            return
        self._link.write(text.encode("ascii") + proto.TERMINATOR)

    # ------------------------------------------------------------- motion
    def nudge(self, dx_um: float, dy_um: float) -> None:
        """A hand on the joystick: the stage (and the world's view) shifts by ``(dx, dy)`` µm
        at once, without a command on the wire."""
        with self._lock:
            self._raw_um = (self._raw_um[0] + dx_um, self._raw_um[1] + dy_um)
            raw = self._raw_um
        self._place_world(raw)

    def _position_now(self, t: float) -> tuple[float, float]:
        return self._move.position(t) if self._move is not None else self._raw_um

    def _advance_motion(self, t: float) -> None:
        with self._lock:
            if self._move is None:
                return
            move = self._move
            if move.done(t):
                self._raw_um = move.position(move.t0 + move.profile.duration_s)
                self._move = None
            else:
                self._raw_um = move.position(t)
            raw = self._raw_um
        self._place_world(raw)
        if self._move is None and move.reply and not self.faults.active("silence"):
            self._reply("R")

    def _place_world(self, raw: tuple[float, float]) -> None:
        if self.world is not None:
            with self._world_lock:
                self.world.set_stage_offset_um(raw)

    def _start_move(self, target_raw: tuple[float, float]) -> str | None:
        x0, y0, x1, y1 = self.settings.travel_um
        if not (x0 <= target_raw[0] <= x1 and y0 <= target_raw[1] <= y1):
            return "E,8"
        with self._lock:
            if self._move is not None:
                return "E,2"
            dx, dy = target_raw[0] - self._raw_um[0], target_raw[1] - self._raw_um[1]
            dist = math.hypot(dx, dy)
            if dist < 1e-9:
                return "R"
            profile = trapezoid(dist, self.speed_um_s, self.accel_um_s2)
            self._move = _Move(self._raw_um, (dx / dist, dy / dist), profile, time.monotonic(), True)
        return None

    def _stop_motion(self, controlled: bool) -> str | None:
        t = time.monotonic()
        with self._lock:
            move = self._move
            if move is None:
                return "R"
            here = move.position(t)
            if not controlled:
                self._raw_um, self._move = here, None
            else:
                v = move.profile.speed_at(t - move.t0)
                self._move = _Move(here, move.direction, braking(v, self.accel_um_s2), t, True)
        if not controlled:
            self._place_world(here)
            return "R"
        return None  # the move's own "R" comes when it has braked

    # ------------------------------------------------------------ commands
    def _steps(self, um: float) -> int:
        return int(round(um * self.settings.steps_per_um))

    def _um(self, steps: str) -> float:
        return int(steps) / self.settings.steps_per_um

    def _reported(self) -> tuple[int, int]:
        x, y = self.true_position_um()
        return self._steps(x), self._steps(y)

    def _execute(self, text: str) -> str | None:
        parts = [p.strip() for p in text.split(",")]
        cmd, args = parts[0].upper(), parts[1:]
        handler: Callable[[list[str]], str | None] | None = self._handlers().get(cmd)
        if handler is None:
            return "E,5"
        return handler(args)

    def _handlers(self) -> dict[str, Callable[[list[str]], str | None]]:
        return {
            "COMP": self._cmd_comp,
            "G": self._cmd_goto,
            "GR": self._cmd_goto_relative,
            "P": self._cmd_position,
            "PX": lambda a: str(self._reported()[0]),
            "PY": lambda a: str(self._reported()[1]),
            "PS": self._cmd_set_position,
            "$": self._cmd_busy,
            "SMS": self._cmd_speed,
            "SAS": self._cmd_accel,
            "SCS": lambda a: "0",
            "I": lambda a: self._stop_motion(True),
            "K": lambda a: self._stop_motion(False),
            "SIS": self._cmd_home,
            "VERSION": lambda a: self.settings.version,
            "?": self._cmd_info,
        }

    def _cmd_comp(self, args: list[str]) -> str:
        if args and args[0] != "0":
            return "E,8"
        return "0"

    def _cmd_goto(self, args: list[str]) -> str | None:
        x, y = self._um(args[0]), self._um(args[1])
        return self._start_move((x + self._shift_um[0], y + self._shift_um[1]))

    def _cmd_goto_relative(self, args: list[str]) -> str | None:
        dx, dy = self._um(args[0]), self._um(args[1])
        with self._lock:
            if self._move is not None:
                return "E,2"
            raw = self._raw_um
        return self._start_move((raw[0] + dx, raw[1] + dy))

    def _cmd_home(self, args: list[str]) -> str | None:
        return self._start_move(self._shift_um)

    def _cmd_position(self, args: list[str]) -> str:
        x, y = self._reported()
        return f"{x},{y},0"

    def _cmd_set_position(self, args: list[str]) -> str:
        x, y = self._um(args[0]), self._um(args[1])
        with self._lock:
            if self._move is not None:
                return "E,2"
            self._shift_um = (self._raw_um[0] - x, self._raw_um[1] - y)
        return "0"

    def _cmd_busy(self, args: list[str]) -> str:
        return str(proto.BUSY_X | proto.BUSY_Y if self.moving else 0)

    def _percent_setting(self, args: list[str], name: str) -> str:
        if not args:
            return str(getattr(self, name))
        v = int(args[0])
        if not 1 <= v <= 100:
            return "E,8"
        setattr(self, name, v)
        return "0"

    def _cmd_speed(self, args: list[str]) -> str:
        return self._percent_setting(args, "speed_percent")

    def _cmd_accel(self, args: list[str]) -> str:
        return self._percent_setting(args, "accel_percent")

    def _cmd_info(self, args: list[str]) -> str:
        return "\r".join(
            [
                "PROSCAN INFORMATION",
                "DSP_1 IS 4 AXIS STEPPER VERSION 1.00",
                "STAGE = H117 (SIMULATED)",
                "FOCUS = NONE",
                "END",
            ]
        )
