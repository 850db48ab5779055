"""Rig configuration (TOML, validation) and the factory that builds the drivers or their twins."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from devices_fixtures import anyio_backend, gl_headless, world  # noqa: F401
from oetdm.devices.camera import MMCamera
from oetdm.devices.config import RigConfigError, load_rig_config, parse_rig_config
from oetdm.devices.field import U2761A
from oetdm.devices.projector import DirectProjector, ProjectorTwin, WindowProjector
from oetdm.devices.rig import open_rig
from oetdm.devices.stage import ProScanStage

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def test_the_example_config_is_valid_and_names_real_drivers():
    cfg = load_rig_config(DEPLOY / "rig.example.toml")
    assert not cfg.sim and cfg.stage.url.startswith("/dev/") and cfg.field.frequency_hz == 30_000.0
    rig = open_rig(cfg)
    assert isinstance(rig.camera, MMCamera) and isinstance(rig.projector, WindowProjector)
    assert isinstance(rig.stage, ProScanStage) and isinstance(rig.field, U2761A)
    assert rig.twins == {} and rig.world is None


@pytest.mark.parametrize(
    "table, message",
    [
        ({"stage": {"url": "/dev/x", "sped": 3}}, "unknown key stage.sped"),
        ({"stage": {"url": "/dev/x", "baud": "9600"}}, "stage.baud must be an integer, got string"),
        ({"stage": {"url": "/dev/x", "speed_percent": 150}}, r"stage.speed_percent = 150 is out of range \[1, 100\]"),
        ({"stage": {"url": "/dev/x", "travel_um": [0, 1, 2]}}, "stage.travel_um must have 4 elements"),
        ({"camera": {"exposure_ms": 0}}, r"camera.exposure_ms = 0.0 is out of range \(0, 10000\]"),
        ({"projector": {"fullscreen": 1}}, "projector.fullscreen must be a boolean"),
        ({"field": {"amplitude_vpp": 45.0}}, r"\[field\] amplitude_vpp must be in \(0, 30.0\]"),
        ({"rig": {"gl": "vulkan"}}, "rig.gl = 'vulkan' is not one of"),
        ({"cameras": {}}, r"unknown section \[cameras\]"),
        ({}, "stage.url is required"),
    ],
)
def test_bad_configs_are_refused_with_the_key_named(table, message):
    data = {"camera": {"config_file": "a.cfg"}, **table}
    if "stage" not in data and table:
        data["stage"] = {"url": "/dev/x"}
    with pytest.raises(RigConfigError, match=message):
        parse_rig_config(data, source="test.toml")


def test_every_problem_is_reported_at_once(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[stage]\nbaud = 1\nfoo = 2\n[camera]\nbinning = 0\n")
    with pytest.raises(RigConfigError) as info:
        load_rig_config(p)
    text = str(info.value)
    assert str(p) in text and len(info.value.problems) == 5
    for key in ("stage.baud", "stage.foo", "camera.binning", "stage.url", "camera.config_file"):
        assert key in text
    with pytest.raises(RigConfigError, match="not valid TOML"):
        p.write_text("[stage\n")
        load_rig_config(p)


def test_a_detection_section_is_read_into_the_rig_config_and_checked_with_the_rest():
    """``oetdm detect tune`` writes a ``[detection]`` section for the rig config: the config
    takes it (the engine detects with it), and a wrong key in it is reported beside the
    other sections' problems, all at once."""
    cfg = parse_rig_config({"detection": {"expected_robots": 4, "sphere_contrast_scale": 0.8}}, sim=True)
    assert cfg.detection.expected_robots == 4
    assert cfg.detection.params.spheres.contrast_scale == 0.8
    assert parse_rig_config({}, sim=True).detection.expected_robots == 0
    with pytest.raises(RigConfigError) as info:
        parse_rig_config({"detection": {"robot_min_score": 3, "colour": 1}, "stage": {"baud": "x"}}, sim=True)
    text = str(info.value)
    for part in ("stage.baud", "detection.robot_min_score must be a number in [0, 1]", "unknown key detection.colour"):
        assert part in text, text
    with pytest.raises(RigConfigError, match=r"\[detection\] must be a table"):
        parse_rig_config({"detection": 3}, sim=True)


def test_sim_override_needs_no_hardware_keys():
    cfg = parse_rig_config({}, sim=True)
    assert cfg.sim and cfg.field is None
    assert load_rig_config(DEPLOY / "rig.example.toml", sim=True).sim


@pytest.mark.anyio
@pytest.mark.gl
@pytest.mark.timeout(60)
async def test_the_sim_rig_drives_one_world_through_every_twin(world, gl_headless):
    cfg = load_rig_config(DEPLOY / "rig.sim.toml")
    rig = open_rig(cfg, world=world)
    assert isinstance(rig.projector, (ProjectorTwin, DirectProjector))
    async with rig:
        x, y = world.stage_offset_um
        assert await rig.stage.move_to((x + 200.0, y)) == pytest.approx((x + 200.0, y), abs=1)
        assert world.stage_offset_um == pytest.approx((x + 200.0, y), abs=1)
        pattern = np.zeros(rig.projector.shape, np.uint8)
        pattern[380:420, 620:660] = 255
        await rig.projector.wait_presented(await rig.projector.show(pattern), timeout_s=2.0)
        frame = await rig.camera.snap(timeout_s=5.0)
        assert frame.image.shape == (2048, 2048)
        await rig.field.configure(30_000.0, 30.0)
        assert (await rig.field.state())["frequency_hz"] == 30_000.0
        health = rig.health()
        assert set(health) == {"stage", "camera", "projector", "field"}
        assert all(h.connected and h.simulated for h in health.values())
    assert not rig.twins["stage"].moving
