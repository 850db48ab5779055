"""A bus-only daemon for the probe tests (``python tests/probe_daemon.py PORT [MAX_MESSAGE
[USERS_FILE]]``):
the real :class:`daemon.bus.Bus` with ``status`` and ``swap`` handlers on loopback, in its
own process so that its memory can be read from ``/proc``. Prints ``ready`` once serving."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import anyio  # noqa: E402
from oetdm.daemon.bus import Bus, BusConfig  # noqa: E402
from oetdm.daemon.logs import configure_logging  # noqa: E402
from oetdm.daemon.state import StateMachine  # noqa: E402


async def main(port: int, max_message: int | None, users: str | None) -> None:
    kw: dict = {} if max_message is None else {"max_message_bytes": max_message}
    if users:
        kw["users_file"] = Path(users)
    async with Bus(BusConfig.on_port(port, rig="probe", **kw), state=StateMachine()) as bus:

        async def status(_req):
            return {"daemon": "probe"}

        async def swap(_req):
            return {"started": "swap"}

        bus.on("status", status)
        bus.on("swap", swap)
        async with anyio.create_task_group() as tg:
            await tg.start(bus.serve)
            print("ready", flush=True)
            await anyio.to_thread.run_sync(sys.stdin.read)  # until the test closes stdin
            tg.cancel_scope.cancel()


if __name__ == "__main__":
    configure_logging(level="warning")
    argv = sys.argv[1:] + [""] * 2
    anyio.run(main, int(argv[0]), int(argv[1]) if argv[1] else None, argv[2] or None)
