"""The U2761A driver against its pyvisa-sim twin (no list_resources(): the resource is opened directly)."""

from __future__ import annotations

import pytest
from devices_fixtures import anyio_backend  # noqa: F401
from oetdm.devices.errors import DeviceDisconnected, DeviceError
from oetdm.devices.field import SIM_YAML, U2761A, U2761ASettings, U2761ATwin

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]


def test_the_simulation_file_ships_in_the_package():
    assert SIM_YAML.is_file() and SIM_YAML.parent.name == "data"


async def test_configures_the_papers_field_and_reads_it_back():
    async with U2761ATwin() as fg:
        assert "U2761A" in await fg.identify()
        await fg.configure(30_000.0, 30.0)
        await fg.set_output(True)
        s = await fg.state()
        assert s == {"function": "SIN", "frequency_hz": 30_000.0, "amplitude_vpp": 30.0, "output": True}
        await fg.set_output(False)
        assert (await fg.state())["output"] is False
        assert fg.health().ok and fg.health().simulated


async def test_out_of_range_field_is_refused_before_it_reaches_the_instrument():
    async with U2761ATwin() as fg:
        await fg.configure(30_000.0, 10.0)
        with pytest.raises(ValueError, match="amplitude_vpp"):
            await fg.configure(30_000.0, 45.0)
        with pytest.raises(ValueError, match="frequency_hz"):
            await fg.configure(-1.0, 10.0)
        assert (await fg.state())["amplitude_vpp"] == 10.0


async def test_unplug_is_a_disconnect_and_the_driver_reopens():
    async with U2761ATwin() as fg:
        await fg.configure(30_000.0, 30.0)
        fg.unplug()
        with pytest.raises(DeviceDisconnected, match="session lost|link failed"):
            await fg.identify()
        assert not fg.health().connected
        with pytest.raises(DeviceDisconnected, match="fault 'unplug'"):
            await fg.identify()
        fg.faults.clear()
        assert "U2761A" in await fg.identify()
        assert fg.health().ok and fg.health().counters["opens"] == 2


@pytest.mark.filterwarnings("ignore:read string doesn't end")
async def test_a_missing_instrument_gives_a_clear_error():
    fg = U2761A(U2761ASettings(resource="USB0::0x0957::0x3C18::NOPE::0::INSTR", visa_library=f"{SIM_YAML}@sim"))
    with pytest.raises(DeviceError, match="not a U2761A|cannot open U2761A"):
        await fg.open()
    assert not fg.health().connected
