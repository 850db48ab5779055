"""The DMD projector: the pyglet window driver, its headless read-back twin, and the
direct hand-over for machines without GL."""

from oetdm.devices.projector.direct import DirectProjector
from oetdm.devices.projector.gl_backend import choose_headless, configure_pyglet, headless_gl_works
from oetdm.devices.projector.twin import ProjectorTwin
from oetdm.devices.projector.window import ProjectorSettings, WindowProjector

__all__ = [
    "DirectProjector",
    "ProjectorSettings",
    "ProjectorTwin",
    "WindowProjector",
    "choose_headless",
    "configure_pyglet",
    "headless_gl_works",
]
