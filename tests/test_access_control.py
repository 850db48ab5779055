"""Who may command the rig: the shipped Zenoh templates over real sessions on loopback.

The daemon side is ``daemon.bus.Bus`` opened from a filled-in copy of ``deploy/zenoh/rig-*.json5``
(in this process); every client is ``oetdm client`` in its own process. Credentials come from
``deploy/make_credentials.py``. A client the ACL denies gets zero replies, so ``oetdm client``
says "no reply: daemon absent or access denied" and exits 3; a client that cannot authenticate
never gets a session and says the same.

``oetdm client`` has no option for a session config file yet, so clients with credentials run
it with ``daemon.bus.client_config`` replaced by ``zenoh.Config.from_file(client.json5)`` (the
same command code, only the session's config differs).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import anyio
import pytest
import zenoh
from oetdm.daemon.bus import Bus, BusConfig, free_port
from oetdm.daemon.state import StateMachine

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
NO_REPLY = "no reply: daemon absent or access denied"
TIMEOUT_S = 1.5

WITH_CONFIG = """
import sys, zenoh, oetdm.daemon.bus
path = sys.argv[1]
oetdm.daemon.bus.client_config = lambda connect, timeout_s=2.0, credential=None: zenoh.Config.from_file(path)
from oetdm.daemon.cli import main
sys.exit(main(sys.argv[2:]))
"""

SPOOF = """
import sys, time, zenoh
session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
try:
    time.sleep(0.3)
    for key in ("oetdm/rig0/state", "oetdm/rig0/events"):
        session.put(key, b'{"spoof": true}')
    time.sleep(0.5)
finally:
    session.close()
