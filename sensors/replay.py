"""``replay:SESSION.npz``: a ``movin simulate`` session file (docs/session-format.md) as a source.

Frames come at their recorded timestamps, once through (a sender or server loops by opening it
again; ``sensors.clock`` keeps the clock going forward across the restart). Recordings
(``.mcap``) are read by the server's recorder module, which sits above this package: ``movin
serve --source replay:REC.mcap``, ``movin send replay:REC.mcap`` and ``movin infer REC.mcap`` open
them there.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sensors.base import SensorFrame, SourceError, SourceStats

SESSION_KEYS = ("points", "frame_offsets", "timestamps")


class SessionSource:
    live = False

    def __init__(self, path: str | Path, name: str | None = None) -> None:
        path = Path(path)
        self.name = name or f"replay:{path}"
        if not path.is_file():
            raise SourceError(f"{self.name}: no such file {str(path)!r}")
        if path.suffix != ".npz":
            raise SourceError(f"{self.name}: only session files (.npz) are replayed here; a recording "
                              "(.mcap) plays with movin serve --source, movin send or movin infer")
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in SESSION_KEYS if k not in data.files]
                if missing:
                    raise SourceError(f"{self.name}: not a session file, missing keys {missing}")
                self._points = np.asarray(data["points"], dtype=np.float32)
                self._offsets = np.asarray(data["frame_offsets"], dtype=np.int64)
                self._stamps = np.asarray(data["timestamps"], dtype=np.float64)
                self.empty_frames = int(data["empty_frames"]) if "empty_frames" in data.files else 0
        except (OSError, ValueError) as e:
            if isinstance(e, SourceError):
                raise
            raise SourceError(f"{self.name}: cannot read it ({e})") from None
        n = len(self._offsets) - 1
        if (n < 1 or self._points.ndim != 2 or self._points.shape[1] != 3 or self._offsets[-1] != len(self._points)
                or len(self._stamps) != n):
            raise SourceError(f"{self.name}: inconsistent session file ({n} frames, points {self._points.shape}, "
                              f"{len(self._stamps)} timestamps)")
        gaps = np.diff(self._stamps)
        self.rate_hz = round(float(1.0 / np.median(gaps)), 3) if len(gaps) and np.median(gaps) > 0 else 20.0
        self.n_frames = n
        self.stats = SourceStats()

    def frames(self) -> Iterator[SensorFrame]:
        for i in range(self.n_frames):
            self.stats.packets += 1
            self.stats.frames += 1
            yield SensorFrame(self._points[self._offsets[i]:self._offsets[i + 1]], float(self._stamps[i]))

    def close(self) -> None:
        pass


def open(arg: str, name: str) -> SessionSource:  # noqa: A001 - the registry's entry point
    if not arg:
        raise SourceError(f"{name!r}: expected replay:SESSION.npz")
    return SessionSource(arg, name)
