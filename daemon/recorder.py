"""The Rerun recorder: one ``.rrd`` file per run, written by a worker thread.

The caller's ``log_*`` methods only put a record on a queue and return (microseconds): the
event loop never waits for Rerun. Bulk records (frames, patterns, detections, plans,
timings) go through a bounded queue and are dropped and counted when it is full; state,
events and metadata are never dropped. The worker flushes the file every ``flush_every_s``
so a crash loses at most that much.

A recording that cannot be written any more (the disk is full, the file system went away)
stops: one log line, ``failed`` holds the reason, ``on_fault(reason)`` is called once (from
the worker thread) and later records are dropped and counted. It is never retried every
second: a full disk does not empty itself.

Each recorder frees its Rerun streams (the recording's and its blueprint's) when it closes:
rerun-sdk keeps every stream made from Python, with a batcher and a sender thread each,
until a sweep finds it orphaned.

Entity paths (DESIGN §5)::

    camera/preview         8-bit binned preview (scaled back to camera pixels)
    camera/full            full 16-bit frame (on demand, ``log_frame(..., full=True)``)
    detections/{robots,headings,targets,debris}    camera-frame scene (``detections/sample/..``
                           when the scene is in the sample frame)
    robots/{id}            each detected robot with an id: centre and radius
    plan/{id}              planned path of robot ``id``, sample frame µm
    projector/pattern      the DMD image
    timing/{name}          scalars (seconds, Hz, ...)
    state, events          the state snapshots (JSON document) and transitions (text log)

Time: the ``time`` timeline is a duration, seconds since the recorder started (monotonic).
"""

from __future__ import annotations

import collections
import errno
import json
import shutil
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import structlog
from oetdm.pipeline.scene import Scene
from rerun import bindings

log = structlog.get_logger(__name__)

TIMELINE = "time"


def default_blueprint() -> rrb.Blueprint:
    """Camera with detection overlays, projector, sample-frame plan, timing plots, events."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(
                    name="camera", origin="/", contents=["camera/**", "detections/**", "- detections/sample/**"]
                ),
                rrb.Spatial2DView(name="projector", origin="projector"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(
                    name="sample (µm)", origin="/", contents=["plan/**", "robots/**", "detections/sample/**"]
                ),
                rrb.TimeSeriesView(name="timing", origin="timing"),
                rrb.TextLogView(name="events", origin="events"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def save_with_blueprint(rec: rr.RecordingStream, path: Path, blueprint: rrb.BlueprintLike, app_id: str) -> None:
    """``rec.save(path, default_blueprint=blueprint)``, leaving no stream behind.

    ``save`` logs the blueprint into a stream of its own whose memory sink refers back to
    that stream, so no sweep can ever free it: with one recording per run, that leaked four
    native threads and 5-20 MiB a run. Here the blueprint stream is made the same way but
    disconnected once the file sink holds the blueprint, so the next
    :func:`sweep_orphaned_streams` frees it. (The in-memory blueprint is drained by the sink
    that reads it, so it cannot be made once and shared.)"""
    stream = rr.RecordingStream._from_native(
        bindings.new_blueprint(
            application_id=app_id, make_default=False, make_thread_default=False, default_enabled=True
        )
    )
    try:
        stream.set_time("blueprint", sequence=0)
        blueprint.to_blueprint()._log_to_stream(stream)
        bindings.save(path=str(path), default_blueprint=stream.memory_recording().storage, recording=rec.to_native())
    finally:
        stream.disconnect()  # drops the memory sink, and with it the reference back
        del stream  # the only reference from Python: freed here, in this thread


def sweep_orphaned_streams() -> None:
    """Free every Rerun stream that Python no longer refers to. Flushes the live ones (blocks
    while it does). Also unsets ``rr.init``'s global recording, which oetdm does not use."""
    sweep = getattr(bindings, "flush_and_cleanup_orphaned_recordings", None)
    if sweep is None:
        log.warning("rerun-sdk has no stream sweep: each closed recording keeps two threads")
        return
    sweep()


