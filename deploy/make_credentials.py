#!/usr/bin/env python3
"""Credentials for the rig's Zenoh session: a users dictionary or a small certificate authority.

    make_credentials.py users --out DIR --viewer NAME... --operator NAME... [--endpoint EP]
        DIR/users.txt (``user:password`` lines, mode 0600; existing users keep their password)
        and DIR/clients/NAME.json5, a ready client session for each new user.
    make_credentials.py local [--out FILE] [--group GROUP]
        the loopback session's users dictionary (default /var/lib/oetdm/local-users.txt): one
        ``operator:<random>`` line, mode 0640, group GROUP (the operators' group), so that
        ``oetdm client`` on the PC logs in; ``oetdm run`` makes it itself at its first start.
    make_credentials.py certs --out DIR --server-name HOST [--server-ip IP...] --client NAME...
        DIR/ca.pem + ca-key.pem, server.pem + server-key.pem (SAN: HOST, IPs, localhost),
        NAME.pem + NAME-key.pem (CN = NAME, client auth) and DIR/clients/NAME.json5 (mTLS).

The names must also appear in the rig's ACL (``usernames`` / ``cert_common_names`` of the
viewer or operator subject in deploy/zenoh/rig-*.json5). Certificates use ECDSA P-256 through
the ``openssl`` command (no Python dependency). Standard library only.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import secrets
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

TEMPLATES = Path(__file__).resolve().parent / "zenoh"
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
TEMPLATE_ENDPOINT = "tcp/rig-pc.example:7447"
TEMPLATE_TLS_ENDPOINT = "tls/rig-pc.example:7447"
TEMPLATE_TLS_DIR = "/etc/oetdm/zenoh/tls"


class CredentialError(ValueError):
    """Bad input to the tool; printed without a traceback."""


@dataclass(frozen=True)
class User:
    name: str
    role: str  # "viewer" | "operator"
    password: str


# ------------------------------------------------------------------ users dictionary
def check_name(name: str) -> str:
    """User and certificate names: letters, digits, ``._-``, at most 64 characters."""
    if not NAME_RE.match(name):
        raise CredentialError(
            f"name {name!r}: expected letters, digits, '.', '_' or '-' (at most 64, starting with a letter or digit)"
        )
    return name


def read_dictionary(path: Path) -> dict[str, str]:
    """``user:password`` lines -> {user: password}; blank lines and ``#`` comments skipped."""
    users: dict[str, str] = {}
    if not path.exists():
        return users
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        name, sep, password = line.partition(":")
        if not sep or not name or not password:
            raise CredentialError(f"{path}:{n}: expected user:password")
        users[name] = password
    return users


def add_users(path: Path, wanted: list[tuple[str, str]]) -> list[User]:
    """Add (name, role) users with new random passwords to the dictionary at ``path``;
    users already in it are kept unchanged and not returned. Writes atomically, mode 0600."""
    existing = read_dictionary(path)
    added = [User(check_name(name), role, secrets.token_urlsafe(24)) for name, role in wanted if name not in existing]
    lines = [f"{name}:{pw}" for name, pw in existing.items()]
    lines += [f"{u.name}:{u.password}" for u in added]
    write_private(path, "\n".join(lines) + "\n")
    return added


def client_config_usrpwd(user: User, endpoint: str) -> str:
    """The client template of the user's role with endpoint, user and password filled in."""
    text = (TEMPLATES / f"client-{user.role}.json5").read_text()
    text = text.replace(f'"{TEMPLATE_ENDPOINT}"', json.dumps(endpoint))
    text = text.replace(f'user: "{user.role}"', f"user: {json.dumps(user.name)}")
    return text.replace('password: "CHANGE-ME"', f"password: {json.dumps(user.password)}")


# ------------------------------------------------------------------ certificates
def openssl(*args: str) -> None:
    """Run ``openssl``; its stderr becomes the error message."""
    try:
        proc = subprocess.run(["openssl", *args], capture_output=True, text=True)
    except FileNotFoundError:
        raise CredentialError("the openssl command is not installed (apt install openssl)") from None
    if proc.returncode != 0:
        raise CredentialError(f"openssl {args[0]} failed: {proc.stderr.strip()}")


def make_key(path: Path) -> None:
    openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path))
    os.chmod(path, 0o600)


def make_ca(out: Path, days: int, name: str = "oetdm rig CA") -> tuple[Path, Path]:
    """A self-signed CA (``ca.pem``, ``ca-key.pem``); an existing one is reused."""
    cert, key = out / "ca.pem", out / "ca-key.pem"
    if cert.exists() and key.exists():
        return cert, key
    make_key(key)
    openssl(
        "req",
        "-x509",
        "-new",
        "-key",
        str(key),
        "-out",
        str(cert),
        "-days",
        str(days),
        "-subj",
        f"/CN={name}",
        "-addext",
        "basicConstraints=critical,CA:TRUE",
        "-addext",
        "keyUsage=critical,keyCertSign,cRLSign",
    )
    return cert, key


def sign(out: Path, stem: str, common_name: str, ca: tuple[Path, Path], days: int, extensions: list[str]) -> Path:
    """Key ``{stem}-key.pem`` and certificate ``{stem}.pem`` signed by ``ca``."""
    key, cert = out / f"{stem}-key.pem", out / f"{stem}.pem"
    make_key(key)
    with tempfile.TemporaryDirectory() as tmp:
        csr, ext = Path(tmp) / "req.csr", Path(tmp) / "ext.cnf"
        ext.write_text("\n".join(extensions) + "\n")
        openssl("req", "-new", "-key", str(key), "-out", str(csr), "-subj", f"/CN={common_name}")
        openssl(
            "x509",
            "-req",
            "-in",
            str(csr),
            "-CA",
            str(ca[0]),
            "-CAkey",
            str(ca[1]),
            "-set_serial",
            str(secrets.randbits(63)),
            "-out",
            str(cert),
            "-days",
            str(days),
            "-extfile",
            str(ext),
        )
    return cert


