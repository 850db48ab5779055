"""The outside probe of issue 14, kept as tests: each attempt that once got through, over real
Zenoh sessions on loopback (a bus daemon in its own process, ``tests/probe_daemon.py``, so its
memory can be read; ``oetdm client`` and ``oetdm detect`` as the processes a user runs).

What held in the probe (authentication, the ACL, mTLS, the refusal to listen beyond loopback
unprotected) is in ``tests/test_access_control.py`` and ``tests/test_security.py``; the full
disk in ``tests/test_storage_faults.py``; the start-up checks in ``tests/test_startup_checks.py``.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from contextlib import contextmanager
from pathlib import Path

import anyio
import pytest
import zenoh
from oetdm.daemon.bus import MAX_MESSAGE_BYTES, Bus, BusConfig, client_config
from oetdm.daemon.credentials import CredentialsError, ensure_credentials, read_users
from oetdm.daemon.state import State
from service_fixtures import client_argv, free_port

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "oetdm/probe"


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@contextmanager
def probe_daemon(*extra: str):
    """The bus daemon on a free port; yields (process, port)."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "probe_daemon.py"), str(port), *extra],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        yield proc, port
    finally:
        proc.stdin.close()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def client(port: int, *args: str, env: dict | None = None, timeout: float = 4.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        client_argv(port, "probe", *args, timeout=timeout),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "OETDM_CREDENTIALS": "/nonexistent", **(env or {})},
    )


def _replies(session, key: str, **kw) -> list[dict]:
    out = []
    for r in session.get(key, **kw):
        sample = r.ok if r.ok is not None else r.err
        out.append(
            json.loads(sample.payload.to_bytes())
            if r.ok is not None
            else {"zenoh_error": sample.payload.to_bytes().decode(errors="replace")}
        )
    return out


# ------------------------------------------------------------------ bounded input
def test_a_64_mib_query_costs_the_daemon_no_memory_and_it_answers_on():
    """Zenoh's own limit was 1 GiB: a 256 MiB ``status`` query took the daemon from 861 to
    1,335 MiB (1,073 MiB kept) before the 64 KiB check. Now the session takes at most
    1 MiB a message, so a larger one is dropped in transport; the daemon keeps serving the
    same client."""
    with probe_daemon() as (proc, port):
        cfg = client_config(f"tcp/127.0.0.1:{port}", 5.0)
        cfg.insert_json5("transport/link/rx/max_message_size", str(2**30))  # a hostile client
        session = zenoh.open(cfg)
        try:
            assert _replies(session, f"{PREFIX}/cmd/status", timeout=5)[0]["ok"]
            before = rss_mib(proc.pid)
            big = b"x" * (64 << 20)
            replies = _replies(session, f"{PREFIX}/cmd/status", payload=big, timeout=2)
            del big
            after = rss_mib(proc.pid)
            assert all("ok" not in r for r in replies), replies  # never reached the daemon
            assert after - before < 16, (before, after)  # it held 64 MiB whole before
            assert _replies(session, f"{PREFIX}/cmd/status", timeout=5) == [
                {"ok": True, "error": None, "daemon": "probe"}
            ]
        finally:
            session.close()


def test_the_shipped_configs_bound_messages_to_about_1_mib():
    for path in sorted((ROOT / "deploy" / "zenoh").glob("*.json5")):
        cfg = zenoh.Config.from_file(str(path))
        assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) == MAX_MESSAGE_BYTES, path
    built = BusConfig().zenoh_config()
    assert json.loads(built.get_json("transport/link/rx/max_message_size")) == MAX_MESSAGE_BYTES


def test_deep_json_and_lone_surrogates_get_clear_errors_over_the_bus():
    with probe_daemon() as (proc, port):
        deep = client(port, "swap", "[" * 30000)
        assert deep.returncode == 1 and "too deeply nested" in json.loads(deep.stdout)["error"]
        sur = client(port, "abort", '{"reason": "\\ud800 stop"}')
        assert sur.returncode == 1, sur.stderr
        assert "lone surrogate" in json.loads(sur.stdout)["error"]


