"""What one oversized command costs the daemon's memory (not collected by pytest).

    .venv/bin/python tests/bench/bench_large_query.py [--mib 256] [--repeat 3]

A bus daemon (``tests/probe_daemon.py``: the real Bus, ``status`` handler) in its own
process; a hostile client that allows itself 1 GiB messages sends one ``status`` query with
a payload of ``--mib`` MiB. The daemon's resident memory (``/proc/PID/status``) is read
before, at its peak (``VmHWM``) and after, with Zenoh's default message bound (1 GiB, as
before) and with the shipped one (1 MiB). Medians over ``--repeat`` fresh daemons.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import zenoh  # noqa: E402
from machine import describe  # noqa: E402
from oetdm.daemon.bus import MAX_MESSAGE_BYTES, ZENOH_DEFAULT_MAX_MESSAGE, client_config  # noqa: E402
from service_fixtures import free_port  # noqa: E402


def memory(pid: int) -> dict[str, float]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


def one(max_message: int, mib: int) -> dict[str, float]:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "probe_daemon.py"), str(port), str(max_message)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        cfg = client_config(f"tcp/127.0.0.1:{port}", 5.0)
        cfg.insert_json5("transport/link/rx/max_message_size", str(2**30))
        session = zenoh.open(cfg)
        list(session.get("oetdm/probe/cmd/status", timeout=5))
        before = memory(proc.pid)
        replies = list(session.get("oetdm/probe/cmd/status", payload=b"x" * (mib << 20), timeout=10))
        after = memory(proc.pid)
        answered = any(r.ok is not None for r in replies)
        session.close()
        return {"before": before["VmRSS"], "peak": after["VmHWM"], "after": after["VmRSS"], "answered": float(answered)}
    finally:
        proc.stdin.close()
        proc.wait(15)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mib", type=int, default=256)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    print(describe())
    print(f"\none status query of {args.mib} MiB; daemon RSS in MiB, median of {args.repeat}\n")
    print("| max message size | before | peak | after | kept | daemon saw it |")
    print("|---|---|---|---|---|---|")
    for label, bound in (
        ("Zenoh default, 1 GiB (before)", ZENOH_DEFAULT_MAX_MESSAGE),
        ("shipped, 1 MiB", MAX_MESSAGE_BYTES),
    ):
        runs = [one(bound, args.mib) for _ in range(args.repeat)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        print(
            f"| {label} | {med['before']:.0f} | {med['peak']:.0f} | {med['after']:.0f} | "
            f"{med['after'] - med['before']:+.0f} | {'yes (64 KiB error)' if med['answered'] else 'no (dropped)'} |"
        )


if __name__ == "__main__":
    main()