def make_server_cert(out: Path, ca: tuple[Path, Path], host: str, ips: list[str], days: int) -> Path:
    """``server.pem``: SAN = the host name, ``localhost``, the IPs and 127.0.0.1."""
    check_name(host)
    for ip in ips:
        try:
            ipaddress.ip_address(ip)
        except ValueError:
            raise CredentialError(f"--server-ip {ip!r} is not an IP address") from None
    sans = [f"DNS:{h}" for h in dict.fromkeys([host, "localhost"])]
    sans += [f"IP:{ip}" for ip in dict.fromkeys([*ips, "127.0.0.1"])]
    return sign(
        out,
        "server",
        host,
        ca,
        days,
        [
            "basicConstraints=critical,CA:FALSE",
            "keyUsage=critical,digitalSignature",
            "extendedKeyUsage=serverAuth",
            f"subjectAltName={','.join(sans)}",
        ],
    )


def make_client_cert(out: Path, ca: tuple[Path, Path], name: str, days: int) -> Path:
    """``{name}.pem`` with CN = name (the ACL subject) for client authentication."""
    return sign(
        out,
        name,
        check_name(name),
        ca,
        days,
        [
            "basicConstraints=critical,CA:FALSE",
            "keyUsage=critical,digitalSignature",
            "extendedKeyUsage=clientAuth",
            f"subjectAltName=DNS:{name}",
        ],
    )


def client_config_mtls(out: Path, name: str, endpoint: str) -> str:
    """The mTLS client template with the endpoint and this client's files filled in."""
    text = (TEMPLATES / "client-mtls.json5").read_text()
    text = text.replace(f'"{TEMPLATE_TLS_ENDPOINT}"', json.dumps(endpoint))
    text = text.replace(f"{TEMPLATE_TLS_DIR}/client", str(out.resolve() / name))
    return text.replace(f"{TEMPLATE_TLS_DIR}/", f"{out.resolve()}/")


# ------------------------------------------------------------------ files, command line
def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically with mode 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def cmd_users(args: argparse.Namespace) -> int:
    wanted = [(n, "viewer") for n in args.viewer] + [(n, "operator") for n in args.operator]
    if not wanted:
        raise CredentialError("name at least one --viewer or --operator")
    out = Path(args.out)
    added = add_users(out / "users.txt", wanted)
    for user in added:
        write_private(out / "clients" / f"{user.name}.json5", client_config_usrpwd(user, args.endpoint))
        print(f"added {user.role} {user.name}: {out / 'clients' / (user.name + '.json5')}")
    for name in sorted({n for n, _ in wanted} - {u.name for u in added}):
        print(f"kept {name} (already in {out / 'users.txt'})")
    print("every name must be listed under its role's `usernames` in the rig's ACL")
    return 0


def cmd_local(args: argparse.Namespace) -> int:
    path = Path(args.out)
    if read_dictionary(path):
        print(f"kept {path} (it already has a user)")
    else:
        write_private(path, f"operator:{secrets.token_urlsafe(24)}\n")
        print(f"made {path}")
    if args.group:
        import grp

        try:
            gid = grp.getgrnam(args.group).gr_gid
        except KeyError:
            raise CredentialError(f"--group {args.group}: no such group") from None
        os.chown(path, -1, gid)
    os.chmod(path, 0o640)  # the service user (owner) and the operators' group read it
    return 0


def cmd_certs(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ca = make_ca(out, args.days)
    make_server_cert(out, ca, args.server_name, args.server_ip, args.days)
    for name in args.client:
        make_client_cert(out, ca, name, args.days)
        write_private(out / "clients" / f"{name}.json5", client_config_mtls(out, name, args.endpoint))
        print(f"client {name}: {out / (name + '.pem')}, {out / 'clients' / (name + '.json5')}")
    print(
        f"CA {ca[0]} (keep ca-key.pem offline), server {out / 'server.pem'}; every client "
        f"name must be listed under its role's `cert_common_names` in the rig's ACL"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="make_credentials.py", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    u = sub.add_parser("users", help="user/password dictionary and client configs")
    u.add_argument("--out", required=True, help="folder for users.txt and clients/")
    u.add_argument("--viewer", action="append", default=[], metavar="NAME")
    u.add_argument("--operator", action="append", default=[], metavar="NAME")
    u.add_argument("--endpoint", default=TEMPLATE_ENDPOINT, help="the rig's endpoint for clients")
    u.set_defaults(func=cmd_users)
    loc = sub.add_parser("local", help="the loopback session's operator credential")
    loc.add_argument("--out", default="/var/lib/oetdm/local-users.txt", help="the users dictionary")
    loc.add_argument("--group", default=None, help="group that may read it (the operators')")
    loc.set_defaults(func=cmd_local)
    c = sub.add_parser("certs", help="CA, server and client certificates for mTLS")
    c.add_argument("--out", required=True, help="folder for the PEM files and clients/")
    c.add_argument("--server-name", required=True, help="the rig PC's host name (certificate SAN)")
    c.add_argument("--server-ip", action="append", default=[], metavar="IP")
    c.add_argument(
        "--client",
        action="append",
        default=[],
        metavar="NAME",
        help="a client certificate with this common name (repeat)",
    )
    c.add_argument("--days", type=int, default=825, help="validity in days")
    c.add_argument("--endpoint", default=TEMPLATE_TLS_ENDPOINT, help="the rig's endpoint for clients")
    c.set_defaults(func=cmd_certs)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CredentialError as exc:
        print(f"make_credentials.py: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