def test_a_100k_deep_scenario_is_refused_in_one_line(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    proc = subprocess.run(
        [sys.executable, "-m", "oetdm", "plan", str(deep)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "RecursionError" not in proc.stderr
    assert "nested 100000 levels deep" in proc.stderr


def _huge_png(path: Path, side: int) -> None:
    """A real ``side`` × ``side`` 8-bit PNG of zeros, written row by row (a few hundred KiB)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = bytes(side + 1)
    body = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", body)
        + chunk(b"IEND", b"")
    )


def test_detect_refuses_a_huge_frame_before_decoding_it(tmp_path):
    """A 20000² frame took 10 GiB in 25 s; now its header is read and the frame refused."""
    frame = tmp_path / "huge.png"
    _huge_png(frame, 20000)
    # The command runs under a fresh parent that reports its only child's peak memory (this
    # process's own RUSAGE_CHILDREN is the largest of every child any earlier test started).
    measure = (
        "import resource, subprocess, sys; "
        "proc = subprocess.run(sys.argv[1:], capture_output=True, text=True); "
        "sys.stderr.write(proc.stderr); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(proc.returncode)"
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            measure,
            sys.executable,
            "-m",
            "oetdm",
            "detect",
            str(frame),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    assert "20000 × 20000 px" in proc.stderr and "not read" in proc.stderr
    peak_mib = int(proc.stdout.split()[-1]) / 1024
    assert peak_mib < 1500, peak_mib  # a decoded frame alone is 381 MiB


# ------------------------------------------------------------------ the client
def _impersonator(port: int) -> zenoh.Session:
    return zenoh.open(client_config(f"tcp/127.0.0.1:{port}", 5.0))


def test_a_second_answer_to_a_command_is_flagged_not_shown_as_the_daemons():
    """A fake ``cmd/status`` queryable once made ``oetdm client status`` print only the fake
    answer (the daemon's was dropped by consolidation)."""
    with probe_daemon() as (proc, port):
        fake = _impersonator(port)
        try:
            q = fake.declare_queryable(
                f"{PREFIX}/cmd/status",
                lambda query: query.reply(query.key_expr, b'{"ok": true, "error": null, "daemon": "FAKE"}'),
            )
            out = client(port, "status")
            q.undeclare()
        finally:
            fake.close()
        assert out.returncode == 4, (out.stdout, out.stderr)
        assert out.stdout == ""  # nothing printed as the answer
        assert "2 answers" in out.stderr and "FAKE" in out.stderr and '"daemon": "probe"' in out.stderr
        alone = client(port, "status")
        assert alone.returncode == 0 and json.loads(alone.stdout)["daemon"] == "probe"


def test_watch_survives_samples_it_cannot_parse():
    """A non-JSON sample on ``state`` crashed ``oetdm client watch`` with a traceback."""
    with probe_daemon() as (proc, port):
        fake = _impersonator(port)
        try:
            watcher = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "oetdm",
                    "client",
                    "--connect",
                    f"tcp/127.0.0.1:{port}",
                    "--rig",
                    "probe",
                    "watch",
                    "--count",
                    "2",
                    "--duration",
                    "120",
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                cwd=ROOT,
                env={**os.environ, "OETDM_CREDENTIALS": "/nonexistent"},
            )
            first = watcher.stdout.readline()
            assert first.startswith("seq 0: idle"), first
            for payload in (
                b"\xff\xfe not json",
                b"[1, 2]",
                b'{"seq": "x", "last_fault": 5}',
                json.dumps({"seq": 7, "state": "idle"}).encode(),
            ):
                fake.put(f"{PREFIX}/state", payload)
            out, err = watcher.communicate(timeout=120)
        finally:
            fake.close()
    assert watcher.returncode == 0, err
    assert "Traceback" not in err and err.count("skipped a sample") == 2, err
    assert out.strip().splitlines() == ["seq 7: idle"], out


# ------------------------------------------------------------------ loopback is not trust
def test_the_local_credential_is_made_private_and_an_empty_one_refused(tmp_path):
    path = tmp_path / "state" / "local-users.txt"
    cred = ensure_credentials(path)
    assert cred.user == "operator" and len(cred.password) >= 24
    assert path.stat().st_mode & 0o777 == 0o640 and path.parent.stat().st_mode & 0o777 == 0o750
    assert ensure_credentials(path) == cred  # kept, not made again
    assert read_users(path) == [cred]
    empty = tmp_path / "empty.txt"
    empty.write_text("# nobody\n")
    os.chmod(empty, 0o640)
    with pytest.raises(CredentialsError, match="no user:password line"):
        ensure_credentials(empty)
    os.chmod(path, 0o644)
    with pytest.raises(CredentialsError, match="readable by every user"):
        ensure_credentials(path)


def test_on_loopback_a_command_needs_the_operator_credential(tmp_path):
    """The default loopback session had no authentication: any local process could command
    the rig, or answer in its place. With the local users dictionary (what ``oetdm run``
    uses out of the box) a session without the password gets nothing, not even a session:
    it can neither command nor pose as the daemon."""
    users = tmp_path / "local-users.txt"
    cred = ensure_credentials(users)
    with probe_daemon("", str(users)) as (proc, port):
        stranger = client(port, "swap", "{}")
        assert stranger.returncode == 3 and "no reply" in stranger.stderr
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(f"tcp/127.0.0.1:{port}", 2.0))  # cannot even pose as the rig
        wrong = tmp_path / "wrong.txt"
        wrong.write_text(f"{cred.user}:not-the-password\n")
        assert client(port, "status", "--credentials", str(wrong)).returncode == 3
        operator = client(port, "swap", "{}", env={"OETDM_CREDENTIALS": str(users)})
        assert operator.returncode == 0, operator.stderr
        assert json.loads(operator.stdout)["started"] == "swap"


def test_the_client_names_the_endpoint_of_its_zenoh_config(tmp_path):
    port = free_port()
    cfg = tmp_path / "ben.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"], "timeout_ms": 500, "exit_on_failure": True},
            }
        )
    )
    out = subprocess.run(
        [sys.executable, "-m", "oetdm", "client", "--zenoh-config", str(cfg), "status"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert out.returncode == 3 and f"cannot connect to tcp/127.0.0.1:{port}" in out.stderr, out.stderr
    assert BusConfig(zenoh_config_file=cfg).endpoints() == []  # a client config listens on nothing
    rig = tmp_path / "rig.json5"
    rig.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    assert BusConfig(zenoh_config_file=rig).endpoints() == [f"tcp/127.0.0.1:{port}"]


# ------------------------------------------------------------------ the service's refusals
def test_resume_while_holding_with_no_run_is_a_refusal_not_an_internal_error():
    from oetdm.daemon.service import RigService
    from oetdm.devices.config import parse_rig_config

    service = RigService(parse_rig_config({"rig": {"sim": True}}))
    machine = service.machine
    machine.fault("camera: gone", "camera")
    bus = Bus(BusConfig(), state=machine)
    bus.on("resume", service.cmd_resume)
    reply = anyio.run(bus.dispatch, "resume", b"")
    assert machine.state is State.HOLDING
    assert reply == {"ok": False, "error": "holding: no run is moving robots"}, reply


def test_a_login_found_by_default_is_dropped_for_a_daemon_that_asks_for_none(tmp_path):
    """``oetdm demo`` and in-process test daemons ask for no password; Zenoh refuses a
    session that offers one, so the client tries once without the login it found by itself
    (never without one it was given with ``--credentials``)."""
    users = tmp_path / "local-users.txt"
    ensure_credentials(users)
    with probe_daemon() as (proc, port):
        found = client(port, "status", env={"OETDM_CREDENTIALS": str(users)})
        assert found.returncode == 0 and json.loads(found.stdout)["daemon"] == "probe", found.stderr
        given = client(port, "status", "--credentials", str(users))
        assert given.returncode == 3, given.stdout
