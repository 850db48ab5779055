"""Choosing pyglet's GL backend, once per process, before any pyglet GL module is imported.

``pyglet.options["headless"]`` (EGL, no display server) must be set before
``pyglet.window``/``pyglet.gl`` are imported, and cannot change afterwards; so every
projector in a process shares one choice. ``headless=False`` uses the display named by
``$DISPLAY`` (a real screen, or Xvfb).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading

_lock = threading.Lock()
_chosen: bool | None = None


def configure_pyglet(headless: bool) -> None:
    """Set pyglet's options for ``headless`` (EGL) or a display server; raise if the
    process already committed to the other."""
    global _chosen
    with _lock:
        if _chosen is not None:
            if _chosen != headless:
                raise RuntimeError(
                    f"pyglet is already set up {'headless' if _chosen else 'on a display'} in this "
                    "process; one process cannot mix headless and on-screen projector windows"
                )
            return
        import pyglet

        if "pyglet.window" in sys.modules and bool(pyglet.options["headless"]) != headless:
            raise RuntimeError("pyglet.window was imported before the projector chose its backend")
        if not headless and not os.environ.get("DISPLAY"):
            raise RuntimeError("no $DISPLAY for an on-screen projector window (use headless=true or Xvfb)")
        pyglet.options["headless"] = headless
        pyglet.options["vsync"] = not headless
        pyglet.options["shadow_window"] = False
        _chosen = headless


_PROBE = (
    "import pyglet; pyglet.options['headless'] = True; pyglet.options['shadow_window'] = False\n"
    "import pyglet.window, pyglet.gl as gl\n"
    "w = pyglet.window.Window(16, 16); w.switch_to(); gl.glClear(gl.GL_COLOR_BUFFER_BIT); w.close()\n"
)


def headless_gl_works(timeout_s: float = 20.0) -> bool:
    """Whether a headless (EGL) pyglet window can be made here, tried in a child process
    so a failure does not commit this process to a backend."""
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def choose_headless() -> bool | None:
    """The GL backend for simulated projectors: ``True`` for EGL, ``False`` for ``$DISPLAY``
    (e.g. Xvfb), ``None`` when there is no GL (use the DirectProjector). ``$OETDM_GL``
    (``egl``, ``display``, ``none``) overrides the probe."""
    forced = os.environ.get("OETDM_GL", "").lower()
    if forced in ("egl", "display", "none"):
        return {"egl": True, "display": False, "none": None}[forced]
    if _chosen is not None:
        return _chosen
    if headless_gl_works():
        return True
    return False if os.environ.get("DISPLAY") else None
