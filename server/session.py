"""One session per sensor: a guarded state machine, a drop-oldest frame queue, a worker thread.

The machine's phases (``Phase``)::

    uncalibrated ──capture──► calibrating ──done──► active
         ▲  └────stored / PUT calibration───────────► │
         └──────────── reset (DELETE) ◄───────────────┘

``calibrating`` returns to where it came from when a capture fails. Any other move raises
``InvalidTransition`` naming the session and both phases. While ``active``, whether anyone is
being tracked is the tracker's to say (``tracker.LiveTracker``: its people rule, its ``lost``):
the session's ``state`` (``SessionState``, what the REST API, the metrics and the stream report)
is ``tracking`` or ``lost`` as the tracker decided on its last frame.

Frames come in from the event loop (``submit``) or a source thread; the worker thread steps the
sensor's ``tracker.LiveTracker`` off the event loop and publishes each ``FrameResult`` to the hub.
When the tracker falls behind, ``submit`` drops the oldest waiting frame and counts it
(``formats.queues.DropQueue``). The session adds only the thread, the queue, the calibration
captures and the outputs.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any

import numpy as np

from formats.queues import DropQueue
from server.hub import Hub
from server.metrics import Metrics, labels
from tracker import LiveTracker

if TYPE_CHECKING:  # both load Open3D; the app imports them when it first needs them
    from calibration.calibrator import Calibrator
    from calibration.store import Calibration

log = logging.getLogger(__name__)

STALE_AFTER_S = 2.0  # a sensor that sent frames and then nothing for this long shows "stale": true


class CaptureState(str, Enum):
    """Where a calibration capture is: collecting frames, fitting them, or finished one way."""

    CAPTURING = "capturing"
    FITTING = "fitting"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"  # the server shut down before it finished

    @property
    def running(self) -> bool:
        return self in (CaptureState.CAPTURING, CaptureState.FITTING)


class Phase(str, Enum):
    """The session machine's own states."""

    UNCALIBRATED = "uncalibrated"
    CALIBRATING = "calibrating"
    ACTIVE = "active"  # calibrated: the tracker runs, and says who is tracked


class SessionState(str, Enum):
    """What a session reports: its phase, with ``active`` told apart by the tracker."""

    UNCALIBRATED = "uncalibrated"
    CALIBRATING = "calibrating"
    TRACKING = "tracking"
    LOST = "lost"


ALLOWED: dict[Phase, frozenset[Phase]] = {
    Phase.UNCALIBRATED: frozenset({Phase.CALIBRATING, Phase.ACTIVE}),
    Phase.CALIBRATING: frozenset({Phase.ACTIVE, Phase.UNCALIBRATED}),
    Phase.ACTIVE: frozenset({Phase.CALIBRATING, Phase.UNCALIBRATED}),
}


class InvalidTransition(RuntimeError):
    pass


class SessionBusy(RuntimeError):
    """A request that conflicts with the session's current activity (HTTP 409)."""


class StateMachine:
    """The guarded state of one session; transitions are atomic and checked against ``ALLOWED``."""

    def __init__(self, name: str, state: Phase = Phase.UNCALIBRATED) -> None:
        self.name = name
        self._state = state
        self._lock = threading.Lock()
        self.changed_at = time.time()

    @property
    def state(self) -> Phase:
        return self._state

    def to(self, new: Phase, *, expect: Phase | frozenset[Phase] | None = None) -> Phase:
        """Move to ``new``; return the previous state. ``expect`` guards against a race."""
        with self._lock:
            old = self._state
            if expect is not None:
                allowed_from = expect if isinstance(expect, frozenset) else frozenset({expect})
                if old not in allowed_from:
                    raise InvalidTransition(
                        f"session {self.name!r}: expected state {sorted(s.value for s in allowed_from)}, "
                        f"is {old.value!r} (moving to {new.value!r})")
            if new not in ALLOWED[old]:
                raise InvalidTransition(
                    f"session {self.name!r}: cannot go from {old.value!r} to {new.value!r} "
                    f"(allowed: {sorted(s.value for s in ALLOWED[old])})")
            self._state = new
            self.changed_at = time.time()
            return old


