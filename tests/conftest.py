"""What every test shares. Each test gets its own operator credential path (``$OETDM_CREDENTIALS`` in a fresh
temporary folder): a daemon a test starts with ``oetdm run`` makes its users file there,
never in the user's own state folder, so that the clients of later tests (which talk to
daemons without a login) do not find it and first try to log in. Each test also leaves
structlog as it found it: a command run in-process configures it to write to the
``sys.stderr`` of that moment, pytest's capture of one test, closed once the test ends,
and a later test's daemon then failed on its first log line."""

from __future__ import annotations

import os
import sys

import pytest
import structlog

# The suite starts some hundred Python processes (daemons, clients, demos, probes), each
# importing the package from its sources. With PYTHONDONTWRITEBYTECODE set (container
# images often set it) none of them keeps the compiled modules, and every one compiled
# the whole package again: about 3 % of the suite's CPU. Python's default is restored
# for this process and every process it starts.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False


@pytest.fixture(autouse=True)
def _private_credentials(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("OETDM_CREDENTIALS", str(tmp_path_factory.mktemp("credentials") / "local-users.txt"))


@pytest.fixture(autouse=True)
def _structlog_restored():
    saved = structlog.get_config()
    yield
    structlog.configure(**saved)


@pytest.fixture(autouse=True, scope="session")
def _planner_compiled(tmp_path_factory):
    """The planning kernels compiled (or loaded from numba's cache) once, before the first
    test: a daemon compiles them before it says ready, and in a fresh checkout that takes
    tens of seconds, which must not land inside one test's waits. The workers of a
    ``pytest -n`` run take turns (a lock file in the run's shared temporary folder): the
    first compiles and writes the cache, the others load it. Before, each worker compiled
    the same kernels at once, some 20 s of CPU each on a fresh checkout. A worker that
    finds the lock taken compiles the simulator's kernels meanwhile (:func:`_sim_compiled`)
    instead of waiting idle."""
    import fcntl

    from oetdm.pipeline.planning import warm_up

    with open(tmp_path_factory.getbasetemp().parent / "oetdm-planner-warm-up.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released when the file closes
        except BlockingIOError:  # another worker compiles the planner
            _sim_compiled()
            fcntl.flock(lock, fcntl.LOCK_EX)
        warm_up()


def _sim_compiled() -> None:
    """The simulated rig's numba kernels compiled (or loaded from the cache): the physics
    step's and the camera's."""
    from oetdm.sim.render import Renderer
    from oetdm.sim.world import Layout, World, compile_physics

    compile_physics()
    world = World(Layout(robots=[(2000.0, 2000.0, 0.0)], spheres=[(2300.0, 2000.0)]), seed=0)
    Renderer(world, seed=0).render(world)


# How long the interpreter may take to exit once the session is over, s.
EXIT_GRACE_S = 90.0


def pytest_sessionfinish(session, exitstatus):
    session.config._oetdm_exit_status = int(exitstatus)


def pytest_unconfigure(config):
    """Bound the exit. Once pytest is done, the interpreter still joins the threads left
    behind (executor workers, a library's own threads); beside two busy processes one such
    join once never returned and the run hung after printing its summary. If exiting takes
    longer than :data:`EXIT_GRACE_S`, every thread's stack is printed and the process ends
    with the session's own status; a watchdog outside the interpreter (``faulthandler``)
    ends it with status 1 should even that thread not get to run."""
    import faulthandler
    import os
    import sys
    import threading

    status = getattr(config, "_oetdm_exit_status", 1)

    def watchdog() -> None:
        threading.Event().wait(EXIT_GRACE_S)
        print(
            f"\nconftest: the interpreter did not exit within {EXIT_GRACE_S:.0f} s of the session's end; "
            "threads still alive:",
            ", ".join(t.name for t in threading.enumerate()),
            file=sys.__stderr__,
            flush=True,
        )
        faulthandler.dump_traceback(file=sys.__stderr__, all_threads=True)
        os._exit(status)

    threading.Thread(target=watchdog, name="exit-watchdog", daemon=True).start()
    faulthandler.dump_traceback_later(2 * EXIT_GRACE_S, exit=True, file=sys.__stderr__)
