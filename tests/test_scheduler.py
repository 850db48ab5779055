"""The pattern scheduler and painter: traps where the trajectory says, pause, barriers, limits."""

from __future__ import annotations

import math
import sys
import threading

import anyio
import numpy as np
import pytest
from oetdm.daemon.clock import SteppedClock
from oetdm.daemon.scheduler import Governor, PatternScheduler, RobotLost, tune_interpreter_for_ticks
from oetdm.pipeline.frames import CameraModel
from oetdm.pipeline.mission import StagePlan
from oetdm.pipeline.patterns import PatternPainter, draw_annulus, draw_robot_sprite
from oetdm.pipeline.shapes import CogwheelShape

DMD = (800, 1280)
CAMERA = CameraModel(1.61, (0.0, 0.0), (2048, 2048))


def affine_cam_to_dmd(xy: np.ndarray) -> np.ndarray:
    """A stand-in calibration: camera px -> DMD px, scale 1/1.5 and a shift."""
    return (np.asarray(xy, float) - np.array([64.0, 424.0])) / 1.5


class Line:
    """A straight trajectory at constant speed (µm, s)."""

    def __init__(self, a, b, speed, heading=0.0):
        self.a, self.b, self.speed, self.heading = np.array(a, float), np.array(b, float), speed, heading

    @property
    def duration_s(self) -> float:
        return float(np.linalg.norm(self.b - self.a) / self.speed)

    def pose_at(self, t):
        f = 1.0 if self.duration_s == 0 else min(max(t / self.duration_s, 0.0), 1.0)
        p = self.a + f * (self.b - self.a)
        return float(p[0]), float(p[1]), self.heading


def painter() -> PatternPainter:
    return PatternPainter(DMD, affine_cam_to_dmd, CAMERA, CogwheelShape())


def lit_centroid(img: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(img)
    return np.array([xs.mean(), ys.mean()])


def test_painter_matches_the_reference_drawing_through_the_mapping():
    p = painter()
    to_dmd = lambda xy: affine_cam_to_dmd(CAMERA.sample_to_camera(xy))  # noqa: E731
    ref = np.zeros(DMD, np.uint8)
    draw_robot_sprite(ref, p.shape, 1500.0, 1200.0, 0.7, to_dmd)
    draw_annulus(ref, 1800.0, 1300.0, *p.annulus_um, to_dmd)
    img = p.paint([(1500.0, 1200.0, 0.7)], [(1800.0, 1300.0)]).copy()
    assert np.mean(img != ref) < 2e-4  # a few edge pixels from the tabulated mapping
    centre = affine_cam_to_dmd(CAMERA.sample_to_camera(np.array([1500.0, 1200.0])))
    sprite_only = p.paint([(1500.0, 1200.0, 0.7)], [])
    # The chamber is dark and the slot open, so the lit centroid sits behind the centre.
    offset = lit_centroid(sprite_only) - centre
    assert np.linalg.norm(offset) < 8.0
    assert np.dot(offset, [math.cos(0.7), math.sin(0.7)]) < 0


def test_painter_follows_the_stage():
    p = painter()
    a = lit_centroid(p.paint([(1500.0, 1200.0, 0.0)]))
    p.set_camera(CAMERA.moved_to((100.0, 0.0)))
    b = lit_centroid(p.paint([(1500.0, 1200.0, 0.0)]))
    assert b[0] - a[0] == pytest.approx(-100.0 / 1.61 / 1.5, abs=0.3)


def run(scheduler, stages, during=None):
    async def main():
        if during is None:
            return [await scheduler.run_stage(s) for s in stages]
        async with anyio.create_task_group() as tg:
            if during is not None:
                tg.start_soon(during)
            out = [await scheduler.run_stage(s) for s in stages]
            tg.cancel_scope.cancel()
            return out

    return anyio.run(main)


class Recorder:
    """``show`` (async, on the loop) and ``submit`` (sync, the ticker thread's hand-over)."""

    def __init__(self):
        self.frames = []
        self.threads = set()

    async def __call__(self, image):
        self.submit(image)

    def submit(self, image):
        self.threads.add(threading.current_thread().name)
        self.frames.append(lit_centroid(image) if image.any() else None)


@pytest.fixture(params=["loop", "thread"])
def ticker(request):
    """Make a scheduler ticking on the event loop in simulated time (a stepped clock: the
    same ticks at any load), or on its ticker thread on the wall clock."""

    def make(show, **kw):
        if request.param == "thread":
            return PatternScheduler(painter(), show, submit=show.submit, **kw)
        return PatternScheduler(painter(), show, clock=SteppedClock(), **kw)

    make.simulated = request.param == "loop"
    return make


def test_stage_moves_the_trap_at_the_set_speed_and_ends_after_settling(ticker):
    show = Recorder()
    s = ticker(show, rate_hz=60.0)
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1065.0, 1200.0), 65.0)}, settle_s=0.2)
    (tau,) = run(s, [stage])
    assert tau == pytest.approx(1.2, abs=1e-6)
    xs = np.array([f[0] for f in show.frames])
    per_tick_dmd = 65.0 / 60 / 1.61 / 1.5
    assert np.max(np.diff(xs)) < per_tick_dmd * 1.5
    assert xs[-1] - xs[0] == pytest.approx(65.0 / 1.61 / 1.5, abs=0.5)
    assert s.stats.ticks == len(show.frames) >= 70
    if ticker.simulated:  # simulated time: each tick on its deadline, 1.2 s at 60 Hz
        assert s.stats.ticks in (72, 73) and s.stats.missed == 0
    else:  # missed ticks depend on the machine's load: bench_scheduler.py measures them
        assert s.stats.missed < s.stats.ticks