def bin_to_u8(frame: np.ndarray, factor: int) -> np.ndarray:
    """Mean-bin a 2-D frame by ``factor`` (cropping the remainder) and stretch its
    min..max to 0..255."""
    h, w = frame.shape[:2]
    h, w = h - h % factor, w - w % factor
    f = frame[:h, :w].astype(np.float32)
    if factor > 1:
        f = f.reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3))
    lo, hi = float(f.min()), float(f.max())
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    return ((f - lo) * scale).astype(np.uint8)


@dataclass
class RecorderStats:
    """Counts since the recorder started."""

    queued: int = 0
    written: int = 0
    dropped: int = 0
    skipped_rate: int = 0
    errors: int = 0
    flushes: int = 0
    #: Flushes that timed out and were tried again at the next one.
    slow_flushes: int = 0
    #: Records dropped because the recording had stopped (see ``Recorder.failed``).
    lost: int = 0


@dataclass(frozen=True)
class _Record:
    kind: str
    t: float
    payload: Any


class Recorder:
    """One run's recording. ``with Recorder(path, run_id=...) as rec: rec.log_frame(...)``."""

    #: Seconds one flush may wait for the file writer.
    flush_timeout_s = 5.0
    #: Flushes in a row that time out before the recording is taken as stuck and stopped.
    max_slow_flushes = 12
    #: Seconds the worker waits for rerun to close the file before it leaves it.
    disconnect_timeout_s = 60.0
    #: Free space (bytes) the recording leaves on its disk: it stops before a write would
    #: go below it. rerun-sdk's writer, once the disk refuses it, can block every later
    #: call on its stream for good (seen: a flush, a close, the exit's shutdown).
    reserve_bytes = 4 * 2**20

    def __init__(
        self,
        path: str | Path,
        *,
        run_id: str,
        app_id: str = "oetdm",
        queue_size: int = 64,
        preview_hz: float = 2.0,
        preview_bin: int = 4,
        pattern_hz: float = 2.0,
        flush_every_s: float = 1.0,
        blueprint: rrb.Blueprint | None = None,
        clock: Callable[[], float] = time.monotonic,
        on_fault: Callable[[str], None] | None = None,
    ) -> None:
        self.path = Path(path)
        self.run_id = run_id
        self.stats = RecorderStats()
        #: Why the recording stopped before its end (None while it is written).
        self.failed: str | None = None
        self._on_fault = on_fault
        self._clock = clock
        self._t0 = clock()
        self._preview_period = 1.0 / preview_hz if preview_hz > 0 else float("inf")
        self._pattern_period = 1.0 / pattern_hz if pattern_hz > 0 else float("inf")
        self._preview_bin = max(1, int(preview_bin))
        self._last_preview = -float("inf")
        self._last_pattern = -float("inf")
        self._flush_every_s = flush_every_s
        self._queue_size = queue_size
        self._bulk: collections.deque[_Record] = collections.deque()
        self._critical: collections.deque[_Record] = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._slow_in_a_row = 0
        self._unflushed_bytes = 0  # handed to rerun since the last flush that went through
        self._scaled_preview = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # The batcher's own tick matches our flush period, so data reaches the file at
        # least every ``flush_every_s`` (also when the worker is busy with a large frame).
        batcher = rr.ChunkBatcherConfig(flush_tick=float(flush_every_s))
        self._rec = rr.RecordingStream(app_id, recording_id=run_id, batcher_config=batcher)
        save_with_blueprint(self._rec, self.path, blueprint or default_blueprint(), app_id)
        self._rec.send_recording_name(run_id)
        self._worker = threading.Thread(target=self._work, name=f"recorder-{run_id}", daemon=True)
        self._worker.start()

    # ---------------------------------------------------------------- caller side
    def log_frame(self, frame: np.ndarray, t: float | None = None, *, full: bool = False) -> bool:
        """Queue a camera frame (2-D, any integer dtype, camera pixels). A binned 8-bit preview
        is logged at most ``preview_hz``; ``full=True`` also logs the whole frame. Returns
        whether it was queued. The frame is not copied: do not modify it afterwards."""
        t = self._now(t)
        if not full and t - self._last_preview < self._preview_period:
            self.stats.skipped_rate += 1
            return False
        self._last_preview = t
        return self._put(_Record("frame_full" if full else "frame", t, frame))

    def log_detections(self, scene: Scene, t: float | None = None) -> bool:
        """Queue a detection result (robots, targets, debris) in the scene's frame."""
        return self._put(_Record("detections", self._now(t), scene))

    def log_plan(self, paths: Mapping[Any, Sequence[Sequence[float]]], t: float | None = None) -> bool:
        """Queue planned paths ``{robot id: [[t, x, y], ...]}`` (sample frame, µm, s)."""
        frozen = {k: np.asarray(v, dtype=np.float64).reshape(-1, 3) for k, v in paths.items()}
        return self._put(_Record("plan", self._now(t), frozen))

    def log_pattern(self, image: np.ndarray, t: float | None = None, *, force: bool = False) -> bool:
        """Queue the projector image (DMD pixels), at most ``pattern_hz`` unless ``force``
        (an image that stays on, such as the hold a run ends with). Not copied."""
        t = self._now(t)
        if not force and t - self._last_pattern < self._pattern_period:
            self.stats.skipped_rate += 1
            return False
        self._last_pattern = t
        return self._put(_Record("pattern", t, image))

    def log_timing(self, name: str, value: float, t: float | None = None) -> bool:
        """Queue one scalar on ``timing/{name}``."""
        return self._put(_Record("timing", self._now(t), (name, float(value))))

    def log_state(self, state: Mapping[str, Any], t: float | None = None) -> None:
        """Record a state snapshot (``StateSnapshot.to_json()``); never dropped."""
        self._put(_Record("state", self._now(t, state.get("time_s")), dict(state)), critical=True)

    def log_event(self, event: Mapping[str, Any], t: float | None = None) -> None:
        """Record a state event (``StateEvent.to_json()``) or any dict; never dropped."""
        self._put(_Record("event", self._now(t, event.get("time_s")), dict(event)), critical=True)

    def set_metadata(self, metadata: Mapping[str, Any]) -> None:
        """Record the run's metadata as recording properties (``run`` property); values that
        are not plain scalars are stored as JSON text. Never dropped."""
        self._put(_Record("metadata", self._now(None), dict(metadata)), critical=True)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write everything queued, flush and close the file."""
        with self._cond:
            if self._closing:
                return
            self._closing = True
            self._cond.notify()
        self._worker.join(timeout_s)
        if self._worker.is_alive():
            log.warning("recorder worker did not finish in time", path=str(self.path))

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def queued(self) -> int:
        """Records waiting for the worker."""
        return len(self._bulk) + len(self._critical)

    # ---------------------------------------------------------------- internals
    def _now(self, t: float | None, fallback: float | None = None) -> float:
        if t is not None:
            return t
        return fallback if fallback is not None else self._clock()

    def _put(self, record: _Record, critical: bool = False) -> bool:
        with self._cond:
            if self.failed is not None:
                self.stats.lost += 1
                return False
            if self._closing:
                self.stats.dropped += 1
                return False
            if critical:
                self._critical.append(record)
            elif len(self._bulk) >= self._queue_size:
                self.stats.dropped += 1
                return False
            else:
                self._bulk.append(record)
            self.stats.queued += 1
            self._cond.notify()
        return True

    def _next(self, deadline: float) -> _Record | None:
        """The next record (critical first), or None at the flush deadline or when closed
        and empty."""
        with self._cond:
            while not self._critical and not self._bulk:
                if self._closing:
                    return None
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._critical.popleft() if self._critical else self._bulk.popleft()

    def _work(self) -> None:
        next_flush = time.monotonic() + self._flush_every_s
        try:
            while True:
                record = self._next(next_flush)
                if record is not None:
                    self._write_safely(record)
                if time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + self._flush_every_s
                if record is None and self._closing and not self.queued:
                    break
        finally:
            if self.failed is None:
                self._flush()
            closed = self._disconnect(self.disconnect_timeout_s)
            # Drop the last reference here, in the worker, then sweep: rerun-sdk keeps every
            # stream made from Python (a batcher and a sender thread each) in a registry
            # until a sweep finds it orphaned, and RecordingStream.__del__ does not sweep
            # that far.
            self._rec = None  # type: ignore[assignment]
            if closed:  # a sweep flushes every live stream, and would wait on a stuck one
                sweep_orphaned_streams()

    def _disconnect(self, timeout_s: float) -> bool:
        """Close the file; False (and one log line) if rerun's writer did not let go within
        ``timeout_s``: the stream is then left to the process's exit, never waited on."""
        rec = self._rec
        done = threading.Event()

        def disconnect() -> None:
            rec.disconnect()
            done.set()

        threading.Thread(target=disconnect, name=f"recorder-close-{self.run_id}", daemon=True).start()
        if done.wait(timeout_s):
            return True
        log.error(
            "recording file not closed: rerun's writer is stuck",
            run_id=self.run_id,
            path=str(self.path),
            waited_s=timeout_s,
        )
        return False

    def _flush(self) -> None:
        """Push what is batched to the file. A flush that times out (a busy machine) is
        slow, not failed: the next one tries again, and only ``max_slow_flushes`` in a row
        stop the recording. Stopping on the first timeout left rerun's writer half-way
        on a full disk, and closing the stream then hung for good."""
        if self.failed is not None:
            return
        try:
            self._rec.flush(timeout_sec=self.flush_timeout_s)
        except Exception as exc:
            if _is_flush_timeout(exc):
                self.stats.slow_flushes += 1
                self._slow_in_a_row += 1
                if self._slow_in_a_row < self.max_slow_flushes:
                    return
            self.stats.errors += 1
            self._stop(exc)
            return
        self._slow_in_a_row = 0
        self._unflushed_bytes = 0
        self.stats.flushes += 1

    def _room_for(self, size: int) -> bool:
        """Whether ``size`` more bytes (and what rerun still holds) leave the reserve free;
        if not, the recording stops here, before the disk refuses a write."""
        try:
            free = shutil.disk_usage(self.path.parent).free
        except OSError as exc:
            self._stop(exc)
            return False
        if free - self._unflushed_bytes - size >= self.reserve_bytes:
            return True
        self._stop(
            OSError(
                errno.ENOSPC,
                f"the disk is full: a {size / 2**20:.1f} MiB record would "
                f"leave less than the recording's reserve of "
                f"{self.reserve_bytes / 2**20:.0f} MiB",
            )
        )
        return False

    def _stop(self, exc: BaseException) -> None:
        """The file cannot be written any more: say so once, drop what is queued."""
        reason = f"recording stopped: {self.path}: {type(exc).__name__}: {exc}{free_space_note(self.path)}"
        with self._cond:
            self.failed = reason
            self.stats.lost += len(self._bulk) + len(self._critical)
            self._bulk.clear()
            self._critical.clear()
        log.error("recording stopped", run_id=self.run_id, reason=reason)
        if self._on_fault is not None:
            try:
                self._on_fault(reason)
            except Exception as cb_exc:  # the recording is over either way
                log.error("recorder fault callback failed", error=repr(cb_exc))

    def _write_safely(self, record: _Record) -> None:
        if self.failed is not None:
            return
        size = _payload_bytes(record.payload)
        if not self._room_for(size):
            return
        self._unflushed_bytes += size
        try:
            self._rec.set_time(TIMELINE, duration=max(0.0, record.t - self._t0))
            getattr(self, f"_write_{record.kind}")(record.payload)
            self.stats.written += 1
        except Exception:
            self.stats.errors += 1
            log.exception("recorder failed to write", kind=record.kind)

    # ---- writers (worker thread)
    def _write_frame(self, frame: np.ndarray) -> None:
        if not self._scaled_preview:  # the preview is drawn at camera-pixel scale
            b = float(self._preview_bin)
            self._rec.log("camera/preview", rr.Transform3D(scale=[b, b, 1.0]), static=True)
            self._scaled_preview = True
        self._rec.log("camera/preview", rr.Image(bin_to_u8(frame, self._preview_bin)))

    def _write_frame_full(self, frame: np.ndarray) -> None:
        self._write_frame(frame)
        self._rec.log("camera/full", rr.Image(frame))

    def _write_detections(self, scene: Scene) -> None:
        base = "detections" if scene.frame == "camera" else f"detections/{scene.frame}"
        robots = scene.robots
        centres = np.array([r.xy for r in robots], dtype=np.float32).reshape(-1, 2)
        radii = np.array([r.radius for r in robots], dtype=np.float32)
        self._rec.log(
            f"{base}/robots",
            rr.Ellipses2D(centers=centres, half_sizes=np.stack([radii, radii], -1), colors=[0, 200, 255]),
        )
        heads = np.array(
            [[np.cos(r.theta) * r.radius, np.sin(r.theta) * r.radius] for r in robots], dtype=np.float32
        ).reshape(-1, 2)
        self._rec.log(f"{base}/headings", rr.Arrows2D(origins=centres, vectors=heads, colors=[0, 200, 255]))
        tc = np.array([t.xy for t in scene.targets], dtype=np.float32).reshape(-1, 2)
        tr = np.array([t.radius for t in scene.targets], dtype=np.float32)
        self._rec.log(
            f"{base}/targets", rr.Ellipses2D(centers=tc, half_sizes=np.stack([tr, tr], -1), colors=[255, 200, 0])
        )
        boxes = np.array([d.bbox for d in scene.debris], dtype=np.float32).reshape(-1, 4)
        self._rec.log(
            f"{base}/debris", rr.Boxes2D(mins=boxes[:, :2], sizes=boxes[:, 2:] - boxes[:, :2], colors=[255, 60, 60])
        )
        for r in robots:
            if r.id >= 0:
                self._rec.log(f"robots/{r.id}", rr.Points2D([r.xy], radii=[r.radius], labels=[str(r.id)]))

    def _write_plan(self, paths: Mapping[Any, np.ndarray]) -> None:
        for rid, path in paths.items():
            self._rec.log(f"plan/{rid}", rr.LineStrips2D([path[:, 1:3]], labels=[str(rid)]))

    def _write_pattern(self, image: np.ndarray) -> None:
        self._rec.log("projector/pattern", rr.Image(image))

    def _write_timing(self, item: tuple[str, float]) -> None:
        name, value = item
        self._rec.log(f"timing/{name}", rr.Scalars(value))

    def _write_state(self, state: dict) -> None:
        self._rec.log("state", rr.TextDocument(json.dumps(state, indent=1, default=str)))

    def _write_event(self, event: dict) -> None:
        text = (
            f"{event['from']} -> {event['to']}: {event.get('reason', '')}"
            if "from" in event and "to" in event
            else json.dumps(event, default=str)
        )
        level = "WARN" if str(event.get("reason", "")).startswith("fault") else "INFO"
        self._rec.log("events", rr.TextLog(text, level=level))

    def _write_metadata(self, metadata: dict) -> None:
        flat = {
            k: v if isinstance(v, (bool, int, float, str)) else json.dumps(v, default=str) for k, v in metadata.items()
        }
        self._rec.send_property("run", rr.AnyValues(drop_untyped_nones=True, **flat))


def _payload_bytes(payload: Any) -> int:
    """What a record may take on disk, over-estimated: its arrays' bytes, else 4 KiB."""
    if isinstance(payload, np.ndarray):
        return int(payload.nbytes)
    if isinstance(payload, Mapping) and payload and all(isinstance(v, np.ndarray) for v in payload.values()):
        return int(sum(v.nbytes for v in payload.values()))
    return 4096


def free_space_note(path: Path) -> str:
    """`` (12.0 MiB free on its disk)`` for the folder of ``path``, or ``""`` if unknown."""
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return ""
    return f" ({free / 2**20:.1f} MiB free on its disk)"


def machine_to_recording(machine, recorder: Recorder):
    """Record every state change of ``machine`` (snapshot and event); returns the remover."""

    def on_change(event, snapshot) -> None:
        recorder.log_state(snapshot.to_json())
        recorder.log_event(event.to_json())

    return machine.add_listener(on_change)


def _is_flush_timeout(exc: Exception) -> bool:
    """True when rerun's ``flush`` gave up waiting rather than failed to write. rerun raises
    a plain RuntimeError for both (0.46), so its message is the only mark of a timeout."""
    return isinstance(exc, RuntimeError) and "timed out" in str(exc).lower()
