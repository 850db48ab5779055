"""XY stage: the Prior ProScan driver and its simulated controller."""

from oetdm.devices.stage.proscan import ProScanSettings, ProScanStage
from oetdm.devices.stage.proscan_twin import ProScanTwin, ProScanTwinSettings

__all__ = ["ProScanSettings", "ProScanStage", "ProScanTwin", "ProScanTwinSettings"]