def test_pause_freezes_every_trap_and_resume_continues(ticker):
    show = Recorder()
    s = ticker(show, rate_hz=60.0)
    stage = StagePlan(
        "transport",
        {0: Line((1000.0, 1200.0), (1130.0, 1200.0), 65.0), 1: Line((1000.0, 1700.0), (1130.0, 1700.0), 65.0)},
        settle_s=0.0,
    )

    async def pause_then_resume():
        await s.clock.sleep(0.5)
        s.pause()
        await s.clock.sleep(0.3)
        frozen = s.run_time_s
        await s.clock.sleep(0.3)
        assert s.run_time_s == frozen
        s.resume()

    (tau,) = run(s, [stage], during=pause_then_resume)
    assert tau == pytest.approx(2.0)
    xs = np.array([f[0] for f in show.frames])
    still = np.sum(np.abs(np.diff(xs)) < 1e-9)
    if ticker.simulated:  # 0.6 s of frozen ticks at 60 Hz, then 2 s of moving ones
        assert 35 <= still <= 37
        assert len(show.frames) == pytest.approx(2.6 * 60, abs=2)
    else:  # on the wall clock a loaded machine shows fewer of them
        assert still >= 3


def test_stages_are_barriers_the_next_starts_after_the_slowest_robot(ticker):
    show = Recorder()
    s = ticker(show, rate_hz=60.0)
    short = Line((1000.0, 1200.0), (1013.0, 1200.0), 65.0)  # 0.2 s
    long = Line((1000.0, 1700.0), (1065.0, 1700.0), 65.0)  # 1 s
    first = StagePlan("collect", {0: short, 1: long}, settle_s=0.0)
    second = StagePlan(
        "transport",
        {0: Line((1013.0, 1200.0), (1013.0, 1250.0), 65.0), 1: Line((1065.0, 1700.0), (1065.0, 1750.0), 65.0)},
        settle_s=0.0,
    )
    taus = run(s, [first, second])
    assert taus[0] == pytest.approx(1.0)


def test_a_stage_faster_than_the_maximum_is_refused_before_anything_is_shown():
    show = Recorder()
    s = PatternScheduler(painter(), show, max_speed_um_s=100.0)
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1500.0, 1200.0), 400.0)})
    with pytest.raises(ValueError, match="above the maximum"):
        run(s, [stage])
    assert show.frames == []


def test_collect_annulus_goes_off_when_its_robot_arrives():
    counts = []

    async def show(image):
        counts.append(int(np.count_nonzero(image)))

    s = PatternScheduler(painter(), show)
    stage = StagePlan(
        "collect",
        {0: Line((1000.0, 1200.0), (1013.0, 1200.0), 65.0)},
        hold_until_arrival={0: (1500.0, 1500.0)},
        settle_s=0.2,
    )
    run(s, [stage])
    assert counts[0] > counts[-1]  # sprite + annulus, then the sprite alone


