"""Shared by the end-to-end tests: the rig service in-process on its own event loop, a
free loopback port, and clients as ``python -m oetdm client`` subprocesses.

A rig calibrates once and keeps its calibration (``ServiceOptions.calibration_file``), and
so do these tests: the first service of a session on a given simulated optics calibrates
for real, from projected dots and camera frames (about 30 s), and the later ones load the
file it left. A test about calibration itself asks for ``calibrated=False``."""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import anyio
import numpy as np
from oetdm.daemon.bus import BusConfig, free_port
from oetdm.daemon.run import RunSettings
from oetdm.daemon.service import RigService, ServiceOptions, serve_lockstep
from oetdm.devices.config import RigConfig, load_rig_config
from oetdm.sim.layout import random_layout
from oetdm.sim.world import World

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "deploy" / "rig.sim.toml"
_CALIBRATIONS = Path(tempfile.mkdtemp(prefix="oetdm-test-calibrations-"))


def calibration_file_for(world: World) -> Path:
    """Where this session keeps the calibration of ``world``'s optics (DMD <-> camera,
    which the layout and the stage do not change)."""
    o = world.optics
    key = repr(
        (
            np.round(o.affine, 12).tolist(),
            o.k1,
            o.k2,
            o.centre_px,
            o.norm_px,
            o.dmd_shape,
            o.camera_shape,
            world.params.optics,
        )
    )
    return _CALIBRATIONS / f"{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"


def client_argv(port: int, rig: str, *args: str, timeout: float = 5.0) -> list[str]:
    """The command line of a ``python -m oetdm client`` talking to ``rig`` on ``port``."""
    return [
        sys.executable,
        "-m",
        "oetdm",
        "client",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--rig",
        rig,
        "--timeout",
        str(timeout),
        *args,
    ]


def run_client(port: int, rig: str, *args: str, timeout: float = 5.0) -> tuple[int, dict | str]:
    """Run a client to the end: its exit code and its last line as JSON (or its output)."""
    proc = subprocess.run(
        client_argv(port, rig, *args, timeout=timeout), capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    out = proc.stdout.strip()
    try:
        return proc.returncode, json.loads(out.splitlines()[-1])
    except (ValueError, IndexError):
        return proc.returncode, out + proc.stderr


class ServiceThread:
    """The service on its own event loop in a thread (no signal handling).

    ``world`` replaces the default seeded layout (3 robots, 14 spheres, low debris);
    ``run`` replaces the run settings; ``config`` the simulated rig's config;
    ``options`` overrides other ``ServiceOptions``.
    """

    def __init__(
        self,
        tmp_path: Path,
        seed: int = 1,
        *,
        world: World | None = None,
        run: RunSettings | None = None,
        rig: str = "e2e",
        calibrated: bool = True,
        config: RigConfig | None = None,
        **options,
    ):
        self.port = free_port()
        self.rig_name = rig
        if config is None:
            config = load_rig_config(SIM_CONFIG, sim=True)
        if world is None:
            world = World(random_layout(seed, n_robots=3, n_spheres=14, debris="low"), seed=seed)
        #: where the calibration of this world's optics is kept for the session's later tests
        self.keep_calibration = calibration_file_for(world) if calibrated else None
        if self.keep_calibration is not None and "calibration_file" not in options:
            options["calibration_file"] = self.keep_calibration  # loaded at start when it is there
        opts = ServiceOptions(record_dir=tmp_path, bus=BusConfig.on_port(self.port, rig=rig), handle_signals=False)
        if run is not None:
            opts = dataclasses.replace(opts, run=run)
        if options:
            opts = dataclasses.replace(opts, **options)
        self.service = RigService(config, opts, world=world)
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        try:
            if self.service.options.lockstep:
                serve_lockstep(self.service, lambda _s: self.ready.set())
            else:
                anyio.run(self.service.serve, lambda _s: self.ready.set())
        except BaseException as exc:  # reported by the test
            self.error = exc
            self.ready.set()

    def __enter__(self) -> ServiceThread:
        self.thread.start()
        assert self.ready.wait(600), "service did not start"  # a hang guard: the first start may compile the planner
        assert self.error is None, self.error
        return self

    def __exit__(self, *exc) -> None:
        self.service.request_stop("test over")
        self.thread.join(15)
        cal, keep = self.service.calibration, self.keep_calibration
        if cal is not None and keep is not None and not keep.exists():
            cal.save(keep)
        gc.unfreeze()  # the service froze what was alive at its start: hand it back
        assert not self.thread.is_alive(), "service did not stop"

    def client_argv(self, *args: str, timeout: float = 5.0) -> list[str]:
        return client_argv(self.port, self.rig_name, *args, timeout=timeout)

    def client(self, *args: str, timeout: float = 5.0) -> tuple[int, dict | str]:
        return run_client(self.port, self.rig_name, *args, timeout=timeout)

    def state(self) -> dict:
        return self.service.machine.snapshot.to_json()

    def wait_service_time(self, seconds: float, timeout_s: float = 120.0) -> None:
        """Wait until the service's own clock has moved on by ``seconds`` (simulated time
        on the lockstep rig: the same span at any load); ``timeout_s`` of wall time is a
        hang guard."""
        until = self.service.now() + seconds
        t_end = time.monotonic() + timeout_s
        while self.service.now() < until:
            assert time.monotonic() < t_end, f"the service's clock did not move on by {seconds} s"
            time.sleep(0.02)

    def wait_for(self, predicate, timeout_s: float, what: str) -> dict:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            st = self.state()
            if predicate(st):
                return st
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}; state {self.state()}")


def wait_for_run_clock_to_pass(scheduler, frozen_s: float, timeout_s: float = 60.0) -> None:
    """Wait until a run's clock has moved on from ``frozen_s`` (closed loop: as soon as the
    robots keep up); fail after ``timeout_s``. Moved on means changed: a stage that ends,
    or a recovery that re-plans, starts the next stage's clock from zero."""
    t_end = time.monotonic() + timeout_s
    while scheduler.run_time_s == frozen_s and time.monotonic() < t_end:
        time.sleep(0.2)
    assert scheduler.run_time_s != frozen_s, f"the run clock stayed at {frozen_s} s for {timeout_s:.0f} s"


def free_point(world: World, margin_um: float = 250.0) -> tuple[float, float]:
    """The point of the working area farthest from every sphere and robot."""
    x0, y0, x1, y1 = world.working_area_um(40)
    grid = [
        (float(x), float(y))
        for x in np.linspace(x0 + margin_um, x1 - margin_um, 15)
        for y in np.linspace(y0 + margin_um, y1 - margin_um, 15)
    ]
    return max(
        grid,
        key=lambda p: min([math.dist(p, q) for q in world.sph_xy] + [math.dist(p, q) - 200.0 for q in world.rob_xy]),
    )
