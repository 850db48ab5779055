"""The Zenoh bus: state, events and preview frames out; validated commands in.

Key space (DESIGN §5), ``{prefix}`` = ``oetdm/{rig}``:

- ``{prefix}/state``  — every state snapshot, JSON; a ``get`` on it returns the latest one;
- ``{prefix}/events`` — every state transition / stage change, JSON;
- ``{prefix}/frame``  — preview frames: raw 8-bit pixels, attachment JSON ``{"shape", "dtype", "t"}``;
- ``{prefix}/alive``  — a liveliness token held while the bus is open;
- ``{prefix}/cmd/{verb}`` — commands, answered with JSON ``{"ok": bool, "error": str|null, ...}``.

Zenoh calls the queryable on its own threads; the callback only hands the query to the
event loop with ``loop.call_soon_threadsafe`` into a bounded buffer (full buffer: an
immediate "busy" reply). :meth:`Bus.serve` validates each query (:mod:`daemon.requests`),
checks the verb against the state machine, awaits the registered async handler and replies.
Commands are handled one at a time, in arrival order; handlers should return promptly
(start work, do not wait for it). Needs the asyncio backend of anyio.
"""

from __future__ import annotations

import asyncio
import json
import math
import socket
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import anyio
import anyio.abc
import numpy as np
import structlog
import zenoh
from oetdm.daemon.requests import Limits, Request, RequestError, parse_command
from oetdm.daemon.state import CommandRefused, StateEvent, StateMachine, StateSnapshot, TransitionError

log = structlog.get_logger(__name__)

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: Zenoh's largest message a session takes in (``transport/link/rx/max_message_size``).
#: Zenoh's own default is 1 GiB, so a 256 MiB query was held whole before the 64 KiB check
#: of a command; 1 MiB is above every message the bus carries (a preview frame: 256 KiB).
MAX_MESSAGE_BYTES = 2**20
ZENOH_DEFAULT_MAX_MESSAGE = 2**30
Handler = Callable[[Request], Awaitable[Mapping[str, Any] | None]]
_FORBIDDEN_IN_RIG = set("/*$?#")