def test_governor_slows_for_a_lagging_robot_and_reports_a_lost_one(ticker):
    g = Governor(follow_um=5.0, wait_um=20.0, lost_um=50.0)
    assert g.rate({0: 2.0}) == 1.0
    assert g.rate({0: 12.5}) == pytest.approx(0.5)
    assert g.rate({0: 25.0}) == 0.0
    show = Recorder()
    s = ticker(show, governor=g)
    g.update(0, 900.0, 1200.0, s.clock.now())  # 100 µm behind the trap's start
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1065.0, 1200.0), 65.0)})
    with pytest.raises(RobotLost):
        run(s, [stage])


@pytest.mark.parametrize("lag_um, where", [(30.0, "start"), (10.0, "end")])
def test_a_robot_that_stops_the_run_clock_too_long_is_lost(ticker, lag_um, where):
    """30 µm behind its trap the rate is 0 but the robot is not beyond ``lost_um``; 10 µm
    behind the goal the stage never settles. Either way the run would wait forever."""
    g = Governor(follow_um=5.0, wait_um=20.0, lost_um=50.0, max_wait_s=0.5)
    s = ticker(Recorder(), governor=g)
    line = Line((1000.0, 1200.0), (1013.0, 1200.0), 65.0)  # 0.2 s
    stage = StagePlan("transport", {0: line}, settle_s=0.1)
    x = (1000.0 if where == "start" else 1013.0) - lag_um

    async def park():  # the tracker keeps seeing the robot where it is stuck
        while True:
            g.update(0, x, 1200.0, s.clock.now())
            await s.clock.sleep(0.02)

    async def main():
        async with anyio.create_task_group() as tg:
            tg.start_soon(park)
            try:
                await s.run_stage(stage)
            except RobotLost as exc:
                return exc
            finally:
                tg.cancel_scope.cancel()

    t0 = s.clock.now()
    lost = anyio.run(main)
    assert isinstance(lost, RobotLost), "the stage ended although the robot never caught up"
    assert lost.robot == 0 and lost.lag_um == pytest.approx(lag_um, abs=0.5)
    assert s.clock.now() - t0 >= 0.5
    if ticker.simulated:  # given up on the first tick past the wait
        assert 0.5 < lost.waited_s <= 0.5 + 2 * s.period_s
    else:
        assert 0.5 <= lost.waited_s < 2.0
    assert "not catching up for" in str(lost)


def test_ticker_thread_hands_images_over_off_the_loop_and_hold_uses_show():
    show = Recorder()
    s = PatternScheduler(painter(), show, submit=show.submit)
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1013.0, 1200.0), 65.0)}, settle_s=0.0)

    async def main():
        await s.run_stage(stage)
        ticked = set(show.threads)
        await s.hold(0.05)
        return ticked

    ticked = anyio.run(main)
    assert ticked == {"pattern-ticker"}
    assert threading.main_thread().name in show.threads  # hold() shows on the loop
    assert s.stats.ticks >= 10


def test_cancelling_a_threaded_stage_stops_its_ticker():
    show = Recorder()
    s = PatternScheduler(painter(), show, submit=show.submit)
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1650.0, 1200.0), 65.0)})  # 10 s

    async def main():
        with anyio.move_on_after(0.3):
            await s.run_stage(stage)

    anyio.run(main)
    n = len(show.frames)
    assert 0 < n < 300
    assert not any(t.name == "pattern-ticker" for t in threading.enumerate())
    assert len(show.frames) == n


def test_abort_ends_a_threaded_stage_at_the_next_tick():
    show = Recorder()
    s = PatternScheduler(painter(), show, submit=show.submit)
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1650.0, 1200.0), 65.0)})

    async def abort_soon():
        await anyio.sleep(0.2)
        s.abort()

    (tau,) = run(s, [stage], during=abort_soon)
    assert tau < 5.0


def test_a_refused_realtime_priority_leaves_the_ticker_running(monkeypatch):
    def refuse(*_args):
        raise PermissionError("not permitted")

    monkeypatch.setattr("os.sched_setscheduler", refuse, raising=False)
    show = Recorder()
    s = PatternScheduler(painter(), show, submit=show.submit, realtime_priority=10)
    stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1006.5, 1200.0), 65.0)}, settle_s=0.0)
    (tau,) = run(s, [stage])
    assert tau == pytest.approx(0.1)
    assert s.priority.startswith("normal")


