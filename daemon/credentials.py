"""The local operator credential: commands need a password even on loopback.

Any process on the PC can reach ``tcp/127.0.0.1:7447``, so loopback is not trust. Out of the
box ``oetdm run`` (without ``--zenoh-config``) asks every session that connects for a user
and password from a Zenoh users dictionary, ``local-users.txt``:

- made at the first start when it is missing (one ``operator:<random>`` line, mode 0640, in
  a folder of mode 0750), or beforehand by ``deploy/make_credentials.py local``;
- readable by the service user and the group of the file (the operators' group under the
  shipped unit), nobody else;
- where: ``$OETDM_CREDENTIALS``, else the state directory (``/var/lib/oetdm`` under
  systemd, ``~/.local/state/oetdm`` otherwise).

``oetdm client`` reads the same file (``--credentials``, ``$OETDM_CREDENTIALS``, the
service's ``/var/lib/oetdm/local-users.txt``, or the user's own state directory) and logs
in as its first user.
A session without the password gets no session at all. A login the client found by itself
and the daemon refuses (``oetdm demo`` asks for none) is dropped once; one given with
``--credentials`` never is.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from oetdm.daemon.run_index import state_directory

ENV = "OETDM_CREDENTIALS"
FILE_NAME = "local-users.txt"
SERVICE_FILE = Path("/var/lib/oetdm") / FILE_NAME
LOCAL_USER = "operator"


class CredentialsError(ValueError):
    """A credentials file that cannot be used (the message names the file)."""


@dataclass(frozen=True)
class Credential:
    user: str
    password: str


def service_credentials_path() -> Path:
    """Where ``oetdm run`` keeps (or makes) its users dictionary."""
    env = os.environ.get(ENV)
    return Path(env) if env else state_directory() / FILE_NAME


def client_credentials_path() -> Path:
    """Where ``oetdm client`` looks: ``$OETDM_CREDENTIALS``, the service's file if it is
    there, else the user's own state directory (a daemon started by the same user)."""
    env = os.environ.get(ENV)
    if env:
        return Path(env)
    if SERVICE_FILE.exists():
        return SERVICE_FILE
    return state_directory() / FILE_NAME


def read_users(path: Path) -> list[Credential]:
    """``user:password`` lines (blank lines and ``#`` comments skipped)."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise CredentialsError(f"{path}: cannot be read: {exc.strerror or exc}") from None
    users = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        user, sep, password = line.strip().partition(":")
        if not sep or not user or not password:
            raise CredentialsError(f"{path}:{n}: expected user:password")
        users.append(Credential(user, password))
    return users


def ensure_credentials(path: Path) -> Credential:
    """The first user of the dictionary at ``path``; made (0640, folder 0750) when missing.
    An existing file without any user is refused: Zenoh would then let anyone in."""
    if not path.exists():
        path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
        line = f"{LOCAL_USER}:{secrets.token_urlsafe(24)}\n"
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o640)
        except FileExistsError:  # another process made it meanwhile
            pass
        else:
            with os.fdopen(fd, "w") as f:
                f.write(line)
            os.chmod(path, 0o640)  # whatever the umask
    users = read_users(path)
    if not users:
        raise CredentialsError(
            f"{path}: no user:password line (an empty dictionary would let "
            f"anyone in); delete it to have one made, or run "
            f"deploy/make_credentials.py local"
        )
    mode = path.stat().st_mode & 0o777
    if mode & 0o007:
        raise CredentialsError(f"{path}: readable by every user (mode {mode:o}); chmod 0640")
    return users[0]


def client_credential(path: Path | None) -> Credential | None:
    """The login ``oetdm client`` uses: the first user of ``path`` (or of the default
    file), None when there is no such file (a daemon without credentials, e.g. the demo)."""
    p = path if path is not None else client_credentials_path()
    if path is None and not p.exists():
        return None
    users = read_users(p)
    if not users:
        raise CredentialsError(f"{p}: no user:password line")
    return users[0]