class BusError(RuntimeError):
    """The bus could not be opened or used."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that the system had free a moment ago (another process may
    take it before it is used: bind it and retry on failure where that matters)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def key_prefix(rig: str) -> str:
    """``oetdm/{rig}``; the rig name must be one plain key chunk."""
    if not rig or set(rig) & _FORBIDDEN_IN_RIG or rig.strip() != rig:
        raise BusError(f"rig name must be a non-empty key chunk without / * $ ? # or spaces, got {rig!r}")
    return f"oetdm/{rig}"


@dataclass(frozen=True)
class BusConfig:
    """How to open the session. ``zenoh_config_file`` (json5), when given, replaces
    mode/listen/connect/scouting entirely."""

    rig: str = "rig0"
    mode: str = "peer"
    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    zenoh_config_file: Path | None = None
    #: Queued commands before further ones get a "busy" reply.
    query_buffer: int = 32
    #: A handler taking longer gets an error reply (the handler is cancelled), s.
    handler_timeout_s: float = 5.0
    limits: Limits = field(default_factory=Limits)
    #: Largest Zenoh message taken in; a config file that leaves Zenoh's default gets this.
    max_message_bytes: int = MAX_MESSAGE_BYTES
    #: Zenoh users dictionary (``user:password`` lines): every session that connects must
    #: log in (``oetdm run`` sets it; see :mod:`daemon.credentials`). None: no login.
    users_file: Path | None = None

    @property
    def prefix(self) -> str:
        return key_prefix(self.rig)

    @classmethod
    def on_port(cls, port: int, **kw: Any) -> BusConfig:
        """Peer mode listening on ``tcp/127.0.0.1:{port}`` (tests pick free ports)."""
        return cls(listen=(f"tcp/127.0.0.1:{port}",), **kw)

    def zenoh_config(self) -> zenoh.Config:
        if self.zenoh_config_file is not None:
            cfg = zenoh.Config.from_file(str(self.zenoh_config_file))
            return bound_messages(cfg, self.max_message_bytes)
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        cfg.insert_json5("transport/link/rx/max_message_size", str(int(self.max_message_bytes)))
        if self.users_file is not None:
            cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(self.users_file)))
        return cfg

    def endpoints(self) -> list[str]:
        """The endpoints the session listens on (from the config file when there is one)."""
        if self.zenoh_config_file is None:
            return list(self.listen)
        try:
            cfg = self.zenoh_config()
            value = json.loads(cfg.get_json("listen/endpoints"))
            mode = json.loads(cfg.get_json("mode")) or "peer"
        except Exception:
            return [f"(from {self.zenoh_config_file})"]
        if isinstance(value, dict):  # Zenoh's defaults: one list per mode
            value = value.get(mode) or []
        return [str(v) for v in value or []]


def bound_messages(cfg: zenoh.Config, max_bytes: int = MAX_MESSAGE_BYTES) -> zenoh.Config:
    """``cfg`` with ``transport/link/rx/max_message_size`` set to ``max_bytes`` unless the
    config already chose a bound of its own (anything but Zenoh's 1 GiB default)."""
    try:
        current = int(json.loads(cfg.get_json("transport/link/rx/max_message_size")))
    except Exception:
        current = ZENOH_DEFAULT_MAX_MESSAGE
    if current >= ZENOH_DEFAULT_MAX_MESSAGE:
        cfg.insert_json5("transport/link/rx/max_message_size", str(int(max_bytes)))
    return cfg


def client_config(connect: str | list[str], timeout_s: float = 2.0, credential: Any = None) -> zenoh.Config:
    """Client mode connecting to ``connect``; ``zenoh.open`` fails after ``timeout_s`` when
    nobody answers (used by ``oetdm client`` and tests). ``credential`` (``.user``,
    ``.password``): log in to a daemon that asks for a password."""
    endpoints = [connect] if isinstance(connect, str) else list(connect)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(endpoints))
    cfg.insert_json5("connect/timeout_ms", str(max(1, int(timeout_s * 1000))))
    cfg.insert_json5("connect/exit_on_failure", "true")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    if credential is not None:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(credential.user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(credential.password))
    return cfg


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    return str(value)


