"""Agilent U2761A USB function generator (the OET field: 30 kHz sine, 30 Vpp in the paper)
over pyvisa / SCPI: ``*IDN?``, ``FUNC SIN``, ``FREQ``, ``VOLT:UNIT VPP``, ``VOLT``,
``OUTP ON|OFF``, errors from ``SYST:ERR?``. Every setting is read back and compared.

Needs the ``field`` extra (pyvisa, pyvisa-py, pyusb). On Linux the U2761A first enumerates
in a firmware mode (USB id 0957:3B18) and must be switched to 0957:3C18 before VISA can
open it (see devices/README.md). Closing the driver leaves the output as it is: switching
the field off releases every robot, which is the daemon's decision, not the driver's.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import anyio
from oetdm.devices.errors import DeviceDisconnected, DeviceError, DeviceReplyError, DeviceTimeout
from oetdm.devices.health import AsyncDriver, HealthTracker

T = TypeVar("T")


@dataclass(frozen=True)
class U2761ASettings:
    """``resource``: the VISA resource string (never discovered with ``list_resources()``);
    ``visa_library``: ``"@py"`` (pyvisa-py), ``""`` (the system VISA) or ``"FILE.yaml@sim"``."""

    resource: str = "USB0::0x0957::0x3C18::MY00000001::0::INSTR"
    visa_library: str = "@py"
    timeout_ms: int = 2000
    frequency_hz: float = 30_000.0
    amplitude_vpp: float = 30.0
    max_amplitude_vpp: float = 30.0  # safety limit of this rig
    max_frequency_hz: float = 20e6

    def __post_init__(self) -> None:
        check_field(self.frequency_hz, self.amplitude_vpp, self.max_frequency_hz, self.max_amplitude_vpp)


def check_field(frequency_hz: float, amplitude_vpp: float, max_frequency_hz: float, max_amplitude_vpp: float) -> None:
    if not (math.isfinite(frequency_hz) and 0 < frequency_hz <= max_frequency_hz):
        raise ValueError(f"frequency_hz must be in (0, {max_frequency_hz}], got {frequency_hz}")
    if not (math.isfinite(amplitude_vpp) and 0 < amplitude_vpp <= max_amplitude_vpp):
        raise ValueError(f"amplitude_vpp must be in (0, {max_amplitude_vpp}], got {amplitude_vpp}")


class U2761A(AsyncDriver):
    """The :class:`~devices.protocols.FieldGenerator` for an Agilent U2761A."""

    kind = "field"

    def __init__(self, settings: U2761ASettings | None = None, name: str = "field", simulated: bool = False):
        self.settings = settings or U2761ASettings()
        self.name = name
        self._health = HealthTracker(name, self.kind, simulated)
        self._lock = threading.Lock()
        self._rm: Any = None
        self._inst: Any = None
        self.idn: str | None = None

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        await self._call(self._open_blocking, reopen=False)

    async def close(self) -> None:
        def shut() -> None:
            with self._lock:
                self._close_session()

        await anyio.to_thread.run_sync(shut)
        self._health.set_connected(False)

    # -------------------------------------------------------------- commands
    async def identify(self) -> str:
        return await self._call(lambda: self._query("*IDN?"))

    async def configure(self, frequency_hz: float, amplitude_vpp: float) -> None:
        """Sine at ``frequency_hz`` (Hz) and ``amplitude_vpp`` (V peak-to-peak), read back."""
        s = self.settings
        check_field(frequency_hz, amplitude_vpp, s.max_frequency_hz, s.max_amplitude_vpp)
        await self._call(lambda: self._configure_blocking(frequency_hz, amplitude_vpp))

    async def set_output(self, on: bool) -> None:
        def switch() -> None:
            self._write(f"OUTP {'ON' if on else 'OFF'}")
            self._check_errors("OUTP")
            if self._output_is_on() != bool(on):
                raise DeviceError(f"U2761A output did not switch {'on' if on else 'off'}")

        await self._call(switch)

    async def state(self) -> Mapping[str, Any]:
        """What the instrument reports: function, frequency_hz, amplitude_vpp, output."""

        def read() -> dict[str, Any]:
            return {
                "function": self._query("FUNC?"),
                "frequency_hz": float(self._query("FREQ?")),
                "amplitude_vpp": float(self._query("VOLT?")),
                "output": self._output_is_on(),
            }

        return await self._call(read)

    # ------------------------------------------------------------- blocking
    def _open_blocking(self) -> None:
        import pyvisa

        self._close_session()
        s = self.settings
        try:
            self._rm = pyvisa.ResourceManager(s.visa_library)
            self._inst = self._open_resource(self._rm, s.resource)
        except (pyvisa.errors.Error, OSError, ValueError) as e:
            self._close_session()
            raise DeviceDisconnected(f"cannot open U2761A at {s.resource}: {e}") from e
        self._inst.timeout = s.timeout_ms
        self._inst.read_termination = "\n"
        self._inst.write_termination = "\n"
        idn = self._query("*IDN?")
        if "U2761A" not in idn:
            self._close_session()
            raise DeviceError(f"{s.resource} is not a U2761A: *IDN? answered {idn!r}")
        self.idn = idn
        self._write("*CLS")
        self._write("VOLT:UNIT VPP")
        self._health.set_connected(True)
        self._health.ok("opens")

    def _open_resource(self, rm: Any, resource: str) -> Any:
        """Open the VISA session (twins override to inject faults)."""
        return rm.open_resource(resource)

    def _configure_blocking(self, frequency_hz: float, amplitude_vpp: float) -> None:
        self._write("FUNC SIN")
        self._write(f"FREQ {frequency_hz:.6f}")
        self._write(f"VOLT {amplitude_vpp:.4f}")
        self._check_errors("configure")
        f, v = float(self._query("FREQ?")), float(self._query("VOLT?"))
        if not (math.isclose(f, frequency_hz, rel_tol=1e-6) and math.isclose(v, amplitude_vpp, rel_tol=1e-3)):
            raise DeviceError(f"U2761A reads back {f} Hz, {v} Vpp after asking {frequency_hz} Hz, {amplitude_vpp} Vpp")
        if self._query("FUNC?").upper() not in ("SIN", "SINUSOID"):
            raise DeviceError("U2761A did not switch to a sine")

    def _output_is_on(self) -> bool:
        return self._query("OUTP?").strip().upper() in ("ON", "1")

    def _check_errors(self, what: str) -> None:
        reply = self._query("SYST:ERR?")
        code = int(reply.split(",", 1)[0])
        if code != 0:
            raise DeviceReplyError(f"U2761A reported an error after {what}: {reply}", code)

    def _write(self, cmd: str) -> None:
        self._session().write(cmd)

    def _query(self, cmd: str) -> str:
        return self._session().query(cmd).strip()

    def _session(self) -> Any:
        if self._inst is None:
            raise DeviceDisconnected("U2761A is not open")
        return self._inst

    def _close_session(self) -> None:
        for obj in (self._inst, self._rm):
            if obj is not None:
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - already gone
                    pass
        self._inst = self._rm = None

    # ------------------------------------------------------- async -> thread
    async def _call(self, fn: Callable[[], T], reopen: bool = True) -> T:
        import pyvisa

        def guarded() -> T:
            with self._lock:
                if reopen and self._inst is None:
                    self._health.count("reopen_attempts")
                    self._open_blocking()
                try:
                    return fn()
                except pyvisa.errors.VisaIOError as e:
                    if e.error_code == pyvisa.constants.StatusCode.error_timeout:
                        raise DeviceTimeout(f"U2761A did not answer in time: {e}") from e
                    self._close_session()
                    raise DeviceDisconnected(f"U2761A link failed: {e}") from e
                except pyvisa.errors.InvalidSession as e:
                    self._close_session()
                    raise DeviceDisconnected(f"U2761A session lost: {e}") from e

        try:
            return await anyio.to_thread.run_sync(guarded)
        except DeviceError as e:
            self._health.failure(e)
            raise
