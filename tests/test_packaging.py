"""The distribution installs one package, ``oetdm``, and nothing else at the top of
site-packages (DESIGN §1), so it sits beside ``python-daemon`` (which installs ``daemon``)
and runs from a folder that holds its own ``pipeline/`` and ``daemon/`` packages.

The wheel test builds the real wheel and installs it into a new virtual environment; the
libraries oetdm depends on are lent to that environment from this one through a path
file (installing numpy, OR-Tools, Rerun, ... afresh would take minutes), and
``python-daemon`` comes from the package registry.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import tomllib
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("daemon", "devices", "pipeline", "sim")


def _declared_packages() -> set[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return set(config["tool"]["setuptools"]["packages"])


def test_every_subpackage_of_the_rooms_is_declared():
    found = {"oetdm"}
    for room in ROOMS:
        for init in (ROOT / room).rglob("__init__.py"):
            found.add("oetdm." + ".".join(init.parent.relative_to(ROOT).parts))
    assert found == _declared_packages()


def test_no_module_imports_a_room_by_its_bare_name():
    offenders = []
    for room in (*ROOMS, "tests"):
        for path in (ROOT / room).rglob("*.py"):
            for number, line in enumerate(path.read_text().splitlines(), 1):
                words = line.strip().replace(",", " ").split()
                if words[:1] == ["import"]:
                    names = [w for w in words[1:] if w != "as"]
                else:
                    names = words[1:2] if words[:1] == ["from"] else []
                if any(name.split(".")[0] in ROOMS for name in names):
                    offenders.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert offenders == []


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(out), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (path,) = out.glob("oetdm-*.whl")
    return path


def test_the_wheel_holds_only_the_oetdm_package(wheel):
    with zipfile.ZipFile(wheel) as archive:
        tops = {name.split("/")[0] for name in archive.namelist()}
        names = archive.namelist()
    assert tops == {"oetdm", wheel.name.split("-py3")[0] + ".dist-info"}
    assert "oetdm/devices/data/sim_camera.cfg" in names
    assert not any(name.endswith("pyproject.toml") or "/tests/" in name for name in names)


def test_wheel_runs_beside_python_daemon_and_local_packages(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    lent = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (site / "lent_from_the_test_environment.pth").write_text("\n".join(sorted(lent)) + "\n")
    pip = [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-warn-script-location"]
    subprocess.run([*pip, "python-daemon"], check=True, capture_output=True, timeout=300)
    subprocess.run([*pip, "--no-deps", str(wheel)], check=True, capture_output=True, timeout=300)

    ours = {p.name for p in site.iterdir()} - {"lent_from_the_test_environment.pth"}
    assert {"oetdm", "daemon"} <= ours
    assert not ours & {"pipeline", "devices", "sim"}

    # A working folder with packages of its own, named like two of the rooms.
    work = tmp_path / "work"
    for name in ("pipeline", "daemon"):
        (work / name).mkdir(parents=True)
        (work / name / "__init__.py").write_text("raise ImportError('the local folder, not oetdm')\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    help_ = subprocess.run(
        [str(env_dir / "bin" / "oetdm"), "--help"], cwd=work, env=env, capture_output=True, text=True, timeout=120
    )
    assert help_.returncode == 0, help_.stderr
    assert "demo" in help_.stdout and "run" in help_.stdout
    probe = (
        "import oetdm.daemon.cli, oetdm.devices.rig, oetdm.pipeline.detect, oetdm.sim.world;"
        "print(*[m.__file__ for m in (oetdm.daemon.cli, oetdm.devices.rig, oetdm.pipeline.detect, oetdm.sim.world)])"
    )
    # -c puts the working folder first on sys.path: its own `pipeline` and `daemon` must not shadow oetdm's.
    done = subprocess.run([str(python), "-c", probe], cwd=work, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert all(path.startswith(str(site / "oetdm")) for path in done.stdout.split())
    # python-daemon's `daemon` is intact beside it.
    theirs = subprocess.run(
        [str(python), "-c", "import daemon; print(daemon.DaemonContext.__module__, daemon.__file__)"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert theirs.returncode == 0, theirs.stderr
    assert theirs.stdout.split()[1].startswith(str(site / "daemon"))