def dumps(data: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes (numpy values converted, non-finite floats as null)."""
    return json.dumps(_finite(data), default=_json_default, separators=(",", ":")).encode()


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def error_reply(message: str) -> dict[str, Any]:
    return {"ok": False, "error": message}


@dataclass
class BusCounters:
    """What the bus has seen since it opened."""

    queries: int = 0
    replied_ok: int = 0
    replied_error: int = 0
    busy: int = 0
    states: int = 0
    events: int = 0
    frames: int = 0


class Bus:
    """One Zenoh session for the daemon. Use ``async with Bus(cfg) as bus:`` then run
    ``await bus.serve()`` in a task."""

    def __init__(self, config: BusConfig = BusConfig(), state: StateMachine | None = None) -> None:
        self.config = config
        self.prefix = config.prefix
        self.state = state
        self.counters = BusCounters()
        self._handlers: dict[str, Handler] = {}
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._latest_state: bytes | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._send, self._recv = anyio.create_memory_object_stream[zenoh.Query](config.query_buffer)
        self._remove_listener: Callable[[], None] | None = None

    # ---------------------------------------------------------------- lifecycle
    def on(self, verb: str, handler: Handler) -> None:
        """Register the async handler of ``verb``; it gets the parsed request and returns
        extra reply fields (or None). Raise to refuse: the message becomes ``error``."""
        self._handlers[verb] = handler

    async def open(self) -> Bus:
        """Open the session and declare publishers, the liveliness token and queryables."""
        if self._session is not None:
            return self
        self._loop = asyncio.get_running_loop()
        try:
            session = await anyio.to_thread.run_sync(zenoh.open, self.config.zenoh_config())
        except zenoh.ZError as exc:
            raise BusError(f"cannot open the Zenoh session ({self.config.endpoints()}): {exc}") from exc
        self._session = session
        try:
            json_enc = zenoh.Encoding.APPLICATION_JSON
            p = self.prefix
            self._pubs["state"] = session.declare_publisher(f"{p}/state", encoding=json_enc)
            self._pubs["events"] = session.declare_publisher(
                f"{p}/events", encoding=json_enc, congestion_control=zenoh.CongestionControl.BLOCK
            )
            self._pubs["frame"] = session.declare_publisher(f"{p}/frame")
            self._declared.append(session.liveliness().declare_token(f"{p}/alive"))
            self._declared.append(session.declare_queryable(f"{p}/cmd/*", self._on_query))
            self._declared.append(session.declare_queryable(f"{p}/state", self._on_state_query))
        except BaseException:
            self.close()
            raise
        if self.state is not None:
            self._remove_listener = self.attach(self.state)
        log.info(
            "bus open",
            prefix=p,
            listen=self.config.endpoints(),
            config=str(self.config.zenoh_config_file or "built in"),
        )
        return self

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent, synchronous so it can
        run in ``finally`` under cancellation)."""
        if self._remove_listener is not None:
            self._remove_listener()
            self._remove_listener = None
        self._send.close()
        self._drain_queued("daemon shutting down")
        session, self._session = self._session, None
        if session is None:
            return
        try:
            for obj in reversed(self._declared):
                try:
                    obj.undeclare()
                except Exception as exc:  # the session is closed next anyway
                    log.debug("undeclare failed on close", error=repr(exc))
            self._declared.clear()
            self._pubs.clear()
        finally:
            session.close()
            log.info("bus closed", prefix=self.prefix)

    async def __aenter__(self) -> Bus:
        return await self.open()

    async def __aexit__(self, *exc: Any) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusError("bus is not open")
        return self._session

    # ---------------------------------------------------------------- publishing
    def attach(self, machine: StateMachine) -> Callable[[], None]:
        """Publish every change of ``machine`` (state always, events except progress);
        publishes the current state at once. Returns the remover."""

        def on_change(event: StateEvent, snap: StateSnapshot) -> None:
            self.publish_state(snap)
            if event.kind != "progress":
                self.publish_event(event)

        self.publish_state(machine.snapshot)
        return machine.add_listener(on_change)

    def publish_state(self, snapshot: StateSnapshot | Mapping[str, Any]) -> None:
        data = snapshot.to_json() if isinstance(snapshot, StateSnapshot) else snapshot
        payload = dumps(data)
        self._latest_state = payload
        if "state" in self._pubs:
            self._pubs["state"].put(payload)
            self.counters.states += 1

    def publish_event(self, event: StateEvent | Mapping[str, Any]) -> None:
        data = event.to_json() if isinstance(event, StateEvent) else event
        if "events" in self._pubs:
            self._pubs["events"].put(dumps(data))
            self.counters.events += 1

    def publish_frame(self, preview: np.ndarray, t: float) -> None:
        """Publish an 8-bit preview (rows × cols [× channels]); ``t`` monotonic seconds."""
        if "frame" not in self._pubs:
            return
        img = np.ascontiguousarray(preview)
        meta = {"shape": list(img.shape), "dtype": str(img.dtype), "t": t}
        self._pubs["frame"].put(img.tobytes(), attachment=dumps(meta))
        self.counters.frames += 1

    # ---------------------------------------------------------------- commands
    async def serve(self, *, task_status: anyio.abc.TaskStatus[None] = anyio.TASK_STATUS_IGNORED) -> None:
        """Answer queued commands until cancelled or the bus closes."""
        task_status.started()
        async with self._recv.clone() as queries:
            async for query in queries:
                await self._answer(query)

    async def dispatch(self, verb: str, payload: bytes | None) -> dict[str, Any]:
        """Validate and run one command; always returns the reply dict."""
        try:
            request = parse_command(verb, payload, self.config.limits)
            if self.state is not None:
                self.state.check_command(verb, mutating=request.mutating)
            handler = self._handlers.get(verb)
            if handler is None:
                return error_reply(f"{verb}: not served by this daemon")
            with anyio.fail_after(self.config.handler_timeout_s):
                result = await handler(request)
        except (RequestError, CommandRefused, TransitionError) as exc:
            return error_reply(str(exc))
        except TimeoutError:
            return error_reply(f"{verb}: no answer within {self.config.handler_timeout_s:g} s")
        except Exception as exc:
            log.exception("command handler failed", verb=verb)
            return error_reply(f"{verb}: internal error: {type(exc).__name__}: {exc}")
        extra = {k: v for k, v in (result or {}).items() if k not in ("ok", "error")}
        return {"ok": True, "error": None, **extra}

    async def _answer(self, query: zenoh.Query) -> None:
        try:
            key = str(query.key_expr)
            verb = key.rsplit("/", 1)[-1]
            if "*" in key or "$" in key:
                self._reply_error_raw(query, f"verb: a command needs a concrete key {self.prefix}/cmd/VERB, got {key}")
                return
            raw = self._payload_bytes(query)
            reply = error_reply(raw) if isinstance(raw, str) else await self.dispatch(verb, raw)
            self._reply(query, key, reply)
        except Exception:
            log.exception("failed to answer a query")
        finally:
            query.drop()

    def _payload_bytes(self, query: zenoh.Query) -> bytes | None | str:
        """The payload, or an error message when it is over the size limit."""
        payload = query.payload
        if payload is None:
            return None
        limit = self.config.limits.max_payload_bytes
        size = len(payload)  # before any copy into Python
        if size > limit:
            return f"payload: expected at most {limit} bytes, got {size}"
        return payload.to_bytes()

    def _reply(self, query: zenoh.Query, key: str, reply: Mapping[str, Any]) -> None:
        query.reply(key, dumps(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
        if reply.get("ok"):
            self.counters.replied_ok += 1
        else:
            self.counters.replied_error += 1

    def _reply_error_raw(self, query: zenoh.Query, message: str) -> None:
        query.reply_err(dumps(error_reply(message)), encoding=zenoh.Encoding.APPLICATION_JSON)
        self.counters.replied_error += 1

    # ---- zenoh threads -> loop
    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: hand the query to the loop, nothing else."""
        loop = self._loop
        try:
            if loop is None or loop.is_closed():
                raise RuntimeError("no loop")
            loop.call_soon_threadsafe(self._enqueue, query)
        except RuntimeError:
            self._reply_error_raw(query, "daemon shutting down")
            query.drop()

    def _enqueue(self, query: zenoh.Query) -> None:
        """Loop thread: queue the query or answer "busy" at once."""
        self.counters.queries += 1
        try:
            self._send.send_nowait(query)
        except anyio.WouldBlock:
            self.counters.busy += 1
            self._reply_now(query, "busy: too many queued commands, try again")
        except (anyio.ClosedResourceError, anyio.BrokenResourceError):
            self._reply_now(query, "daemon shutting down")

    def _reply_now(self, query: zenoh.Query, message: str) -> None:
        try:
            key = str(query.key_expr)
            if "*" in key or "$" in key:
                self._reply_error_raw(query, message)
            else:
                self._reply(query, key, error_reply(message))
        finally:
            query.drop()

    def _drain_queued(self, message: str) -> None:
        while True:
            try:
                query = self._recv.receive_nowait()
            except (anyio.WouldBlock, anyio.EndOfStream, anyio.ClosedResourceError):
                return
            self._reply_now(query, message)

    def _on_state_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: answer with the latest state bytes (an immutable snapshot; no loop
        involvement needed)."""
        try:
            latest = self._latest_state
            if latest is not None:
                query.reply(f"{self.prefix}/state", latest, encoding=zenoh.Encoding.APPLICATION_JSON)
        finally:
            query.drop()
