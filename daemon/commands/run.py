"""``oetdm run``: the rig service (what systemd starts); see :mod:`daemon.service`."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the rig service (Zenoh commands, supervised tasks)",
                       description="Serve the rig named by a config: commands over Zenoh, state, "
                                   "events and previews published; --sim swaps every device for its twin.")
    p.add_argument("--config", type=Path, default=Path("/etc/oetdm/rig.toml"),
                   help="rig config (TOML; default /etc/oetdm/rig.toml)")
    p.add_argument("--sim", action="store_true", help="every device is its simulated twin")
    p.add_argument("--zenoh-config", type=Path, default=None, help="Zenoh session config (json5)")
    p.add_argument("--port", type=int, default=7447, help="loopback port when no --zenoh-config (7447)")
    p.add_argument("--rig", default=None, help="rig name in the key space (default: the config's)")
    p.add_argument("--record-dir", type=Path, default=Path("runs"), help="where recordings go")
    p.add_argument("--calibration", type=Path, default=None, help="calibration file to load and save")
    p.add_argument("--json-logs", action="store_true", help="JSON log lines (default under systemd)")
    ticks = p.add_mutually_exclusive_group()
    ticks.add_argument("--tick-thread", dest="tick_thread", action="store_true", default=True,
                       help="pattern ticks on their own thread at real-time priority (SCHED_FIFO 10, "
                            "best effort; under systemd the shipped drop-in allows it): the default")
    ticks.add_argument("--no-tick-thread", dest="tick_thread", action="store_false",
                       help="pattern ticks on the event loop instead")
    p.add_argument("--allow-insecure-network", action="store_true",
                   help="allow a non-loopback Zenoh endpoint without authentication")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import anyio

    from daemon.bus import BusConfig
    from daemon.cli import CommandError
    from daemon.logs import configure_logging
    from daemon.service import RigService, ServiceOptions
    from daemon.supervisor import SupervisorGaveUp
    from devices.config import RigConfigError, load_rig_config

    configure_logging(json=True if args.json_logs else None)
    try:
        config = load_rig_config(args.config, sim=True if args.sim else None)
    except (OSError, RigConfigError) as exc:
        raise CommandError(str(exc)) from None
    rig = args.rig or config.rig.name
    if args.zenoh_config is not None:
        bus = BusConfig(rig=rig, zenoh_config_file=args.zenoh_config)
    else:
        bus = BusConfig.on_port(args.port, rig=rig)
    _check_security(bus, args.allow_insecure_network)
    world = None
    if config.sim:
        from sim.layout import random_layout
        from sim.world import World

        world = World(random_layout(config.rig.seed, n_robots=3, n_spheres=14, debris="low"),
                      seed=config.rig.seed)
    options = ServiceOptions(record_dir=args.record_dir, bus=bus, calibration_file=args.calibration)
    if args.tick_thread != options.run.tick_thread:
        options = dataclasses.replace(options, run=dataclasses.replace(options.run, tick_thread=args.tick_thread))
    service = RigService(config, options, world=world)
    try:
        from daemon.scheduler import tune_interpreter_for_ticks

        tune_interpreter_for_ticks()  # before any thread starts
        anyio.run(service.serve)
    except SupervisorGaveUp as exc:
        print(f"oetdm run: giving up: {exc}")
        return 1
    return 0


def _check_security(bus, allow_insecure: bool) -> None:
    """Refuse a non-loopback endpoint without authentication and an ACL, unless allowed
    explicitly (then the exposures are logged as warnings)."""
    from daemon.cli import CommandError
    from daemon.security import check_endpoint_security

    try:
        check_endpoint_security(bus, allow_insecure_network=allow_insecure)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
