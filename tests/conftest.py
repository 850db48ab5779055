"""What every test shares. Each test gets its own operator credential path (``$OETDM_CREDENTIALS`` in a fresh
temporary folder): a daemon a test starts with ``oetdm run`` makes its users file there,
never in the user's own state folder, so that the clients of later tests (which talk to
daemons without a login) do not find it and first try to log in. Each test also leaves
structlog as it found it: a command run in-process configures it to write to the
``sys.stderr`` of that moment, pytest's capture of one test, closed once the test ends,
and a later test's daemon then failed on its first log line."""

from __future__ import annotations

import pytest
import structlog


@pytest.fixture(autouse=True)
def _private_credentials(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("OETDM_CREDENTIALS", str(tmp_path_factory.mktemp("credentials") / "local-users.txt"))


@pytest.fixture(autouse=True)
def _structlog_restored():
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


@pytest.fixture(autouse=True, scope="session")
def _planner_compiled():
    """The planning kernels compiled (or loaded from numba's cache) once, before the first
    test: a daemon compiles them before it says ready, and in a fresh checkout that takes
    tens of seconds, which must not land inside one test's waits."""
    from oetdm.pipeline.planning import warm_up

    warm_up()
