"""The ProScan driver against the simulated ProScan controller (pty and TCP)."""

from __future__ import annotations

import math
import time

import anyio
import pytest
from devices_fixtures import anyio_backend, world  # noqa: F401
from oetdm.devices.errors import DeviceDisconnected, DeviceProtocolError, DeviceReplyError, DeviceTimeout
from oetdm.devices.stage import ProScanSettings, ProScanStage, ProScanTwin, ProScanTwinSettings
from oetdm.devices.stage.motion import move_duration_s, trapezoid

pytestmark = [pytest.mark.anyio, pytest.mark.timeout(30)]

TWIN = ProScanTwinSettings(full_speed_um_s=10_000.0, full_accel_um_s2=100_000.0)


def driver_for(twin: ProScanTwin, **kw) -> ProScanStage:
    s = ProScanSettings(
        url=twin.url,
        full_speed_um_s=TWIN.full_speed_um_s,
        full_accel_um_s2=TWIN.full_accel_um_s2,
        reply_timeout_s=0.3,
        **kw,
    )
    return ProScanStage(s, simulated=True)


@pytest.fixture(params=["pty", "tcp"])
def twin(request, world):
    with ProScanTwin(world, TWIN, transport=request.param) as t:
        yield t


@pytest.fixture
def pty_twin(world):
    with ProScanTwin(world, TWIN, transport="pty") as t:
        yield t


def test_trapezoid_profile_reaches_distance_in_expected_time():
    p = trapezoid(3000.0, 5000.0, 50_000.0)  # 0.1 s ramp, 0.5 s cruise, 0.1 s ramp
    assert p.duration_s == pytest.approx(0.7)
    assert p.distance_um == pytest.approx(3000.0)
    short = trapezoid(100.0, 5000.0, 50_000.0)  # triangle
    assert short.distance_um == pytest.approx(100.0)
    assert short.duration_s == pytest.approx(2 * math.sqrt(100.0 / 50_000.0))


async def test_move_ends_at_target_and_takes_the_time_its_speed_implies(twin, world):
    async with driver_for(twin, speed_percent=50, accel_percent=50) as stage:
        start = await stage.position_um()
        assert start == pytest.approx(world.stage_offset_um)
        target = (start[0] + 3000.0, start[1] - 1000.0)
        expected = move_duration_s(math.hypot(3000.0, 1000.0), 5000.0, 50_000.0)
        t0 = time.monotonic()
        reached = await stage.move_to(target)
        took = time.monotonic() - t0
        assert reached == pytest.approx(target, abs=1.0)
        assert world.stage_offset_um == pytest.approx(target, abs=1.0)
        assert took >= expected  # never faster than its speed and acceleration allow
        h = stage.health()
        assert h.connected and h.ok and h.counters["moves"] == 1


async def test_world_stage_moves_during_the_move(pty_twin, world):
    async with driver_for(pty_twin, speed_percent=20) as stage:  # 2000 µm/s
        x0, y0 = world.stage_offset_um
        seen: list[float] = []

        async def watch():
            while True:
                seen.append(world.stage_offset_um[0])
                await anyio.sleep(0.02)

        async with anyio.create_task_group() as tg:
            tg.start_soon(watch)
            await stage.move_to((x0 + 1000.0, y0))
            tg.cancel_scope.cancel()
        inside = [x for x in seen if x0 + 50 < x < x0 + 950]
        assert len(inside) >= 5, "the world's stage should pass through intermediate positions"
        assert seen == sorted(seen)


async def test_bad_targets_are_refused_without_a_command(pty_twin):
    async with driver_for(pty_twin) as stage:
        n = pty_twin.commands_seen
        with pytest.raises(ValueError, match="outside travel"):
            await stage.move_to((1e9, 0.0))
        with pytest.raises(ValueError, match="finite"):
            await stage.move_to((math.nan, 0.0))
        with pytest.raises(ValueError, match="1..100"):
            await stage.set_speed_um_s(1e9)
        assert pty_twin.commands_seen == n


async def test_speed_setting_changes_move_time(pty_twin, world):
    async with driver_for(pty_twin) as stage:
        await stage.set_speed_um_s(2000.0)
        assert pty_twin.speed_percent == 20
        x0, y0 = world.stage_offset_um
        t0 = time.monotonic()
        await stage.move_to((x0 + 800.0, y0))
        took = time.monotonic() - t0
        assert took >= move_duration_s(800.0, 2000.0, 50_000.0)  # 20 %: slower than the default 50 % allows


async def assert_recovers(stage: ProScanStage, twin: ProScanTwin) -> None:
    twin.faults.clear()
    await anyio.to_thread.run_sync(twin.wait_link)  # the link open again, at any load
    await stage.position_um()
    x, y = await stage.position_um()
    assert await stage.move_to((x + 10.0, y)) == pytest.approx((x + 10.0, y), abs=1.0)
    assert stage.health().ok


