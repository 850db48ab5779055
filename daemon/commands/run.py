"""``oetdm run``: the rig service (what systemd starts); see :mod:`daemon.service`.

Everything is checked before anything is opened or created: the whole rig config (names,
ranges, orderings, the files and ports it names), ``--rig``, ``--port``, the Zenoh config,
the folders, the calibration file. A problem is printed naming its field, exit code 2, no
device opened, nothing written on disk (under systemd's restart policy a bad config must
not reopen the hardware again and again).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import Any

#: The rig config systemd's unit names; ``--sim`` without ``--config`` uses :data:`SIM_CONFIG`.
SYSTEM_CONFIG = Path("/etc/oetdm/rig.toml")
#: The simulated rig shipped inside the package (also ``deploy/rig.sim.toml``).
SIM_CONFIG = Path(__file__).resolve().parents[2] / "devices" / "data" / "rig.sim.toml"


def config_path(args: argparse.Namespace) -> Path:
    """The config ``oetdm run`` loads: ``--config``, else the packaged sim rig with ``--sim``,
    else the system file."""
    if args.config is not None:
        return args.config
    return SIM_CONFIG if args.sim else SYSTEM_CONFIG


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run the rig service (Zenoh commands, supervised tasks)",
        description="Serve the rig named by a config: commands over Zenoh, state, "
        "events and previews published; --sim swaps every device for its twin.",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help=f"rig config (TOML; default {SYSTEM_CONFIG}, or with --sim the packaged simulated rig)",
    )
    p.add_argument("--sim", action="store_true", help="every device is its simulated twin")
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="with --sim: the simulated rig on simulated time (a run goes as fast as the CPU "
        "allows and does the same at any load; waiting for an operator keeps the wall clock's pace)",
    )
    p.add_argument("--zenoh-config", type=Path, default=None, help="Zenoh session config (json5)")
    p.add_argument("--port", type=int, default=7447, help="loopback port when no --zenoh-config (7447)")
    p.add_argument("--rig", default=None, help="rig name in the key space (default: the config's)")
    p.add_argument("--record-dir", type=Path, default=Path("runs"), help="where recordings go")
    p.add_argument(
        "--run-index",
        type=Path,
        default=None,
        help="the run index (SQLite; default RECORD_DIR/runs.sqlite): put it on another "
        "file system than the recordings so a full disk cannot take it down",
    )
    p.add_argument(
        "--min-free-mb",
        type=float,
        default=256.0,
        help="free space a run needs in RECORD_DIR to start; less while it runs holds the rig (MiB)",
    )
    p.add_argument("--calibration", type=Path, default=None, help="calibration file to load and save")
    p.add_argument("--json-logs", action="store_true", help="JSON log lines (default under systemd)")
    ticks = p.add_mutually_exclusive_group()
    ticks.add_argument(
        "--tick-thread",
        dest="tick_thread",
        action="store_true",
        default=True,
        help="pattern ticks on their own thread at real-time priority (SCHED_FIFO 10, "
        "best effort; under systemd the shipped drop-in allows it): the default",
    )
    ticks.add_argument(
        "--no-tick-thread", dest="tick_thread", action="store_false", help="pattern ticks on the event loop instead"
    )
    p.add_argument(
        "--credentials",
        type=Path,
        default=None,
        help="users dictionary every client must log in from (default $OETDM_CREDENTIALS or "
        "STATE_DIRECTORY/local-users.txt, made at the first start; see daemon/credentials.py)",
    )
    p.add_argument(
        "--allow-insecure-network",
        action="store_true",
        help="allow a non-loopback Zenoh endpoint without authentication",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import anyio
    from oetdm.daemon.logs import configure_logging
    from oetdm.daemon.service import RigService, ServiceOptions
    from oetdm.daemon.supervisor import SupervisorGaveUp

    configure_logging(json=True if args.json_logs else None)
    config, bus = validate(args)
    bus = _with_credentials(bus, args.credentials)
    world = None
    if config.sim:
        from oetdm.sim.layout import random_layout
        from oetdm.sim.world import World

        world = World(random_layout(config.rig.seed, n_robots=3, n_spheres=14, debris="low"), seed=config.rig.seed)
    options = ServiceOptions(
        record_dir=args.record_dir,
        bus=bus,
        calibration_file=args.calibration,
        run_index=args.run_index,
        min_free_mb=args.min_free_mb,
        lockstep=args.lockstep,
    )
    if args.tick_thread != options.run.tick_thread:
        options = dataclasses.replace(options, run=dataclasses.replace(options.run, tick_thread=args.tick_thread))
    service = RigService(config, options, world=world)
    try:
        from oetdm.daemon.scheduler import tune_interpreter_for_ticks

        tune_interpreter_for_ticks()  # before any thread starts
        if args.lockstep:
            from oetdm.daemon.service import serve_lockstep

            serve_lockstep(service)
        else:
            anyio.run(service.serve)
    except SupervisorGaveUp as exc:
        print(f"oetdm run: giving up: {exc}")
        return 1
    return 0


def validate(args: argparse.Namespace) -> tuple[Any, Any]:
    """The rig config and the bus config, or :class:`~daemon.cli.CommandError` (exit 2)
    naming the first field that is wrong. Opens nothing, creates nothing."""
    from oetdm.daemon.bus import BusConfig, BusError, key_prefix
    from oetdm.daemon.cli import CommandError
    from oetdm.devices.config import RIG_NAME, RigConfigError, check_references, load_rig_config

    try:
        config = check_references(load_rig_config(config_path(args), sim=True if args.sim else None))
    except (OSError, RigConfigError) as exc:
        raise CommandError(str(exc)) from None
    rig = args.rig if args.rig is not None else config.rig.name
    try:
        key_prefix(rig)
    except BusError as exc:
        raise CommandError(f"--rig: {exc}") from None
    if not RIG_NAME.fullmatch(rig):
        raise CommandError(
            f"--rig: {rig[:80]!r} must be 1-64 letters, digits, '_', '.' or '-', not starting with '.' or '-'"
        )
    if args.lockstep and not config.sim:
        raise CommandError("--lockstep: only the simulated rig runs on simulated time (add --sim)")
    if not 1 <= args.port <= 65535:
        raise CommandError(f"--port: expected a TCP port in [1, 65535], got {args.port}")
    if not args.min_free_mb >= 0:
        raise CommandError(f"--min-free-mb: expected a number >= 0, got {args.min_free_mb}")
    _check_folder("--record-dir", args.record_dir)
    if args.run_index is not None:
        _check_file_target("--run-index", args.run_index)
    if args.calibration is not None:
        _check_calibration(args.calibration)
    if args.zenoh_config is not None:
        _check_readable("--zenoh-config", args.zenoh_config)
        bus = BusConfig(rig=rig, zenoh_config_file=args.zenoh_config)
        try:
            bus.zenoh_config()
        except Exception as exc:  # zenoh.ZError: the file's own message
            raise CommandError(f"--zenoh-config {args.zenoh_config}: not a usable Zenoh config: {exc}") from None
    else:
        bus = BusConfig.on_port(args.port, rig=rig)
    _check_security(bus, args.allow_insecure_network)
    return config, bus


def _with_credentials(bus: Any, path: Path | None) -> Any:
    """The built-in loopback session asks every client for the operator's password (the
    dictionary is made at the first start); a ``--zenoh-config`` session brings its own."""
    from oetdm.daemon.cli import CommandError
    from oetdm.daemon.credentials import CredentialsError, ensure_credentials, service_credentials_path

    if bus.zenoh_config_file is not None:
        return bus
    users = path if path is not None else service_credentials_path()
    try:
        ensure_credentials(users)
    except (OSError, CredentialsError) as exc:
        raise CommandError(f"--credentials: {exc}") from None
    return dataclasses.replace(bus, users_file=users)


def _check_readable(option: str, path: Path) -> None:
    from oetdm.daemon.cli import CommandError

    if not path.is_file():
        raise CommandError(f"{option} {path}: no such file")
    if not os.access(path, os.R_OK):
        raise CommandError(f"{option} {path}: not readable by this user")


def _existing_parent(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_folder(option: str, path: Path) -> None:
    """A folder that exists and can be written, or can be made (it is not made here)."""
    from oetdm.daemon.cli import CommandError

    if path.exists():
        if not path.is_dir():
            raise CommandError(f"{option} {path}: exists and is not a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise CommandError(f"{option} {path}: not writable by this user")
        return
    parent = _existing_parent(path)
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise CommandError(f"{option} {path}: cannot be created ({parent} is not a writable folder)")


def _check_file_target(option: str, path: Path) -> None:
    from oetdm.daemon.cli import CommandError

    if path.exists() and not path.is_file():
        raise CommandError(f"{option} {path}: exists and is not a file")
    _check_folder(option, path.parent)


def _check_calibration(path: Path) -> None:
    """An existing calibration file must load; else its folder must take the one made."""
    from oetdm.daemon.cli import CommandError
    from oetdm.pipeline.calibration import Calibration

    if not path.exists():
        _check_file_target("--calibration", path)
        return
    try:
        Calibration.load(path)
    except Exception as exc:
        raise CommandError(f"--calibration {path}: cannot be loaded: {type(exc).__name__}: {exc}") from None


def _check_security(bus, allow_insecure: bool) -> None:
    """Refuse a non-loopback endpoint without authentication and an ACL, unless allowed
    explicitly (then the exposures are logged as warnings)."""
    from oetdm.daemon.cli import CommandError
    from oetdm.daemon.security import check_endpoint_security

    try:
        check_endpoint_security(bus, allow_insecure_network=allow_insecure)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
