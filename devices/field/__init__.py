"""The OET field generator: Agilent U2761A over pyvisa, and its pyvisa-sim twin."""

from oetdm.devices.field.twin import SIM_RESOURCE, SIM_YAML, U2761ATwin
from oetdm.devices.field.u2761a import U2761A, U2761ASettings

__all__ = ["SIM_RESOURCE", "SIM_YAML", "U2761A", "U2761ASettings", "U2761ATwin"]
