"""A source into a session: a ``sensors`` source's frames fed to one sensor's session, paced, without a socket.

``--source`` picks one (``formats.sources.parse_source``, the one parser): ``none`` (no source;
sensors connect over ``/ws/lidar/{sensor}``) or any SOURCE of ``sensors`` (``sim:CLIP.bvh``, what
``movin demo`` runs with the bundled clip; ``replay:SESSION.npz`` or ``replay:RECORDING.mcap``;
``ros:BAG``, ``pcd:FOLDER``, ``ouster:HOST``, ...; docs/sensors.md). Files play at their recorded
timing and are opened again at their end (a loop); devices are fed as their frames arrive.

What the source says besides its frames goes to the session: its sensor profile (calibration
reads the scan pattern from it), and a recording's own calibration, which the session uses for the
take instead of the sensor's stored one. A source with an empty-room prefix calibrates its sensor
from it (ground and background) when the sensor has no calibration yet, or always with
``auto_calibrate="always"`` (the demo). Frames carry the wall-clock time they are emitted at as
their timestamp, as a sensor driver would.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from formats.sources import NONE, SourceError

log = logging.getLogger(__name__)

RATE_HZ = 20.0
Frames = Iterator[tuple[float, np.ndarray]]  # (seconds until the next frame, (N, 3) sensor points)

class PacedSource:
    """Feeds ``frames()`` to a session on a thread, paced by each frame's duration."""

    def __init__(self, sensor: str, name: str, frames: Callable[[], Frames], *, empty_frames: int = 0,
                 auto_calibrate: str = "if-needed", calibration: dict | None = None,
                 profile: str | None = None) -> None:
        if auto_calibrate not in ("if-needed", "always", "never"):
            raise ValueError(f"auto_calibrate must be if-needed, always or never, got {auto_calibrate!r}")
        self.sensor = sensor
        self.name = name
        self.empty_frames = int(empty_frames)
        self.auto_calibrate = auto_calibrate
        self.calibration = calibration  # a calibration document that came with the frames (a recording's)
        self.profile = profile  # the formats.profiles name of the frames' sensor, when known (calibration reads it)
        self._frames = frames
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.late = 0  # frames emitted more than one frame period behind schedule
        self.error: str | None = None

    def start(self, session: Any) -> None:
        session.source = self.name
        session.profile = self.profile
        wants = self.auto_calibrate == "always" or (
            self.auto_calibrate == "if-needed" and session.calibration is None)
        if self.calibration is not None and self.auto_calibrate != "never":
            # The recording's own calibration: re-solving a take uses what the live session used.
            # Applied to the session only; the sensor's stored calibration is left alone.
            session.set_calibration(session.calibrator.from_document(self.sensor, self.calibration))
            log.info("source %s: using the calibration recorded with the frames", self.name)
        elif self.empty_frames > 0 and wants:
            session.start_capture(self.empty_frames, ground=True, background=True)
            log.info("source %s: calibrating %s from %d empty-room frames", self.name, self.sensor,
                     self.empty_frames)
        self._thread = threading.Thread(target=self._run, args=(session,), name=f"source-{self.sensor}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self, session: Any) -> None:
        try:
            due = time.perf_counter()
            for duration, s_points in self._frames():
                now = time.perf_counter()
                if due - now > 0 and self._stop.wait(due - now):
                    return
                if self._stop.is_set():
                    return
                now = time.perf_counter()
                if now - due > duration > 0:  # stalled (suspend, debugger): restart the clock, no burst
                    self.late += 1
                    due = now
                session.submit(time.time(), s_points)
                self.sent += 1
                due += duration
        except Exception as e:  # noqa: BLE001 - logged; the server keeps serving other sensors
            self.error = str(e)
            log.exception("source %s stopped", self.name)


def make_source(spec: str, sensor: str, *, auto_calibrate: str = "if-needed") -> PacedSource | None:
    """``Settings.source`` -> a source for ``sensor``, or None for ``none``. The SOURCE is opened
    now, so a bad one fails at start-up (``SourceError``, naming it)."""
    if spec == NONE:
        return None
    from sensors import open_source

    try:
        first = open_source(spec)  # formats.sources.parse_source reads it
    except SourceError as e:
        raise SourceError(f"--source {e}") from None

    def frames() -> Frames:
        source = first
        while True:
            previous = None
            for frame in source.frames():
                if source.live:
                    yield 0.0, frame.points
                    continue
                if previous is not None:
                    yield float(np.clip(frame.timestamp - previous[0], 0.0, 1.0)), previous[1]
                previous = (frame.timestamp, frame.points)
            source.close()
            if previous is not None:
                yield 1.0 / (source.rate_hz or RATE_HZ), previous[1]
            if source.live or previous is None:  # a device that stopped, or a file with no frame
                log.warning("source %s ended (%s)", spec, source.stats)
                return
            source = open_source(spec)

    return PacedSource(sensor, spec, frames, empty_frames=int(getattr(first, "empty_frames", 0) or 0),
                       auto_calibrate=auto_calibrate, calibration=getattr(first, "calibration", None),
                       profile=getattr(first, "profile", None))
