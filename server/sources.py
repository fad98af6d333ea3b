"""In-process ingest sources: frames fed to a session at the sensor's rate, without a socket.

``--source`` picks one:

- ``none``: no source; sensors connect over ``/ws/lidar/{sensor}``;
- ``sim:CLIP.bvh``: the virtual LiDAR (``sim``) plays a BVH clip in a loop after an empty-room
  prefix (what ``movin demo`` runs with the bundled clip);
- ``replay:SESSION.npz``: a ``movin simulate`` session file (docs/session-format.md) at its own
  frame timing, looped; ``replay:RECORDING.mcap``: a recording's raw frames (``server.recorder``),
  with the calibration recorded with them;
- any other SOURCE string of ``sensors`` (``ros:BAG``, ``pcd:FOLDER``, ``ouster:HOST``, ...; see
  docs/sensors.md): its frames, files at their own timing and looped, devices as they arrive.

A source with an empty-room prefix calibrates its sensor from it (ground and background) when the
sensor has no calibration yet, or always with ``auto_calibrate="always"`` (the demo). Frames carry
the wall-clock time they are emitted at as their timestamp, as a sensor driver would.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

RATE_HZ = 20.0
Frames = Iterator[tuple[float, np.ndarray]]  # (seconds until the next frame, (N, 3) sensor points)


class SourceError(ValueError):
    """A --source that cannot be opened; the message names it and why."""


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
        self.profile = profile  # the sim.profiles name of the frames' sensor, when known (calibration reads it)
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


def replay_npz(path: str | Path, *, loop: bool = True) -> tuple[Callable[[], Frames], int, str | None]:
    """Frames of a ``movin simulate`` session file at their recorded timing; (frames, empty_frames,
    the name of the sensor profile it was simulated with, None for a custom one)."""
    from sim.profiles import PROFILES, session_profile
    from sim.session_file import SessionFile, SessionFileError

    try:
        sf = SessionFile.load(path)
    except SessionFileError as e:
        raise SourceError(f"replay: {e}") from None
    n, stamps, empty = sf.n_frames, sf.timestamps, sf.empty_frames
    if n < 1:
        raise SourceError(f"replay {str(path)!r}: the session has no frames")
    frame_list = sf.frames()
    gaps = np.diff(stamps)
    period = float(np.median(gaps)) if len(gaps) else 1.0 / RATE_HZ
    durations = np.clip(np.append(gaps, period), 0.0, 1.0)

    def frames() -> Frames:
        while True:
            for i in range(n):
                yield float(durations[i]), frame_list[i]
            if not loop:
                return

    profile = session_profile(sf)
    return frames, empty, profile.name if PROFILES.get(profile.name) == profile else None  # a custom grid: None


SIM_EMPTY_FRAMES = 20  # one second of empty room before the clip: ground + background from it


def sim_frames(clip: str | Path, *, empty_frames: int = SIM_EMPTY_FRAMES) -> tuple[Callable[[], Frames], int]:
    """The virtual LiDAR (``sim.live.VirtualLidar``) playing ``clip`` (BVH) in a loop after
    ``empty_frames`` frames of the empty room."""
    try:
        from sim.live import VirtualLidar
    except ImportError as e:
        raise SourceError(f"sim:{clip}: the simulator is not available ({e})") from None
    try:
        lidar = VirtualLidar(clip, empty_frames=empty_frames, loop=True)
    except (OSError, ValueError) as e:
        raise SourceError(f"sim:{clip}: cannot play it ({e})") from None
    period = 1.0 / lidar.rate_hz

    def frames() -> Frames:
        for _, s_points in lidar.frames():
            yield period, s_points

    return frames, empty_frames


def make_source(spec: str, sensor: str, *, auto_calibrate: str = "if-needed") -> PacedSource | None:
    """``Settings.source`` -> a source for ``sensor``, or None for ``none``."""
    if spec == "none":
        return None
    kind, _, arg = spec.partition(":")
    if not arg:
        raise SourceError(f"--source {spec!r}: expected none, sim:CLIP.bvh, replay:FILE or a sensor "
                          "SOURCE (docs/sensors.md)")
    profile = None
    if kind == "sim":
        if not Path(arg).is_file():
            raise SourceError(f"--source {spec!r}: no such BVH file {arg!r}")
        frames, empty = sim_frames(arg)
        profile = "mlx"  # sim_frames plays the default sensor, the ML-X grid
    elif kind == "replay":
        if not Path(arg).is_file():
            raise SourceError(f"--source {spec!r}: no such file {arg!r}")
        if arg.endswith(".npz"):
            frames, empty, profile = replay_npz(arg)
        else:
            frames, empty, document = _replay_recording(arg)
            return PacedSource(sensor, spec, frames, empty_frames=empty, auto_calibrate=auto_calibrate,
                               calibration=document)
    else:
        frames, empty = sensor_frames(spec)
    return PacedSource(sensor, spec, frames, empty_frames=empty, auto_calibrate=auto_calibrate, profile=profile)


def sensor_frames(spec: str) -> tuple[Callable[[], Frames], int]:
    """A ``sensors`` SOURCE (opened now, so a bad one fails at start-up): files paced by their
    timestamps and opened again at their end (a loop), devices unpaced (duration 0: they pace
    themselves)."""
    from sensors import SourceError as SensorSourceError
    from sensors import open_source

    try:
        first = open_source(spec)
    except SensorSourceError as e:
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

    return frames, int(getattr(first, "empty_frames", 0) or 0)


def _replay_recording(path: str) -> tuple[Callable[[], Frames], int, dict | None]:
    """A recording's raw frames (``server.recorder.iter_recording_frames``) at their recorded
    timing, looped, and the calibration document in force at its first frame."""
    try:
        from server.recorder import RecordingError, iter_recording_frames, read_recording
    except ImportError:
        raise SourceError(f"replay {path!r}: only .npz session files can be replayed by this build") from None
    try:
        document = read_recording(path, points=False).calibration
        first = next(iter(iter_recording_frames(path)), None)
    except (RecordingError, OSError, ValueError) as e:
        raise SourceError(f"replay {path!r}: {e}") from None
    if first is None:
        raise SourceError(f"replay {path!r}: the recording holds no LiDAR frames")

    def frames() -> Frames:
        while True:
            items = iter(iter_recording_frames(path))
            previous = next(items)
            for item in items:
                yield float(np.clip(item[0] - previous[0], 0.0, 1.0)), previous[1]
                previous = item
            yield 1.0 / RATE_HZ, previous[1]

    return frames, 0, document