@dataclass
class IngestFrame:
    seq: int
    timestamp: float  # the sensor's, seconds
    s_points: np.ndarray  # (N, 3) float32 sensor frame
    received: float  # time.perf_counter() when the frame reached the server


@dataclass
class CaptureJob:
    """Collects the next ``frames`` frames, then fits ground and/or background from them."""

    sensor: str
    frames: int
    ground: bool
    background: bool
    params: dict[str, Any] = field(default_factory=dict)
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])
    status: CaptureState = CaptureState.CAPTURING
    error: str | None = None
    captured: list[np.ndarray] = field(default_factory=list)
    created: float = field(default_factory=time.time)
    finished: float | None = None
    last_frame: float = field(default_factory=time.monotonic)
    done: threading.Event = field(default_factory=threading.Event)
    no_space: bool = False  # failed because the calibration could not be saved: the data disk is full

    def describe(self) -> dict[str, Any]:
        return {
            "id": self.id, "sensor": self.sensor, "status": self.status.value, "error": self.error,
            "frames": self.frames, "captured": len(self.captured), "ground": self.ground,
            "background": self.background, "created": self.created, "finished": self.finished,
        }


class Session:
    """The live state of one sensor. Thread-safe; ``submit`` never blocks."""

    def __init__(self, sensor: str, *, hub: Hub, metrics: Metrics, tracker: LiveTracker,
                 calibrator: Calibrator, queue_size: int = 2, recent_frames: int = 50,
                 capture_timeout_s: float = 10.0, calibration: Calibration | None = None) -> None:
        self.sensor = sensor
        self.hub = hub
        self.metrics = metrics
        self.tracker = tracker
        self.tracker.sensor = sensor
        self.calibrator = calibrator  # fits and persists calibrations
        self.machine = StateMachine(sensor)
        self._lab = labels(sensor=sensor)
        drop_lab = labels(sensor=sensor, reason="queue")
        self._queue: DropQueue[IngestFrame] = DropQueue(
            queue_size, on_drop=lambda: self.metrics.inc("movin_frames_dropped_total", drop_lab))
        self._lock = threading.RLock()  # the capture job and the ingest counter
        self._recent: deque[np.ndarray] = deque(maxlen=recent_frames)
        self._capture_timeout_s = capture_timeout_s
        self._seq = 0
        self._job: CaptureJob | None = None
        self._last_job: CaptureJob | None = None
        self._thread: threading.Thread | None = None
        self.source: str | None = None  # "websocket", "sim:...", ...: who feeds frames
        self.profile: str | None = None  # the formats.profiles name its feeder gave (None: read off the frames)
        self.ingest_owner: object | None = None
        self.frames_in = 0
        self.frames_rejected = 0  # refused at ingest: malformed or over the rate limit
        self.frames_repaired = 0  # changed at ingest: a timestamp moved forward, points beyond range dropped
        self.frames_processed = 0
        self.poses = 0
        self.last_people: tuple = ()  # the tracker's people of the last frame (tracker.PersonResult)
        self.created_at = time.time()
        self.last_frame_at: float | None = None
        self.ingest_left_at: float | None = None  # when the last driver disconnected
        self.last_timestamp: float | None = None  # the sensor's timestamp of the last frame submitted
        self.last_received: float | None = None  # and its time.perf_counter() at the server
        self.clock_offset = 0.0  # added to a driver's timestamps since its clock last stepped back (ingest)
        self._rate_window: deque[float] = deque(maxlen=40)
        if calibration is not None:
            self.tracker.set_calibration(calibration)
            self.machine.to(Phase.ACTIVE)

    @property
    def frames_dropped(self) -> int:
        """Frames dropped from the queue because the tracker was behind."""
        return self._queue.dropped

    # --- life cycle ----------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"session-{self.sensor}", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._queue.close()
        job = self._job
        if job is not None:
            self._finish_job(job, CaptureState.CANCELLED, "server shutting down")
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def state(self) -> SessionState:
        """The phase, ``active`` as the tracker's ``tracking`` or ``lost``."""
        phase = self.machine.state
        if phase != Phase.ACTIVE:
            return SessionState(phase.value)
        return SessionState.LOST if self.tracker.lost else SessionState.TRACKING

    @property
    def calibration(self) -> Calibration | None:
        return self.tracker.calibration

    # --- ingest ----------------------------------------------------------------------------------

    def submit(self, timestamp: float, s_points: np.ndarray, received: float | None = None) -> int:
        """Queue one frame for the tracker; returns its seq. Drops the oldest waiting frame if full."""
        received = time.perf_counter() if received is None else received
        with self._lock:
            seq = self._seq
            self._seq += 1
            self.frames_in += 1
            self.last_frame_at = time.time()
            self.last_timestamp, self.last_received = timestamp, received
            self._rate_window.append(received)
        self._queue.put(IngestFrame(seq, timestamp, s_points, received))
        self.metrics.inc("movin_frames_in_total", self._lab)
        return seq

    def active_at(self) -> float:
        """The last time (``time.time()``) anything happened here: created, a frame, a driver leaving."""
        return max(t for t in (self.created_at, self.last_frame_at, self.ingest_left_at) if t is not None)

    def queue_depth(self) -> int:
        return len(self._queue)

    def fps(self) -> float:
        """Ingest rate over the last frames (0 when silent for more than a second)."""
        window = list(self._rate_window)
        if len(window) < 2 or time.perf_counter() - window[-1] > 1.0:
            return 0.0
        return (len(window) - 1) / max(window[-1] - window[0], 1e-9)

    def recent_frames(self, n: int) -> list[np.ndarray]:
        frames = list(self._recent)
        return frames[-n:] if n > 0 else []

    # --- calibration -----------------------------------------------------------------------------

    def set_calibration(self, calibration: Calibration | None) -> None:
        """Use ``calibration`` (already validated and saved), or forget it (``None``)."""
        if self._job is not None and self._job.status.running:
            raise SessionBusy(f"session {self.sensor!r}: a calibration capture ({self._job.id}) is running")
        self.tracker.set_calibration(calibration)
        phase = self.machine.state
        if calibration is None:
            if phase != Phase.UNCALIBRATED:
                self.machine.to(Phase.UNCALIBRATED)
        elif phase == Phase.UNCALIBRATED:
            self.machine.to(Phase.ACTIVE)

    def start_capture(self, frames: int, *, ground: bool, background: bool,
                      params: dict[str, Any] | None = None) -> CaptureJob:
        """Capture the next ``frames`` frames and fit from them (on a helper thread)."""
        if frames < 1:
            raise ValueError(f"start_capture: frames must be >= 1, got {frames}")
        if not (ground or background):
            raise ValueError("start_capture: nothing to fit (ground and background both False)")
        if not ground and self.tracker.calibration is None:
            raise SessionBusy(f"session {self.sensor!r}: background capture needs a ground "
                              "calibration first (POST .../calibration/ground)")
        with self._lock:
            if self._job is not None:
                raise SessionBusy(f"session {self.sensor!r}: capture {self._job.id} is already "
                                  f"{self._job.status.value}")
            job = CaptureJob(self.sensor, frames, ground, background, dict(params or {}))
            self.machine.to(Phase.CALIBRATING)
            self._job = job
            self._last_job = job
        return job

    def last_job(self) -> CaptureJob | None:
        return self._last_job

    def _feed_job(self, job: CaptureJob, s_points: np.ndarray) -> None:
        job.captured.append(s_points)
        job.last_frame = time.monotonic()
        if len(job.captured) >= job.frames and job.status == CaptureState.CAPTURING:
            job.status = CaptureState.FITTING
            threading.Thread(target=self._fit_job, args=(job,), name=f"fit-{self.sensor}", daemon=True).start()

    def _fit_job(self, job: CaptureJob) -> None:
        try:
            calibration = self.calibrator.fit(self.sensor, job.captured, base=self.tracker.calibration,
                                              ground=job.ground, background=job.background,
                                              profile=self.profile, **job.params)
        except OSError as e:  # fitted, not saved (disk full): not applied either
            job.no_space = e.errno in (28, 122)  # ENOSPC, EDQUOT
            why = f"[Errno {e.errno}] {e.strerror}" if e.strerror else str(e)
            log.error("session %s: capture %s: the calibration could not be saved: %s", self.sensor, job.id, why)
            self._finish_job(job, CaptureState.FAILED,
                             f"the calibration could not be saved ({why}); it is not in force")
            return
        except Exception as e:  # noqa: BLE001 - reported in the job, never kills the session
            log.warning("session %s: capture %s failed: %s", self.sensor, job.id, e)
            self._finish_job(job, CaptureState.FAILED, str(e))
            return
        self.tracker.set_calibration(calibration)
        self._finish_job(job, CaptureState.DONE, None)

    def _finish_job(self, job: CaptureJob, status: CaptureState, error: str | None) -> None:
        with self._lock:
            if self._job is not job:
                return
            self._job = None
            job.status, job.error, job.finished = status, error, time.time()
            back = Phase.ACTIVE if self.tracker.calibration is not None else Phase.UNCALIBRATED
            if self.machine.state == Phase.CALIBRATING:
                self.machine.to(back)
        job.captured = []  # the frames are fitted: free them
        job.done.set()

    # --- worker ----------------------------------------------------------------------------------

    def _check_capture_timeout(self) -> None:
        job = self._job
        if job is not None and job.status == CaptureState.CAPTURING and \
                time.monotonic() - job.last_frame > self._capture_timeout_s:
            self._finish_job(job, CaptureState.FAILED, f"no frames from sensor {self.sensor!r} for "
                             f"{self._capture_timeout_s:g} s ({len(job.captured)} of {job.frames} captured)")

    def _run(self) -> None:
        while True:
            frame = self._queue.get(timeout=0.5)
            if frame is None:
                if self._queue.closed:
                    return
                self._check_capture_timeout()
                continue
            try:
                self._process(frame)
            except Exception:  # noqa: BLE001 - one bad frame must not end the session
                self.metrics.inc("movin_pipeline_errors_total", self._lab)
                log.exception("session %s: pipeline failed on frame %d", self.sensor, frame.seq)

    def _process(self, frame: IngestFrame) -> None:
        start = time.perf_counter()
        self._recent.append(frame.s_points)
        job = self._job
        if job is not None and job.status == CaptureState.CAPTURING:
            self._feed_job(job, frame.s_points)
        track = self.machine.state == Phase.ACTIVE
        out = self.tracker.step(frame.s_points, frame.timestamp, estimate=track)
        latency = {"queue": (start - frame.received) * 1e3, **out.latency_ms}
        for arr in (frame.s_points, out.w_points, out.foreground):
            if arr is not None:
                arr.flags.writeable = False
        self.frames_processed += 1
        if out.pose is not None:
            self.poses += 1
            self.metrics.inc("movin_poses_total", self._lab)
        latency["total"] = (time.perf_counter() - frame.received) * 1e3
        # a frame segmented while calibrating (or before) reports the phase; an active one the tracker's
        state = out.state if track else SessionState(self.machine.state.value).value
        result = dataclasses.replace(out, sensor=self.sensor, seq=frame.seq, latency_ms=latency,
                                     state=state, received=frame.received)
        self.metrics.inc("movin_frames_processed_total", self._lab)
        for stage, ms in latency.items():
            self.metrics.observe("movin_stage_latency_seconds", labels(sensor=self.sensor, stage=stage), ms / 1e3)
        self.last_people = result.people
        self.hub.publish(result)

    def people(self) -> list[dict[str, Any]]:
        """The people the last frame tracked: id, state and pelvis position (world, m)."""
        return [{"person": p.person, "state": p.state,
                 "position": None if p.pose is None else [round(float(v), 4) for v in p.pose.root_position]}
                for p in self.last_people]

    def describe(self) -> dict[str, Any]:
        job = self._last_job
        age = None if self.last_frame_at is None else time.time() - self.last_frame_at
        return {
            "sensor": self.sensor, "state": self.state.value, "people": self.people(),
            "calibrated": self.tracker.calibration is not None, "source": self.source, "profile": self.profile,
            "frames_in": self.frames_in, "frames_processed": self.frames_processed,
            "frames_dropped": self.frames_dropped, "frames_rejected": self.frames_rejected,
            "frames_repaired": self.frames_repaired,
            "poses": self.poses, "fps": round(self.fps(), 2),
            "queue_depth": self.queue_depth(), "clients": self.hub.subscribers(self.sensor),
            "last_frame_age_s": None if age is None else round(age, 3),
            "stale": age is not None and age > STALE_AFTER_S,
            "capture": None if job is None else job.describe(),
        }
