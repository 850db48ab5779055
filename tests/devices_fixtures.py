"""Shared fixtures for the device tests (imported by tests/test_devices_*.py)."""

from __future__ import annotations

import pytest
from oetdm.sim.world import Layout, World


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def world() -> World:
    """An empty simulated world (no robots), stage at (1000, 2000) µm."""
    return World(Layout(stage_offset_um=(1000.0, 2000.0)), seed=3)


@pytest.fixture(scope="session")
def gl_headless():
    """The GL backend for projector tests: ``True`` (EGL headless) where it works, else an
    Xvfb server started here (``False``: on ``$DISPLAY``). Fails, never skips, without GL."""
    import os
    import shutil
    import subprocess

    from oetdm.devices.projector import choose_headless

    choice = choose_headless()
    if choice is not None:
        yield choice
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.fail(
            "no GL here: neither EGL headless works nor is Xvfb installed (.ci/run installs "
            "xvfb libegl1 libgl1 libgl1-mesa-dri libegl-mesa0)"
        )
    # Xvfb picks a free display and writes its number once it accepts clients: no fixed
    # display for two test workers to share, no sleep to wait for it
    read_end, write_end = os.pipe()
    proc = subprocess.Popen(
        [xvfb, "-displayfd", str(write_end), "-screen", "0", "1920x1080x24", "-nolisten", "tcp"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        pass_fds=(write_end,),
    )
    os.close(write_end)
    with os.fdopen(read_end) as ready:
        number = ready.readline().strip()
    if not number.isdigit():
        proc.kill()
        pytest.fail(f"Xvfb did not start (it said {number!r} on its display fd)")
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = f":{number}"
    try:
        yield False
    finally:
        proc.terminate()
        proc.wait(timeout=5)
        if old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = old
