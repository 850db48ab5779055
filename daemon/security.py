"""Refuse to expose the rig to the network without authentication.

:func:`check_endpoint_security` reads the daemon's Zenoh session config (defaults resolved by
Zenoh itself: a peer without ``listen/endpoints`` listens on ``tcp/[::]:0``, multicast scouting
is on unless turned off) and raises :class:`InsecureNetworkError` when something reaches
beyond this host and is not protected:

- a **listen** endpoint on a non-loopback address (``0.0.0.0``, ``[::]``, a LAN address or
  name) needs authentication of whoever connects (``transport/auth/usrpwd/dictionary_file``,
  ``transport/auth/pubkey/known_keys_file``, or for ``tls/``/``quic/`` endpoints
  ``transport/link/tls`` with ``enable_mtls: true`` and a ``root_ca_certificate``) **and** an
  ACL that denies by default (``access_control.enabled``, ``default_permission: "deny"``):
  without the ACL every authenticated user could command the rig;
- a non-loopback **connect** endpoint and **multicast scouting** put the daemon in sessions
  with remotes it did not authenticate: they need the default-deny ACL.

``allow_insecure_network=True`` (the ``--allow-insecure-network`` flag) turns the refusal into
a logged warning. :func:`check_loopback_bind` does the same job, without an override, for the
Rerun live-viewing server, which has no authentication at all.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog
import zenoh

log = structlog.get_logger(__name__)

#: Link protocols that never leave the host.
LOCAL_PROTOCOLS = frozenset({"unixsock-stream", "unixpipe", "serial", "vsock"})
#: Link protocols whose peers the TLS settings authenticate (with ``enable_mtls``).
TLS_PROTOCOLS = frozenset({"tls", "quic"})
LOOPBACK_NAMES = frozenset({"localhost", "localhost.localdomain", "ip6-localhost"})
TEMPLATES_HINT = "user/password (deploy/zenoh/rig-auth.json5) or mTLS (deploy/zenoh/rig-mtls.json5) with an ACL"


class InsecureNetworkError(ValueError):
    """The session (or a viewer bind) would reach the network unprotected (a bad config)."""


@dataclass(frozen=True)
class Exposure:
    """One way the session reaches beyond this host."""

    setting: str  # "listen/endpoints", "connect/endpoints" or "scouting/multicast/enabled"
    value: str  # the endpoint, or "true"
    reason: str  # e.g. "all interfaces", "address 192.168.1.5"


@dataclass(frozen=True)
class SessionProtection:
    """What the session config does to keep strangers out."""

    password_auth: bool  # usrpwd dictionary: every incoming link must log in
    pubkey_auth: bool  # pubkey known keys: every incoming link must prove its key
    mtls: bool  # tls/quic links need a client certificate from the CA
    acl_default_deny: bool

    def authenticates(self, protocol: str) -> bool:
        """Whether an incoming link of ``protocol`` must authenticate."""
        return self.password_auth or self.pubkey_auth or (self.mtls and protocol in TLS_PROTOCOLS)


# ------------------------------------------------------------------ reading the config
def as_zenoh_config(source: Any) -> zenoh.Config:
    """A ``zenoh.Config`` from one, a json5 file path, or anything with ``zenoh_config()``
    (``daemon.bus.BusConfig``)."""
    if isinstance(source, zenoh.Config):
        return source
    if isinstance(source, (str, Path)):
        return zenoh.Config.from_file(str(source))
    make = getattr(source, "zenoh_config", None)
    if callable(make):
        return make()
    raise TypeError(f"expected a zenoh.Config, a json5 path or a BusConfig, got {type(source).__name__}")


def _get(cfg: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(cfg.get_json(key))
    except Exception:
        return None


def session_mode(cfg: zenoh.Config) -> str:
    return _get(cfg, "mode") or "peer"


def _endpoints(cfg: zenoh.Config, key: str, mode: str) -> list[str]:
    """Endpoints of ``listen``/``connect``: a list, or a per-mode table (Zenoh's defaults)."""
    value = _get(cfg, key)
    if isinstance(value, dict):
        value = value.get(mode) or []
    return [str(v) for v in value or []]


def dictionary_users(path: Any) -> int:
    """How many ``user:password`` lines the Zenoh users dictionary at ``path`` has (0 when
    it is missing, unreadable or empty: Zenoh then lets every session in)."""
    if not path:
        return 0
    try:
        lines = Path(str(path)).read_text().splitlines()
    except (OSError, UnicodeDecodeError):
        return 0
    return sum(
        1
        for ln in lines
        if ln.strip()
        and not ln.lstrip().startswith("#")
        and ln.partition(":")[0].strip()
        and ln.partition(":")[2].strip()
    )


def session_protection(cfg: zenoh.Config) -> SessionProtection:
    tls = _get(cfg, "transport/link/tls") or {}
    return SessionProtection(
        password_auth=dictionary_users(_get(cfg, "transport/auth/usrpwd/dictionary_file")) > 0,
        pubkey_auth=bool(_get(cfg, "transport/auth/pubkey/known_keys_file")),
        mtls=bool(tls.get("enable_mtls")) and bool(tls.get("root_ca_certificate")),
        acl_default_deny=bool(_get(cfg, "access_control/enabled"))
        and (_get(cfg, "access_control/default_permission") or "deny") == "deny",
    )


# ------------------------------------------------------------------ endpoints and hosts
def split_endpoint(endpoint: str) -> tuple[str, str]:
    """``proto/address?meta#config`` -> (proto, address)."""
    proto, _, rest = endpoint.partition("/")
    return proto.lower(), rest.split("#", 1)[0].split("?", 1)[0]


def endpoint_host(address: str) -> str:
    """The host of ``host:port`` or ``[v6]:port``."""
    if address.startswith("["):
        return address[1:].split("]", 1)[0]
    return address.rsplit(":", 1)[0] if address.count(":") == 1 else address


def host_exposure(host: str) -> str | None:
    """None when ``host`` is loopback only, else why it is reachable."""
    name = host.strip().lower().rstrip(".")
    if name in LOOPBACK_NAMES:
        return None
    try:
        ip = ipaddress.ip_address(name.split("%", 1)[0])
    except ValueError:
        return _name_exposure(name)
    if ip.is_unspecified:
        return "all interfaces"
    mapped = getattr(ip, "ipv4_mapped", None)
    return None if (mapped or ip).is_loopback else f"address {ip}"


def _name_exposure(name: str) -> str | None:
    if not name:
        return "all interfaces (no host)"
    try:
        infos = socket.getaddrinfo(name, None)
    except OSError:
        return f"host name {name!r} (not resolvable here; assumed reachable)"
    outside = sorted({str(i[4][0]) for i in infos if host_exposure(str(i[4][0])) is not None})  # inet: a str
    return f"host name {name!r} -> {', '.join(outside)}" if outside else None


def endpoint_exposure(endpoint: str) -> str | None:
    """None when ``endpoint`` stays on this host, else why it does not."""
    proto, address = split_endpoint(endpoint)
    if proto in LOCAL_PROTOCOLS:
        return None
    return host_exposure(endpoint_host(address))


def network_exposures(source: Any) -> list[Exposure]:
    """Every listen/connect endpoint and scouting setting that reaches beyond this host."""
    cfg = as_zenoh_config(source)
    mode = session_mode(cfg)
    found: list[Exposure] = []
    for key in ("listen/endpoints", "connect/endpoints"):
        for ep in _endpoints(cfg, key, mode):
            reason = endpoint_exposure(ep)
            if reason is not None:
                found.append(Exposure(key, ep, reason))
    if _get(cfg, "scouting/multicast/enabled") is not False:
        found.append(Exposure("scouting/multicast/enabled", "true", "discovers and joins peers on the local network"))
    return found


# ------------------------------------------------------------------ the checks
def security_problems(source: Any) -> list[str]:
    """What is exposed without protection, one sentence each (empty: safe)."""
    cfg = as_zenoh_config(source)
    guard = session_protection(cfg)
    problems: list[str] = []
    for exp in network_exposures(cfg):
        where = f"{exp.setting} {exp.value} ({exp.reason})"
        if exp.setting == "listen/endpoints" and not guard.authenticates(split_endpoint(exp.value)[0]):
            dictionary = _get(cfg, "transport/auth/usrpwd/dictionary_file")
            why = (
                f" (the users dictionary {dictionary} has no user:password line, or cannot be "
                f"read: Zenoh then lets anyone in)"
                if dictionary
                else ""
            )
            problems.append(f"{where} accepts connections without authentication{why}")
        elif not guard.acl_default_deny:
            problems.append(f'{where} is reachable but access_control is not enabled with default_permission "deny"')
    return problems


def security_warnings(source: Any) -> list[str]:
    """Weaknesses that do not stop the daemon (logged by :func:`check_endpoint_security`)."""
    cfg = as_zenoh_config(source)
    guard = session_protection(cfg)
    warnings: list[str] = []
    exposed = network_exposures(cfg)
    plain = [
        e.value for e in exposed if e.setting == "listen/endpoints" and split_endpoint(e.value)[0] not in TLS_PROTOCOLS
    ]
    if plain and guard.password_auth:
        warnings.append(f"{', '.join(plain)}: passwords authenticate but do not encrypt; use TLS on untrusted networks")
    if exposed and guard.acl_default_deny and _get(cfg, "transport/shared_memory/enabled"):
        warnings.append(
            "transport/shared_memory/enabled: local peers exchange large payloads through shared memory, outside TLS"
        )
    return warnings


def check_endpoint_security(zenoh_config: Any, *, allow_insecure_network: bool = False) -> None:
    """Raise :class:`InsecureNetworkError` when the session would reach the network
    unprotected; with ``allow_insecure_network`` log the problems as warnings instead.
    ``zenoh_config``: a ``zenoh.Config``, a json5 path or a ``BusConfig``."""
    cfg = as_zenoh_config(zenoh_config)
    for warning in security_warnings(cfg):
        log.warning("zenoh session", warning=warning)
    problems = security_problems(cfg)
    if not problems:
        return
    if allow_insecure_network:
        for problem in problems:
            log.warning("insecure network allowed explicitly", problem=problem)
        return
    raise InsecureNetworkError(
        "refusing to start: " + "; ".join(problems) + f". Configure {TEMPLATES_HINT}, keep "
        "every endpoint on 127.0.0.1 with scouting/multicast/enabled false, or pass "
        "--allow-insecure-network"
    )


def check_loopback_bind(host: str) -> str:
    """Return ``host`` if it is a loopback bind address (127.0.0.0/8, ``::1``, ``localhost``),
    else raise :class:`InsecureNetworkError`: the Rerun viewer server has no authentication,
    so remote viewing goes through an SSH tunnel (deploy/README.md)."""
    name = host.strip().lower()
    if name in LOOPBACK_NAMES:
        return host
    try:
        ip = ipaddress.ip_address(name)
    except ValueError:
        ip = None
    if ip is not None and ip.is_loopback:
        return host
    raise InsecureNetworkError(
        f"Rerun viewer bind address {host!r} is not loopback: the viewer server has no "
        f"authentication; bind 127.0.0.1 and reach it through an SSH tunnel "
        f"(ssh -L 9876:127.0.0.1:9876 rig-pc)"
    )
