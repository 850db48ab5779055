"""The simulated U2761A: the real driver over pyvisa-sim, from ``devices/data/u2761a_sim.yaml``.

Fault (``twin.faults``): ``"unplug"``: the VISA session is closed under the driver and
cannot be reopened until the fault is cleared.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from oetdm.devices.faults import FaultSwitch
from oetdm.devices.field.u2761a import U2761A, U2761ASettings

SIM_YAML = Path(__file__).resolve().parent.parent / "data" / "u2761a_sim.yaml"
SIM_RESOURCE = "USB0::0x0957::0x3C18::MY00000001::0::INSTR"


class U2761ATwin(U2761A):
    def __init__(self, settings: U2761ASettings | None = None, name: str = "field"):
        base = settings or U2761ASettings()
        super().__init__(
            replace(base, resource=SIM_RESOURCE, visa_library=f"{SIM_YAML}@sim"), name=name, simulated=True
        )
        self.faults = FaultSwitch(("unplug",))

    def unplug(self) -> None:
        """Arm ``"unplug"`` and close the session now, as pulling the USB cable would."""
        self.faults.inject("unplug")
        with self._lock:
            if self._inst is not None:
                self._inst.close()  # the driver still holds it: its next call fails

    def _open_resource(self, rm: Any, resource: str) -> Any:
        if self.faults.active("unplug"):
            raise OSError("no USB device 0957:3C18 (fault 'unplug')")
        return super()._open_resource(rm, resource)