FAULTS = {
    "error": (dict(code=5, times=1), DeviceReplyError, "E,5", "device_errors"),
    "garbage": (dict(times=1), DeviceProtocolError, "garbage", "garbage"),
    "silence": ({}, DeviceTimeout, "did not answer", "timeouts"),
    "unplug": ({}, DeviceDisconnected, "ProScan port", "disconnects"),
}


@pytest.mark.parametrize("kind", sorted(FAULTS))
async def test_each_fault_gives_a_clear_error_a_health_change_and_recovery(twin, kind):
    params, exc, text, counter = FAULTS[kind]
    async with driver_for(twin) as stage:
        await stage.position_um()
        twin.faults.inject(kind, **params)
        await anyio.to_thread.run_sync(twin.wait_link)  # unplugged: the link closed before the query
        t0 = time.monotonic()
        with pytest.raises(exc, match=text):
            await stage.position_um()
        assert time.monotonic() - t0 < 10.0  # an error, not a hang (reply timeout 0.3 s; a busy machine)
        h = stage.health()
        assert not h.ok and h.counters[counter] == 1 and h.last_error
        if kind == "unplug":
            assert not h.connected
            with pytest.raises(DeviceDisconnected, match="cannot open"):
                await stage.position_um()  # still unplugged: the reconnect fails clearly
        await assert_recovers(stage, twin)


async def test_error_reply_to_a_move_is_reported(pty_twin, world):
    async with driver_for(pty_twin) as stage:
        pty_twin.faults.inject("error", code=8, times=1)
        x, y = world.stage_offset_um
        # the position query before the move takes the error
        with pytest.raises(DeviceReplyError, match=r"E,8 \(value out of range\)") as info:
            await stage.move_to((x + 100, y))
        assert info.value.code == 8
        assert await stage.move_to((x + 100, y)) == pytest.approx((x + 100, y), abs=1)


async def test_silence_during_a_move_times_out_by_the_move_size(pty_twin, world):
    async with driver_for(pty_twin, speed_percent=50) as stage:
        x, y = world.stage_offset_um
        limit = stage.move_timeout_s(2000.0)
        async with anyio.create_task_group() as tg:

            async def go_quiet():
                await anyio.sleep(0.1)
                pty_twin.faults.inject("silence")

            tg.start_soon(go_quiet)
            t0 = time.monotonic()
            with pytest.raises(DeviceTimeout):
                await stage.move_to((x + 2000.0, y))
            took = time.monotonic() - t0
        assert stage.expected_move_s(2000.0) < took <= limit + 10.0  # timed out by the move size, no hang
        await assert_recovers(stage, pty_twin)


async def test_garbage_instead_of_the_end_of_move(pty_twin, world):
    async with driver_for(pty_twin) as stage:
        x, y = world.stage_offset_um
        await stage.position_um()
        async with anyio.create_task_group() as tg:

            async def spoil():
                await anyio.sleep(0.05)
                pty_twin.faults.inject("garbage", times=1)

            tg.start_soon(spoil)
            with pytest.raises(DeviceProtocolError):
                await stage.move_to((x + 1000.0, y))
        await assert_recovers(stage, pty_twin)


async def test_unplug_mid_move_is_a_disconnect_not_a_hang(twin, world):
    async with driver_for(twin, speed_percent=20) as stage:
        x, y = world.stage_offset_um
        async with anyio.create_task_group() as tg:

            async def pull():
                await anyio.sleep(0.1)
                twin.faults.inject("unplug")

            tg.start_soon(pull)
            t0 = time.monotonic()
            with pytest.raises(DeviceDisconnected):
                await stage.move_to((x + 2000.0, y))
            assert time.monotonic() - t0 < stage.expected_move_s(2000.0)  # before the move would end
        assert not stage.health().connected
        await assert_recovers(stage, twin)
        assert stage.health().counters["connects"] == 2


async def test_cancelled_move_stops_the_stage(pty_twin, world):
    async with driver_for(pty_twin, speed_percent=10) as stage:  # 1000 µm/s
        x, y = world.stage_offset_um
        with anyio.move_on_after(0.2):
            await stage.move_to((x + 3000.0, y))
        await anyio.sleep(0.1)
        assert not pty_twin.moving
        stopped_at = world.stage_offset_um[0]
        assert x + 50 < stopped_at < x + 2900  # stopped on the way (at any load), not at the target
        assert (await stage.position_um())[0] == pytest.approx(stopped_at, abs=1.0)


async def test_stop_mid_move_brakes_and_reports(pty_twin, world):
    async with driver_for(pty_twin, speed_percent=10) as stage:
        x, y = world.stage_offset_um
        async with anyio.create_task_group() as tg:

            async def brake():
                await anyio.sleep(0.2)
                pty_twin.faults.clear()
                pty_twin._stop_motion(True)  # the hand-held joystick's stop button, on the controller

            tg.start_soon(brake)
            reached = await stage.move_to((x + 3000.0, y))  # the move's "R" comes after braking
        assert x + 100 < reached[0] < x + 2900  # braked on the way (at any load)
