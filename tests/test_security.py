"""The endpoint check refuses unprotected network exposure; the Rerun bind stays on loopback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh
from oetdm.daemon.bus import BusConfig
from oetdm.daemon.security import (
    InsecureNetworkError,
    check_endpoint_security,
    check_loopback_bind,
    endpoint_exposure,
    network_exposures,
    security_problems,
    security_warnings,
)

TEMPLATES = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


def config(**settings: object) -> zenoh.Config:
    """A zenoh.Config from ``key__path=value`` settings (``__`` stands for ``/``)."""
    cfg = zenoh.Config()
    for key, value in settings.items():
        cfg.insert_json5(key.replace("__", "/"), json.dumps(value))
    return cfg


def test_refuses_all_interfaces_without_auth() -> None:
    with pytest.raises(InsecureNetworkError) as err:
        check_endpoint_security(BusConfig(listen=("tcp/0.0.0.0:7447",)))
    msg = str(err.value)
    assert "tcp/0.0.0.0:7447 (all interfaces) accepts connections without authentication" in msg
    assert "rig-auth.json5" in msg and "--allow-insecure-network" in msg


@pytest.mark.parametrize(
    "endpoint",
    ["tcp/[::]:7447", "tcp/192.168.1.20:7447", "udp/10.0.0.2:7447", "tls/0.0.0.0:7447", "ws/0.0.0.0:8000", "tcp/:7447"],
)
def test_non_loopback_listeners_are_refused(endpoint: str) -> None:
    with pytest.raises(InsecureNetworkError, match="without authentication"):
        check_endpoint_security(BusConfig(listen=(endpoint,)))


def test_accepts_loopback_and_local_links() -> None:
    check_endpoint_security(BusConfig())  # the default: tcp/127.0.0.1:7447
    check_endpoint_security(
        BusConfig(
            listen=("tcp/[::1]:7447", "tcp/localhost:7448", "tcp/127.0.0.2:7449", "unixsock-stream/tmp/oetdm.sock"),
            connect=("tcp/127.0.0.1:7450",),
        )
    )


def test_zenoh_defaults_are_exposed() -> None:
    """A config that sets nothing listens on every interface and scouts by multicast."""
    found = {(e.setting, e.value) for e in network_exposures(zenoh.Config())}
    assert ("listen/endpoints", "tcp/[::]:0") in found
    assert ("scouting/multicast/enabled", "true") in found
    with pytest.raises(InsecureNetworkError):
        check_endpoint_security(zenoh.Config())


def test_multicast_scouting_and_remote_connect_need_the_acl() -> None:
    problems = security_problems(BusConfig(multicast_scouting=True))
    assert problems and "access_control is not enabled" in problems[0]
    problems = security_problems(BusConfig(connect=("tcp/10.1.2.3:7447",)))
    assert problems and "connect/endpoints tcp/10.1.2.3:7447" in problems[0]


def _with_users(template: str, tmp_path: Path, users: str = "ana:secret\n") -> Path:
    """The template with its users dictionary at a real file holding ``users``."""
    dictionary = tmp_path / "users.txt"
    dictionary.write_text(users)
    text = (TEMPLATES / template).read_text().replace("/etc/oetdm/zenoh/users.txt", str(dictionary))
    path = tmp_path / template
    path.write_text(text)
    return path


@pytest.mark.parametrize("template", ["rig-auth.json5", "rig-mtls.json5"])
def test_accepts_the_shipped_authenticated_templates(template: str, tmp_path: Path) -> None:
    path = _with_users(template, tmp_path)
    assert network_exposures(path)  # they do listen on 0.0.0.0
    check_endpoint_security(path)
    check_endpoint_security(BusConfig(zenoh_config_file=path))


@pytest.mark.parametrize("users", ["", "# nobody yet\n\n", None])
def test_an_empty_or_missing_users_dictionary_is_no_authentication(users, tmp_path: Path) -> None:
    """Zenoh lets every session in when the dictionary has no user (the probe found the
    start-up check passing on an empty file)."""
    path = _with_users("rig-auth.json5", tmp_path, users or "")
    if users is None:
        (tmp_path / "users.txt").unlink()
    problems = security_problems(path)
    assert len(problems) == 1 and "accepts connections without authentication" in problems[0], problems
    assert "has no user:password line" in problems[0]
    with pytest.raises(InsecureNetworkError):
        check_endpoint_security(path)


def test_password_auth_without_acl_is_refused(tmp_path: Path) -> None:
    (tmp_path / "users.txt").write_text("ben:pw\n")
    cfg = config(
        mode="peer",
        listen__endpoints=["tcp/0.0.0.0:7447"],
        scouting__multicast__enabled=False,
        transport__auth__usrpwd__dictionary_file=str(tmp_path / "users.txt"),
    )
    assert security_problems(cfg) == [
        "listen/endpoints tcp/0.0.0.0:7447 (all interfaces) is reachable but access_control "
        'is not enabled with default_permission "deny"'
    ]
    cfg.insert_json5("access_control/enabled", "true")
    check_endpoint_security(cfg)
    assert any("do not encrypt" in w for w in security_warnings(cfg))


def test_mtls_protects_tls_endpoints_only() -> None:
    cfg = zenoh.Config.from_file(str(TEMPLATES / "rig-mtls.json5"))
    cfg.insert_json5("listen/endpoints", json.dumps(["tls/0.0.0.0:7447", "tcp/0.0.0.0:7448"]))
    assert security_problems(cfg) == [
        "listen/endpoints tcp/0.0.0.0:7448 (all interfaces) accepts connections without authentication"
    ]


def test_override_turns_the_refusal_into_a_warning() -> None:
    check_endpoint_security(BusConfig(listen=("tcp/0.0.0.0:7447",)), allow_insecure_network=True)


def test_endpoint_parsing() -> None:
    assert endpoint_exposure("tcp/127.0.0.1:7447#iface=lo") is None
    assert endpoint_exposure("tcp/[::ffff:127.0.0.1]:7447") is None
    assert endpoint_exposure("serial//dev/ttyUSB0#baudrate=115200") is None
    assert endpoint_exposure("tcp/0.0.0.0:7447?prio=1") == "all interfaces"
    assert "not resolvable" in endpoint_exposure("tcp/no-such-host.invalid:7447")


@pytest.mark.parametrize("host", ["127.0.0.1", "::1", "localhost", "127.0.0.53"])
def test_loopback_bind_accepted(host: str) -> None:
    assert check_loopback_bind(host) == host


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.5", "rig-pc"])
def test_non_loopback_bind_refused(host: str) -> None:
    with pytest.raises(InsecureNetworkError, match="SSH tunnel"):
        check_loopback_bind(host)
