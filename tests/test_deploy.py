"""Deployment files: the systemd unit (systemd-analyze verify and the keys we rely on), the udev
rule (udevadm parses it), the install script (bash -n) and the credentials tool."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNIT = DEPLOY / "oetdm.service"
RULES = DEPLOY / "99-oetdm-stage.rules"
EXEC = "/opt/oetdm/.venv/bin/oetdm"


def unit_entries(path: Path) -> dict[tuple[str, str], list[str]]:
    """(section, key) -> values in order (systemd keys may repeat)."""
    entries: dict[tuple[str, str], list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not key=value: {raw!r}"
        entries.setdefault((section, key.strip()), []).append(value.strip())
    return entries


# ------------------------------------------------------------------ systemd unit
def test_unit_has_the_keys_the_service_relies_on() -> None:
    u = unit_entries(UNIT)
    one = {k: v[-1] for k, v in u.items()}
    s = lambda key: one[("Service", key)]  # noqa: E731
    assert (s("Type"), s("NotifyAccess"), s("Restart")) == ("notify", "main", "on-failure")
    assert re.fullmatch(r"\d+s?", s("WatchdogSec")) and int(s("WatchdogSec").rstrip("s")) >= 4
    assert s("ExecStart").startswith(f"{EXEC} run --config /etc/oetdm/rig.toml")
    assert (s("User"), s("Group")) == ("oetdm", "oetdm")
    assert set(s("SupplementaryGroups").split()) >= {"dialout", "video", "render"}
    for key, value in {
        "ProtectSystem": "strict",
        "ReadWritePaths": "/var/lib/oetdm",
        "StateDirectory": "oetdm",
        "PrivateTmp": "yes",
        "NoNewPrivileges": "yes",
        "ProtectHome": "yes",
        "DevicePolicy": "closed",
    }.items():
        assert s(key) == value, key
    allowed = u[("Service", "DeviceAllow")]
    assert {"char-ttyUSB rw", "char-ttyACM rw", "char-usb_device rw", "char-drm rw"} <= set(allowed)
    assert "DISPLAY=:0" in u[("Service", "Environment")]
    assert ("Service", "PrivateDevices") not in u  # would hide the serial port
    assert ("Service", "MemoryDenyWriteExecute") not in u  # numba / Mesa JIT
    assert one[("Install", "WantedBy")] == "graphical.target"


def _stub_unit(tmp_path: Path) -> Path:
    """The unit with its ExecStart binary replaced by an executable stub (same arguments)."""
    stub = tmp_path / "oetdm"
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    unit = tmp_path / "oetdm.service"
    unit.write_text(UNIT.read_text().replace(EXEC, str(stub)))
    return unit


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_passes(tmp_path: Path) -> None:
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(_stub_unit(tmp_path))], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and proc.stdout + proc.stderr == "", proc.stdout + proc.stderr
    # The shipped file itself: the only complaint allowed is the release not installed here.
    proc = subprocess.run(["systemd-analyze", "verify", str(UNIT)], capture_output=True, text=True, timeout=60)
    complaints = [ln for ln in (proc.stdout + proc.stderr).splitlines() if ln.strip()]
    if Path(EXEC).exists():
        assert proc.returncode == 0 and not complaints
    else:
        assert complaints == [f"oetdm.service: Command {EXEC} is not executable: No such file or directory"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_security_exposure_is_low(tmp_path: Path) -> None:
    proc = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", "--no-pager", str(_stub_unit(tmp_path))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for oetdm\.service: (\d+\.\d)", proc.stdout)
    assert m, proc.stdout[-500:] + proc.stderr
    assert float(m.group(1)) <= 2.5


# ------------------------------------------------------------------ udev rule
RULE_TOKEN = re.compile(r'\s*([A-Z_]+(?:\{[^}]*\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(,|$)')
RULE_KEYS = {
    "SUBSYSTEM",
    "SUBSYSTEMS",
    "KERNEL",
    "ACTION",
    "ENV",
    "ATTRS",
    "ATTR",
    "SYMLINK",
    "GROUP",
    "MODE",
    "OWNER",
    "TAG",
    "DRIVERS",
}


def rule_lines(text: str) -> list[list[tuple[str, str, str]]]:
    """Each rule as (key, operator, value) triples; raises on anything else."""
    rules = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, triples = 0, []
        while pos < len(line):
            m = RULE_TOKEN.match(line, pos)
            assert m, f"line {n}: cannot parse at {line[pos:]!r}"
            assert m.group(1).split("{")[0] in RULE_KEYS, f"line {n}: unknown key {m.group(1)}"
            triples.append(m.groups()[:3])
            pos = m.end()
        rules.append(triples)
    return rules


def test_udev_rule_gives_the_stage_a_stable_name() -> None:
    rules = rule_lines(RULES.read_text())
    stage = [r for r in rules if ("SYMLINK", "+=", "oetdm-stage") in r]
    assert len(stage) == 1 and ("SUBSYSTEM", "==", "tty") in stage[0]
    assert ("GROUP", "=", "dialout") in stage[0] and ("MODE", "=", "0660") in stage[0]
    with pytest.raises(AssertionError):
        rule_lines('SUBSYSTEM="tty" GROUP=="x\n')


@pytest.mark.skipif(
    shutil.which("udevadm") is None or os.geteuid() != 0,
    reason="needs udevadm and root (rules are read from /run/udev/rules.d)",
)
def test_udevadm_parses_the_rule() -> None:
    """udev 252 has no `udevadm verify`: load the rule as a runtime rule for one `udevadm test`
    and collect what it says about the file (removed again at once)."""
    target = Path("/run/udev/rules.d") / f"99-oetdm-check-{os.getpid()}.rules"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(RULES, target)
    try:
        out = subprocess.run(
            ["udevadm", "test", "--action=add", "/sys/class/tty/console"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd="/",
        )
    finally:
        target.unlink()
    said = [ln for ln in (out.stdout + out.stderr).splitlines() if target.name in ln]
    assert any("Reading rules file" in ln for ln in said), said
    problems = [
        ln
        for ln in said
        if "Reading rules file" not in ln and not ("Unknown group 'oetdm'" in ln and _no_group("oetdm"))
    ]
    assert problems == []


def _no_group(name: str) -> bool:
    import grp

    try:
        grp.getgrnam(name)
    except KeyError:
        return True
    return False


# ------------------------------------------------------------------ install script
def test_install_script_is_valid_bash() -> None:
    script = DEPLOY / "install.sh"
    assert subprocess.run(["bash", "-n", str(script)], timeout=30).returncode == 0
    help_out = subprocess.run(["bash", str(script), "--help"], capture_output=True, text=True, timeout=30)
    assert help_out.returncode == 0 and "--rollback" in help_out.stdout
    bad = subprocess.run(["bash", str(script), "--bogus"], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 1 and "unknown argument" in bad.stderr


# ------------------------------------------------------------------ credentials tool
def make_credentials(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(DEPLOY / "make_credentials.py"), *args], capture_output=True, text=True, timeout=60
    )


def test_users_dictionary_and_client_configs(tmp_path: Path) -> None:
    out = tmp_path / "zenoh"
    first = make_credentials(
        "users", "--out", str(out), "--viewer", "ana", "--operator", "ben", "--endpoint", "tcp/192.168.1.20:7447"
    )
    assert first.returncode == 0, first.stderr
    users = dict(line.split(":", 1) for line in (out / "users.txt").read_text().splitlines())
    assert set(users) == {"ana", "ben"} and all(len(p) >= 24 for p in users.values())
    assert (out / "users.txt").stat().st_mode & 0o777 == 0o600
    cfg = zenoh.Config.from_file(str(out / "clients" / "ben.json5"))
    assert json.loads(cfg.get_json("transport/auth/usrpwd")) == {
        "user": "ben",
        "password": users["ben"],
        "dictionary_file": None,
    }
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/192.168.1.20:7447"]
    again = make_credentials("users", "--out", str(out), "--viewer", "ana", "--viewer", "cy")
    assert again.returncode == 0 and "kept ana" in again.stdout
    users2 = dict(line.split(":", 1) for line in (out / "users.txt").read_text().splitlines())
    assert users2["ana"] == users["ana"] and set(users2) == {"ana", "ben", "cy"}
    bad = make_credentials("users", "--out", str(out), "--viewer", "a b")
    assert bad.returncode == 2 and "name 'a b'" in bad.stderr


def test_the_local_operator_credential(tmp_path: Path) -> None:
    """``make_credentials.py local``: the dictionary ``oetdm run`` asks for on loopback, 0640
    for the service user and the operators' group; kept when it exists."""
    from oetdm.daemon.credentials import ensure_credentials

    path = tmp_path / "local-users.txt"
    made = make_credentials("local", "--out", str(path), "--group", "root")
    assert made.returncode == 0 and "made" in made.stdout, made.stderr
    assert path.stat().st_mode & 0o777 == 0o640
    cred = ensure_credentials(path)  # what the daemon reads
    assert cred.user == "operator" and len(cred.password) >= 24
    assert make_credentials("local", "--out", str(path)).stdout.startswith("kept")
    assert ensure_credentials(path) == cred
    bad = make_credentials("local", "--out", str(path), "--group", "no-such-group-x")
    assert bad.returncode == 2 and "no such group" in bad.stderr


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_certificates_chain_to_the_ca(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    done = make_credentials(
        "certs", "--out", str(out), "--server-name", "rig-pc", "--server-ip", "192.168.1.20", "--client", "ana"
    )
    assert done.returncode == 0, done.stderr
    for name in ("server", "ana"):
        check = subprocess.run(
            ["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / f"{name}.pem")],
            capture_output=True,
            text=True,
        )
        assert check.returncode == 0, check.stdout + check.stderr
    text = subprocess.run(
        ["openssl", "x509", "-in", str(out / "ana.pem"), "-noout", "-subject", "-ext", "extendedKeyUsage"],
        capture_output=True,
        text=True,
    ).stdout
    assert "CN = ana" in text and "Client Authentication" in text
    san = subprocess.run(
        ["openssl", "x509", "-in", str(out / "server.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
    ).stdout
    assert "DNS:rig-pc" in san and "IP Address:192.168.1.20" in san
    assert (out / "ana-key.pem").stat().st_mode & 0o777 == 0o600
    cfg = zenoh.Config.from_file(str(out / "clients" / "ana.json5"))
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["connect_certificate"] == str(out / "ana.pem") and tls["enable_mtls"] is True
    bad = make_credentials("certs", "--out", str(out), "--server-name", "x/CN=evil")
    assert bad.returncode == 2


# ------------------------------------------------------------------ real-time drop-in
def test_the_realtime_drop_in_lifts_only_what_the_tick_thread_needs_and_is_installed() -> None:
    """The ticks run on their own SCHED_FIFO thread by default; the unit forbids real-time
    scheduling and the shipped drop-in allows exactly priority 10."""
    from oetdm.daemon.run import RunSettings

    assert RunSettings().tick_thread and RunSettings().tick_priority == 10
    assert unit_entries(UNIT)[("Service", "RestrictRealtime")] == ["yes"]
    drop_in = DEPLOY / "oetdm.service.d" / "10-realtime.conf"
    entries = unit_entries(drop_in)
    assert entries == {("Service", "RestrictRealtime"): ["no"], ("Service", "LimitRTPRIO"): ["10"]}
    install = (DEPLOY / "install.sh").read_text()
    assert "deploy/oetdm.service.d/10-realtime.conf" in install
    assert "/etc/systemd/system/oetdm.service.d/10-realtime.conf" in install
