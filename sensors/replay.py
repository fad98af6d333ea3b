"""``replay:FILE``: a ``movin simulate`` session file (``.npz``) or a MOVIN recording (``.mcap``).

Frames come at their recorded timestamps, once through (a sender or server loops by opening it
again; ``sensors.clock`` keeps the clock going forward across the restart). Both carry what a
session needs besides the points: a session file its empty-room prefix (``empty_frames``) and the
sensor profile it was simulated with (``profile``); a recording the calibration document in force
at its first frame (``calibration``), so a take can be solved again as it was live, and the
profile that calibration was made for.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats

RECORDING_RATE_HZ = 20.0  # a recording's nominal rate (its frames keep their own timestamps)


class SessionSource:
    """A session file's frames (``formats.session_file.SessionFile``, the one reader)."""

    live = False
    calibration = None

    def __init__(self, path: str | Path, name: str | None = None) -> None:
        from formats.profiles import PROFILES, session_profile
        from formats.session_file import SessionFile, SessionFileError

        path = Path(path)
        self.name = name or f"replay:{path}"
        try:
            self.session = SessionFile.load(path)
        except SessionFileError as e:
            raise SourceError(f"{self.name}: {e}") from None
        if self.session.n_frames < 1:
            raise SourceError(f"{self.name}: the session has no frames")
        self._stamps = self.session.timestamps
        gaps = np.diff(self._stamps)
        self.rate_hz = round(float(1.0 / np.median(gaps)), 3) if len(gaps) and np.median(gaps) > 0 else 20.0
        self.n_frames = self.session.n_frames
        self.empty_frames = self.session.empty_frames
        profile = session_profile(self.session)
        self.profile = profile.name if PROFILES.get(profile.name) == profile else None  # a custom grid: None
        self.stats = SourceStats()

    def frames(self) -> Iterator[SensorFrame]:
        for i in range(self.n_frames):
            self.stats.packets += 1
            self.stats.frames += 1
            yield SensorFrame(self.session.frame(i), float(self._stamps[i]))

    def close(self) -> None:
        pass


class RecordingSource:
    """A recording's raw frames (``formats.recording``) and the calibration recorded with them."""

    live = False
    rate_hz = RECORDING_RATE_HZ
    empty_frames = 0

    def __init__(self, path: str | Path, name: str | None = None) -> None:
        from formats.recording import RecordingError, iter_recording_frames, read_recording

        self.path = Path(path)
        self.name = name or f"replay:{path}"
        if not self.path.is_file():
            raise SourceError(f"{self.name}: no such file {str(path)!r}")
        self._iter = iter_recording_frames
        try:
            rec = read_recording(self.path, points=False)
            first = next(iter(iter_recording_frames(self.path)), None)
        except (RecordingError, OSError, ValueError) as e:
            raise SourceError(f"{self.name}: {e}") from None
        if first is None:
            raise SourceError(f"{self.name}: the recording holds no LiDAR frames")
        self.calibration: dict | None = rec.calibration  # the document in force at the first frame
        self.profile: str | None = rec.meta.get("sensor_profile") or None
        self.stats = SourceStats()

    def frames(self) -> Iterator[SensorFrame]:
        for timestamp, points in self._iter(self.path):
            self.stats.packets += 1
            self.stats.frames += 1
            yield SensorFrame(points, float(timestamp))

    def close(self) -> None:
        pass


def open(arg: str, name: str) -> SessionSource | RecordingSource:  # noqa: A001 - the registry's entry point
    if arg.endswith(".mcap"):
        return RecordingSource(arg, name)
    if arg.endswith(".npz"):
        return SessionSource(arg, name)
    raise SourceError(f"{name!r}: expected replay:SESSION.npz or replay:RECORDING.mcap")
