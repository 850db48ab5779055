"""``oetdm run`` checks everything before it touches hardware (issue 14): each bad config or
option is refused with its field named and exit code 2, no device opened, nothing created
on disk. Before, the four devices were opened first, then a 36-72-line traceback, exit 1
(and under systemd's restart policy the hardware was reopened again and again)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import oetdm.devices.rig as rig_module
import pytest
from oetdm.daemon.cli import main
from oetdm.devices.config import parse_rig_config, reference_problems

ROOT = Path(__file__).resolve().parents[1]
SIM = (ROOT / "deploy" / "rig.sim.toml").read_text()


def _real_config(tmp_path: Path, **stage) -> str:
    cfg = tmp_path / "cam.cfg"
    cfg.write_text("# Micro-Manager config\n")
    url = stage.get("url", "/dev/null")
    travel = stage.get("travel", "[-100.0, -100.0, 100.0, 100.0]")
    return (
        f'[rig]\nname = "rig0"\n[camera]\nconfig_file = "{cfg}"\n'
        f'[projector]\n[stage]\nurl = "{url}"\ntravel_um = {travel}\n'
    )


CASES = {
    "rig option with a slash": (SIM, ["--sim", "--rig", "a/b"], "--rig"),
    "rig name with a slash": (SIM.replace('name = "sim0"', 'name = "a/b"'), ["--sim"], "rig.name"),
    "negative seed": (SIM.replace("seed = 0", "seed = -1"), ["--sim"], "rig.seed = -1"),
    "gl vulkan": (SIM.replace('gl = "auto"', 'gl = "vulkan"'), ["--sim"], "rig.gl = 'vulkan'"),
    "serial port missing": ("REAL:/dev/oetdm-no-such-port", [], "stage.url = '/dev/oetdm-no-such-port'"),
    "camera cfg missing": ("REAL-NOCFG", [], "camera.config_file"),
    "travel reversed": ("REAL-TRAVEL", [], "stage.travel_um"),
    "lockstep on a real rig": ("REAL:/dev/null", ["--lockstep"], "--lockstep"),
    "port out of range": (SIM, ["--sim", "--port", "70000"], "--port"),
    "zenoh config missing": (SIM, ["--sim", "--zenoh-config", "/nonexistent/rig.json5"], "--zenoh-config"),
    "record dir is a file": (SIM, ["--sim", "--record-dir", "FILE"], "--record-dir"),
    "calibration unreadable": (SIM, ["--sim", "--calibration", "GARBAGE"], "--calibration"),
}


def _materialise(case: str, tmp_path: Path) -> tuple[Path, list[str]]:
    text, extra, _ = CASES[case]
    if text.startswith("REAL:"):
        text = _real_config(tmp_path, url=text[5:])
    elif text == "REAL-NOCFG":
        text = _real_config(tmp_path).replace(str(tmp_path / "cam.cfg"), str(tmp_path / "gone.cfg"))
    elif text == "REAL-TRAVEL":
        text = _real_config(tmp_path, travel="[100.0, -100.0, -100.0, 100.0]")
    config = tmp_path / "rig.toml"
    config.write_text(text)
    (tmp_path / "FILE").write_text("x")
    (tmp_path / "GARBAGE").write_text("not a calibration")
    extra = [str(tmp_path / a) if a in ("FILE", "GARBAGE") else a for a in extra]
    if "--record-dir" not in extra:
        extra += ["--record-dir", str(tmp_path / "runs" / "deep")]
    return config, extra


@pytest.mark.parametrize("case", list(CASES))
def test_a_bad_start_is_refused_naming_the_field_before_any_device(case, tmp_path, monkeypatch, capsys):
    opened = []
    monkeypatch.setattr(rig_module, "open_rig", lambda *a, **k: opened.append(a))  # a spy only
    config, extra = _materialise(case, tmp_path)
    rc = main(["run", "--config", str(config), *extra])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert CASES[case][2] in err, err
    assert opened == []
    assert not (tmp_path / "runs").exists()  # nothing created


def test_gl_vulkan_is_one_problem_not_three():
    with pytest.raises(ValueError) as info:
        parse_rig_config({"rig": {"sim": True, "gl": "vulkan"}})
    assert len(info.value.problems) == 1, info.value.problems


def test_the_example_config_names_what_this_machine_lacks():
    from oetdm.devices.config import load_rig_config

    problems = reference_problems(load_rig_config(ROOT / "deploy" / "rig.example.toml"))
    assert any(p.startswith("camera.config_file = '/etc/oetdm/orca.cfg'") for p in problems), problems
    assert reference_problems(load_rig_config(ROOT / "deploy" / "rig.example.toml", sim=True)) == []


def test_the_refusal_is_one_line_and_exit_2_as_a_process(tmp_path):
    """As systemd sees it: exit 2 (the unit does not restart on it), one line, no traceback."""
    config, extra = _materialise("serial port missing", tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "oetdm", "run", "--config", str(config), *extra],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "stage.url" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_run_sim_without_config_uses_the_packaged_simulated_rig(tmp_path, monkeypatch, capsys):
    """A newcomer's first try, ``oetdm run --sim``, reads the simulated rig shipped in the
    package rather than stopping on a missing /etc/oetdm/rig.toml (shown here by an option
    refused after that config was read, so that nothing is opened)."""
    import argparse

    from oetdm.daemon.commands.run import SIM_CONFIG, SYSTEM_CONFIG, config_path
    from oetdm.devices.config import load_rig_config

    assert config_path(argparse.Namespace(config=None, sim=True)) == SIM_CONFIG
    assert config_path(argparse.Namespace(config=None, sim=False)) == SYSTEM_CONFIG
    assert load_rig_config(SIM_CONFIG).rig.name == "sim0"
    opened = []
    monkeypatch.setattr(rig_module, "open_rig", lambda *a, **k: opened.append(a))  # a spy only
    rc = main(["run", "--sim", "--port", "70000", "--record-dir", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert rc == 2 and "--port" in err and "rig.toml" not in err, err
    assert opened == []
