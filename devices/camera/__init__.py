"""The camera: Micro-Manager through pymmcore-plus, and the simulated camera device that
the same core loads."""

from oetdm.devices.camera.mm_camera import MMCamera, MMCameraSettings
from oetdm.devices.camera.mm_twin import WorldCamera

__all__ = ["MMCamera", "MMCameraSettings", "WorldCamera", "twin_camera"]


def twin_camera(
    world, renderer=None, settings: MMCameraSettings | None = None, name: str = "camera", world_lock=None
) -> tuple[MMCamera, WorldCamera]:
    """A :class:`MMCamera` over a core with a :class:`WorldCamera` of ``world`` loaded as ``Camera``."""
    device = WorldCamera(world, renderer, world_lock=world_lock)
    return MMCamera(settings, name=name, simulated=True, py_devices={"Camera": device}), device
