"""``oetdm client``: talk to a running daemon over Zenoh (client mode, never hangs).

    oetdm client [--connect tcp/127.0.0.1:7447] [--rig rig0] state
    oetdm client watch [--count N] [--duration S]      # live state, one line per change
    oetdm client events [--count N] [--duration S]     # transitions, JSON lines
    oetdm client VERB ['{"json": "payload"}']          # a command; prints the JSON reply

Exit codes: 0 ok, 1 the daemon refused (``"ok": false``), 3 no reply (daemon absent or
access denied: an ACL-denied client gets zero replies, not an error), 4 more than one
answer (something besides the daemon answers on the rig's keys: none is shown as the
daemon's, each goes to stderr with the id of the session that sent it).

The client logs in with the local operator credential when there is one
(:mod:`daemon.credentials`; ``--credentials FILE``). Replies are not consolidated: Zenoh
would keep only one of several answers, and an impersonator's could be the one kept.
Samples it cannot parse are reported on stderr and skipped.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

NO_REPLY = "no reply: daemon absent or access denied"
EXIT_REFUSED = 1
EXIT_NO_REPLY = 3
EXIT_MANY_REPLIES = 4


class ManyReplies(list):
    """More than one answer to one query: ``[(replier id, reply dict), ...]``."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("client", help="query or command a running daemon over Zenoh")
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="Zenoh endpoint of the daemon")
    p.add_argument("--rig", default="rig0", help="rig name (key prefix oetdm/RIG)")
    p.add_argument(
        "--zenoh-config", default=None, help="client session config (json5, e.g. with credentials); replaces --connect"
    )
    p.add_argument(
        "--credentials",
        type=Path,
        default=None,
        help="users dictionary to log in from (default $OETDM_CREDENTIALS, "
        "/var/lib/oetdm/local-users.txt, or ~/.local/state/oetdm/local-users.txt)",
    )
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the connection and for a reply")
    p.add_argument("--count", type=int, default=0, help="watch/events: stop after N messages")
    p.add_argument("--duration", type=float, default=0.0, help="watch/events: stop after S seconds")
    p.add_argument("--json", action="store_true", help="watch: print raw JSON lines")
    p.add_argument("action", help="state | watch | events | a command verb (swap, pause, ...)")
    p.add_argument("payload", nargs="?", default="", help="JSON object for a command")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import zenoh
    from oetdm.daemon.bus import BusError, client_config, key_prefix
    from oetdm.daemon.cli import CommandError

    try:
        prefix = key_prefix(args.rig)
    except BusError as exc:
        raise CommandError(str(exc)) from None
    if args.timeout <= 0:
        raise CommandError(f"--timeout must be > 0 s, got {args.timeout}")
    from oetdm.daemon.bus import bound_messages
    from oetdm.daemon.credentials import CredentialsError

    where, credential = args.connect, None
    try:
        if args.zenoh_config:
            config = bound_messages(zenoh.Config.from_file(args.zenoh_config))
            where = _connect_endpoints(config, args.zenoh_config)
        else:
            credential = _login(args)
            # a login found by itself is refused by a daemon that asks for none only after
            # the connect timeout: keep that attempt short, the fallback below has the full one
            first = args.timeout if args.credentials is not None else min(args.timeout, 2.0)
            config = client_config(args.connect, first, credential)
    except (OSError, CredentialsError, zenoh.ZError) as exc:
        raise CommandError(f"{args.zenoh_config or '--credentials'}: {exc}") from None
    try:
        session = zenoh.open(config)
    except zenoh.ZError:
        session = None
    if session is None and credential is not None and args.credentials is None:
        # A login found by default is refused by a daemon that asks for none (oetdm demo,
        # a Bus opened in a test): try once without it. Given explicitly, it is not dropped.
        try:
            session = zenoh.open(client_config(args.connect, args.timeout))
        except zenoh.ZError:
            session = None
    if session is None:
        print(f"{NO_REPLY} (cannot connect to {where})", file=sys.stderr)
        return EXIT_NO_REPLY
    try:
        if args.action == "state":
            return _print_reply(query(session, f"{prefix}/state", None, args.timeout), prefix)
        if args.action in ("watch", "events"):
            return _follow(session, prefix, args)
        reply = query(session, f"{prefix}/cmd/{args.action}", args.payload, args.timeout)
        return _print_reply(reply, prefix)
    finally:
        session.close()


def _login(args: argparse.Namespace) -> Any:
    """The credential to log in with: ``--credentials``, else ``$OETDM_CREDENTIALS``, else
    the default file (:func:`daemon.credentials.client_credential`)."""
    from oetdm.daemon.credentials import client_credential

    return client_credential(args.credentials)


def _connect_endpoints(config: Any, source: str) -> str:
    try:
        value = json.loads(config.get_json("connect/endpoints"))
    except Exception:
        return f"the endpoints of {source}"
    if isinstance(value, dict):
        value = value.get("client") or []
    return ", ".join(map(str, value)) or f"the endpoints of {source}"