def test_tune_interpreter_lowers_the_switch_interval_and_never_raises_it():
    before = sys.getswitchinterval()
    try:
        sys.setswitchinterval(0.005)
        assert tune_interpreter_for_ticks(0.0005) == pytest.approx(0.005)
        assert sys.getswitchinterval() == pytest.approx(0.0005)
        assert tune_interpreter_for_ticks(0.002) == pytest.approx(0.0005)
        assert sys.getswitchinterval() == pytest.approx(0.0005)
    finally:
        sys.setswitchinterval(before)


def test_loop_ticks_in_simulated_time_are_the_same_beside_a_busy_thread():
    """On a stepped clock the ticks do not depend on how busy the machine is: a paced run
    beside a thread that keeps the interpreter busy shows the same images as one without."""

    def one_run(busy: bool) -> tuple[np.ndarray, float]:
        show = Recorder()
        g = Governor(follow_um=5.0, wait_um=20.0, lost_um=50.0)
        s = PatternScheduler(painter(), show, governor=g, clock=SteppedClock())
        stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1065.0, 1200.0), 65.0)}, settle_s=0.1)

        async def follow():  # 8 µm behind a moving trap (the run clock slows to 0.8), then on it
            while True:
                x, y = s.last_traps.get(0, (1000.0, 1200.0))
                lag = 8.0 if s.run_time_s < 1.0 else 0.0
                g.update(0, x - lag, y, s.clock.now())
                await s.clock.sleep(0.1)

        stop = threading.Event()

        def spin():
            while not stop.is_set():
                pass

        spinner = threading.Thread(target=spin, daemon=True)
        if busy:
            spinner.start()
        try:
            run(s, [stage], during=follow)
        finally:
            stop.set()
            if busy:
                spinner.join()
        return np.array(show.frames), s.clock.now()

    quiet, t_quiet = one_run(False)
    busy, t_busy = one_run(True)
    assert t_quiet == t_busy and t_quiet > 1.2  # slowed: more than the 1.2 s of an unpaced run
    assert np.array_equal(quiet, busy)


def test_a_projector_that_falls_behind_slows_the_traps_instead_of_making_them_jump():
    """A window that draws at 20 Hz while the ticks come at 60 Hz (a starved window): paced
    by what it presented with a lead of one image, the traps move at most one tick's step
    between images on screen and the stage takes three times as long; with a lead of two,
    two steps and half as long again; unpaced they jump three ticks' worth."""

    def one_run(paced: bool, lead: int = 1) -> tuple[np.ndarray, float, int]:
        clock = SteppedClock()
        on_screen: list[np.ndarray] = []
        state = {"seq": 0, "shown": 0, "pending": None, "next_draw_s": 0.0}

        def draw():  # the window draws the newest image it has at 20 Hz
            while clock.now() >= state["next_draw_s"] - 1e-9:
                state["next_draw_s"] += 3 / 60
                if state["pending"] is not None and state["pending"][0] > state["shown"]:
                    state["shown"], img = state["pending"]
                    on_screen.append(lit_centroid(img))

        async def show(image):
            draw()
            state["seq"] += 1
            state["pending"] = (state["seq"], image)
            return state["seq"]

        def presented():
            draw()
            return state["shown"]

        s = PatternScheduler(painter(), show, clock=clock, presented=presented if paced else None, max_lead_ticks=lead)
        stage = StagePlan("transport", {0: Line((1000.0, 1200.0), (1065.0, 1200.0), 65.0)}, settle_s=0.0)
        run(s, [stage])
        return np.array(on_screen), clock.now(), s.stats.waited

    per_tick_dmd = 65.0 / 60 / 1.61 / 1.5
    paced, t_paced, waited = one_run(True)
    led, t_led, _ = one_run(True, lead=2)
    jumpy, t_jumpy, _ = one_run(False)
    assert np.max(np.diff(paced[:, 0])) < 1.5 * per_tick_dmd
    assert 1.5 * per_tick_dmd < np.max(np.diff(led[:, 0])) < 2.5 * per_tick_dmd
    assert np.max(np.diff(jumpy[:, 0])) > 2.5 * per_tick_dmd
    assert t_jumpy == pytest.approx(1.0, abs=0.05)
    assert t_paced == pytest.approx(3.0, abs=0.1) and waited > 100
    assert t_led == pytest.approx(1.5, abs=0.1)
