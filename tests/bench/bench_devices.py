"""Device benchmark (not collected by pytest): ``.venv/bin/python tests/bench/bench_devices.py``.

Camera frames/s through the Micro-Manager core (simulated camera, 2048x2048 uint16,
exposure 1 ms so the figure is the core + render path), projector frames/s (headless
window, unpaced, 1280x800 and 1920x1080 windows showing an 800x1280 pattern, a new
pattern every frame), and the ProScan command round trip over a pty and TCP.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import anyio  # noqa: E402
import numpy as np  # noqa: E402
from machine import describe as machine
from oetdm.devices.camera import MMCameraSettings, twin_camera  # noqa: E402
from oetdm.devices.projector import ProjectorSettings, WindowProjector  # noqa: E402
from oetdm.devices.stage import ProScanSettings, ProScanStage, ProScanTwin  # noqa: E402
from oetdm.sim.render import Renderer  # noqa: E402
from oetdm.sim.world import Layout, World  # noqa: E402


def scene() -> World:
    return World(
        Layout(robots=[(2200.0, 3100.0, 0.4)], spheres=[(2600.0, 3000.0)], stage_offset_um=(1000.0, 2000.0)), seed=1
    )


async def camera_fps(seconds: float = 3.0) -> tuple[float, float, int]:
    w = scene()
    cam, _ = twin_camera(w, Renderer(w, seed=1), MMCameraSettings(exposure_ms=1.0, call_timeout_s=5.0))
    async with cam:
        await cam.snap()  # warm the renderer's caches
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            await cam.snap()
            n += 1
        snap = n / (time.perf_counter() - t0)
        await cam.start_stream()
        await cam.next_frame()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            await cam.next_frame()
            n += 1
        cont = n / (time.perf_counter() - t0)
        await cam.stop_stream()
        dropped = cam.health().counters.get("dropped", 0)
    return snap, cont, dropped


async def projector_fps(size: tuple[int, int], seconds: float = 3.0) -> float:
    s = ProjectorSettings(fullscreen=False, window_size=size, headless=True, rate_hz=0.0)
    patterns = [np.zeros((800, 1280), np.uint8) for _ in range(2)]
    patterns[1][100:700, 100:1100] = 255
    async with WindowProjector(s) as p:
        await p.wait_presented(await p.show(patterns[0]))
        start = p.timing().presented
        t0 = time.perf_counter()
        i = 0
        while time.perf_counter() - t0 < seconds:
            seq = await p.show(patterns[i % 2])
            await p.wait_presented(seq)
            i += 1
        return (p.timing().presented - start) / (time.perf_counter() - t0)


async def stage_round_trip_ms(transport: str, n: int = 300) -> float:
    with ProScanTwin(transport=transport) as twin:
        async with ProScanStage(ProScanSettings(url=twin.url)) as stage:
            times = []
            for _ in range(n):
                t0 = time.perf_counter()
                await stage.position_um()
                times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


async def main() -> None:
    snap, cont, dropped = await camera_fps()
    p800 = await projector_fps((1280, 800))
    p1080 = await projector_fps((1920, 1080))
    rt_pty = await stage_round_trip_ms("pty")
    rt_tcp = await stage_round_trip_ms("tcp")
    rows = [
        ("camera snap, 2048x2048 via UniMMCore", f"{snap:.1f} frames/s"),
        ("camera continuous, 2048x2048", f"{cont:.1f} frames/s ({dropped} dropped)"),
        ("projector window 1280x800 (EGL, new pattern each frame)", f"{p800:.1f} frames/s"),
        ("projector window 1920x1080 (EGL, new pattern each frame)", f"{p1080:.1f} frames/s"),
        ("stage command round trip 'P', pty", f"{rt_pty:.2f} ms median"),
        ("stage command round trip 'P', TCP", f"{rt_tcp:.2f} ms median"),
    ]
    print(f"machine: {machine()}")
    width = max(len(r[0]) for r in rows)
    print(f"| {'what'.ljust(width)} | result |")
    print(f"|{'-' * (width + 2)}|--------|")
    for what, result in rows:
        print(f"| {what.ljust(width)} | {result} |")


if __name__ == "__main__":
    anyio.run(main)