def _reply_dict(reply: Any) -> dict:
    sample = reply.ok if reply.ok is not None else reply.err
    raw = sample.payload.to_bytes()
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError):
        return {"ok": False, "error": f"reply is not JSON: {raw[:80]!r}"}
    return data if isinstance(data, dict) else {"ok": False, "error": f"reply is not an object: {raw[:80]!r}"}


def _replier(reply: Any) -> str:
    try:
        return str(reply.replier_id)
    except Exception:
        return "?"


def query(session: Any, key: str, payload: str | bytes | None, timeout_s: float) -> dict | ManyReplies | None:
    """The one reply to a ``get`` as a dict (error replies too), None within ``timeout_s``
    when nobody answers, or :class:`ManyReplies` when more than one session answered (no
    consolidation: each answer is kept, none is taken for the daemon's)."""
    import zenoh

    kwargs: dict[str, Any] = {"timeout": timeout_s, "consolidation": zenoh.ConsolidationMode.NONE}
    if payload:
        kwargs["payload"] = payload.encode() if isinstance(payload, str) else payload
    replies = [(_replier(r), _reply_dict(r)) for r in session.get(key, **kwargs)]
    if not replies:
        return None
    if len(replies) > 1:
        return ManyReplies(replies)
    return replies[0][1]


def _print_reply(reply: dict | ManyReplies | None, prefix: str | None = None) -> int:
    if reply is None:
        # The daemon logs its key prefix ("bus open", prefix=...): a daemon of another rig
        # name (deploy/rig.sim.toml's is sim0) answers there, not here.
        asked = f" (asked under {prefix}/; another rig's name: --rig NAME)" if prefix else ""
        print(NO_REPLY + asked, file=sys.stderr)
        return EXIT_NO_REPLY
    if isinstance(reply, ManyReplies):
        print(
            f"{len(reply)} answers, from {len({r for r, _ in reply})} sessions: something besides the "
            f"daemon answers on this key; none is shown as the daemon's",
            file=sys.stderr,
        )
        for replier, body in reply:
            print(f"  from {replier}: {json.dumps(body)[:400]}", file=sys.stderr)
        return EXIT_MANY_REPLIES
    print(json.dumps(reply))
    return 0 if reply.get("ok", True) else EXIT_REFUSED


def _sample_dict(raw: bytes) -> dict | None:
    """A published sample as a dict, or None (said on stderr) when it is not a JSON object."""
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError):
        data = None
    if not isinstance(data, dict):
        print(f"skipped a sample that is not a JSON object: {raw[:80]!r}", file=sys.stderr, flush=True)
        return None
    return data


def _shown(show: Callable[[dict], str], data: dict) -> str:
    """``show(data)``, or the raw JSON when the message does not have the expected shape."""
    try:
        return show(data)
    except Exception:
        return "unexpected message: " + json.dumps(data, default=str)[:400]


def format_state(state: dict) -> str:
    """One human line per state snapshot."""
    stage = f"/{state['stage']}" if state.get("stage") else ""
    run = f" run {state['run_id']}" if state.get("run_id") else ""
    fault = f" fault: {state['last_fault']['reason']}" if state.get("last_fault") else ""
    progress = f" {json.dumps(state['progress'])}" if state.get("progress") else ""
    return f"seq {state.get('seq')}: {state.get('state')}{stage}{run}{progress}{fault}"


def _follow(session: Any, prefix: str, args: argparse.Namespace) -> int:
    """``watch`` (state) or ``events``: print messages until count/duration/Ctrl-C."""
    watch = args.action == "watch"
    key = f"{prefix}/state" if watch else f"{prefix}/events"
    inbox: queue.Queue[bytes] = queue.Queue(maxsize=1000)

    def on_sample(sample: Any) -> None:
        try:
            inbox.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            pass

    show: Callable[[dict], str] = format_state if watch and not args.json else json.dumps
    sub = session.declare_subscriber(key, on_sample)
    try:
        current = query(session, f"{prefix}/state", None, args.timeout)
        if current is None or isinstance(current, ManyReplies):
            return _print_reply(current, prefix)
        last_seq = -1
        if watch:
            print(_shown(show, current), flush=True)
            last_seq = current.get("seq", -1) if isinstance(current.get("seq"), int) else -1
        n = 1 if watch else 0
        end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
        while not args.count or n < args.count:
            remaining = end - time.monotonic()
            if remaining <= 0:
                break
            try:
                raw = inbox.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                continue
            data = _sample_dict(raw)
            if data is None:
                continue
            seq = data.get("seq", -1) if isinstance(data.get("seq", -1), int) else -1
            if watch and seq <= last_seq:
                continue  # already shown (the initial state raced a publication)
            last_seq = max(seq, last_seq)
            print(_shown(show, data), flush=True)
            n += 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        sub.undeclare()