print("sent")
"""


def stranger(endpoint: str, *args: str) -> list[str]:
    """Plain ``oetdm client`` with no credentials at all."""
    return [sys.executable, "-m", "oetdm", "client", "--connect", endpoint, "--timeout", str(TIMEOUT_S), *args]


def with_config(config: Path, *args: str) -> list[str]:
    """``oetdm client`` whose session comes from ``config`` (a client json5)."""
    return [sys.executable, "-c", WITH_CONFIG, str(config), "client", "--timeout", str(TIMEOUT_S), *args]


def make_credentials(*args: str) -> None:
    subprocess.run(
        [sys.executable, str(DEPLOY / "make_credentials.py"), *args],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )


def fill_template(name: str, dest: Path, replacements: dict[str, str]) -> Path:
    text = (DEPLOY / "zenoh" / name).read_text()
    for old, new in replacements.items():
        assert old in text, f"{old!r} not in {name}"
        text = text.replace(old, new)
    dest.write_text(text)
    return dest


@dataclass
class Outcome:
    results: dict[str, subprocess.CompletedProcess] = field(default_factory=dict)
    handled: list[str] = field(default_factory=list)
    received: list[dict] = field(default_factory=list)

    def assert_no_reply(self, label: str) -> None:
        proc = self.results[label]
        assert proc.returncode == 3, (label, proc.returncode, proc.stdout, proc.stderr)
        assert NO_REPLY in proc.stderr and proc.stdout == "", (label, proc.stderr)

    def reply(self, label: str) -> dict:
        proc = self.results[label]
        assert proc.returncode == 0, (label, proc.returncode, proc.stdout, proc.stderr)
        return json.loads(proc.stdout)


def serve_and_run(rig_config: Path, clients: dict[str, list[str]]) -> Outcome:
    """Serve the rig from ``rig_config`` with trivial handlers, run each client in turn."""
    out = Outcome()
    sm = StateMachine()

    async def status(request):
        out.handled.append("status")
        return {"state": sm.snapshot.state}

    async def swap(request):
        out.handled.append("swap")
        sm.transition("detecting", "swap", run_id="r1")
        return {"run_id": "r1"}

    async def abort(request):
        out.handled.append("abort")
        return {}

    def on_sample(sample: zenoh.Sample) -> None:
        out.received.append(json.loads(sample.payload.to_bytes()))

    async def main() -> None:
        async with Bus(BusConfig(rig="rig0", zenoh_config_file=rig_config), sm) as bus:
            for verb, handler in (("status", status), ("swap", swap), ("abort", abort)):
                bus.on(verb, handler)
            sub = bus.session.declare_subscriber("oetdm/rig0/**", on_sample)
            try:
                async with anyio.create_task_group() as tg:
                    await tg.start(bus.serve)
                    for label, argv in clients.items():
                        with anyio.fail_after(30):
                            out.results[label] = await anyio.run_process(argv, env=ENV, check=False, cwd=ROOT)
                        out.results[label].stdout = out.results[label].stdout.decode()
                        out.results[label].stderr = out.results[label].stderr.decode()
                    tg.cancel_scope.cancel()
            finally:
                sub.undeclare()

    anyio.run(main)
    return out


# ------------------------------------------------------------------ user/password + ACL
@pytest.fixture
def usrpwd(tmp_path: Path) -> tuple[Path, Path, str]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    creds = tmp_path / "zenoh"
    make_credentials(
        "users", "--out", str(creds), "--viewer", "viewer", "--operator", "operator", "--endpoint", endpoint
    )
    rig = fill_template(
        "rig-auth.json5",
        tmp_path / "rig.json5",
        {"/etc/oetdm/zenoh/users.txt": str(creds / "users.txt"), "tcp/0.0.0.0:7447": endpoint},
    )
    wrong = creds / "clients" / "operator-wrong.json5"
    text = (creds / "clients" / "operator.json5").read_text()
    wrong.write_text(text.replace('password: "', 'password: "x'))
    return rig, creds / "clients", endpoint


def test_password_acl_viewer_watches_operator_commands_strangers_refused(usrpwd) -> None:
    rig, clients, endpoint = usrpwd
    viewer, operator = clients / "viewer.json5", clients / "operator.json5"
    out = serve_and_run(
        rig,
        {
            "stranger swap": stranger(endpoint, "swap", '{"robots": 2}'),
            "stranger status": stranger(endpoint, "status"),
            "wrong password swap": with_config(clients / "operator-wrong.json5", "swap", "{}"),
            "viewer status": with_config(viewer, "status"),
            "viewer state": with_config(viewer, "state"),
            "viewer watch": with_config(viewer, "watch", "--count", "1", "--duration", "5"),
            "viewer swap": with_config(viewer, "swap", '{"robots": 2}'),
            "viewer abort": with_config(viewer, "abort", "{}"),
            "viewer spoof": [sys.executable, "-c", SPOOF, str(viewer)],
            "operator spoof": [sys.executable, "-c", SPOOF, str(operator)],
            "operator status": with_config(operator, "status"),
            "operator swap": with_config(operator, "swap", '{"robots": 2}'),
        },
    )
    for label in ("stranger swap", "stranger status", "wrong password swap", "viewer swap", "viewer abort"):
        out.assert_no_reply(label)
    assert "cannot connect" in out.results["stranger swap"].stderr  # no session at all
    assert out.reply("viewer status") == {"ok": True, "error": None, "state": "idle"}
    assert out.reply("viewer state")["state"] == "idle"
    assert out.results["viewer watch"].returncode == 0
    assert out.results["viewer watch"].stdout.startswith("seq 0: idle")
    assert out.reply("operator status")["ok"] is True
    assert out.reply("operator swap") == {"ok": True, "error": None, "run_id": "r1"}
    # Only the allowed commands reached a handler, in order; nobody could publish as the rig.
    assert out.handled == ["status", "status", "swap"]
    assert out.results["viewer spoof"].stdout.strip() == "sent"
    assert out.results["operator spoof"].stdout.strip() == "sent"
    assert not [m for m in out.received if m.get("spoof")]


# ------------------------------------------------------------------ mTLS + ACL by common name
@pytest.fixture
def mtls(tmp_path: Path) -> tuple[Path, Path, Path, str]:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    tls, other = tmp_path / "tls", tmp_path / "other-ca"
    make_credentials(
        "certs",
        "--out",
        str(tls),
        "--server-name",
        "localhost",
        "--client",
        "viewer",
        "--client",
        "operator",
        "--client",
        "mallory",
        "--endpoint",
        endpoint,
    )
    make_credentials(
        "certs", "--out", str(other), "--server-name", "localhost", "--client", "operator", "--endpoint", endpoint
    )
    rig = fill_template(
        "rig-mtls.json5", tmp_path / "rig.json5", {"/etc/oetdm/zenoh/tls": str(tls), "tls/0.0.0.0:7447": endpoint}
    )
    no_cert = tls / "clients" / "no-cert.json5"
    text = (tls / "clients" / "viewer.json5").read_text()
    no_cert.write_text(
        "\n".join(
            line
            for line in text.splitlines()
            if "connect_certificate" not in line and "connect_private_key" not in line
        )
    )
    return rig, tls / "clients", other / "clients", endpoint


def test_mtls_acl_by_certificate_common_name(mtls) -> None:
    rig, clients, other_ca, endpoint = mtls
    out = serve_and_run(
        rig,
        {
            "stranger status": stranger(endpoint, "status"),
            "no certificate status": with_config(clients / "no-cert.json5", "status"),
            "other CA operator swap": with_config(other_ca / "operator.json5", "swap", "{}"),
            "unlisted CN status": with_config(clients / "mallory.json5", "status"),
            "viewer status": with_config(clients / "viewer.json5", "status"),
            "viewer swap": with_config(clients / "viewer.json5", "swap", '{"robots": 2}'),
            "operator swap": with_config(clients / "operator.json5", "swap", '{"robots": 2}'),
        },
    )
    for label in (
        "stranger status",
        "no certificate status",
        "other CA operator swap",
        "unlisted CN status",
        "viewer swap",
    ):
        out.assert_no_reply(label)
    assert "cannot connect" in out.results["other CA operator swap"].stderr
    assert "cannot connect" not in out.results["unlisted CN status"].stderr  # connected, denied
    assert out.reply("viewer status") == {"ok": True, "error": None, "state": "idle"}
    assert out.reply("operator swap") == {"ok": True, "error": None, "run_id": "r1"}
    assert out.handled == ["status", "swap"]
