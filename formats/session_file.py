"""The session file (``.npz``, docs/session-format.md): its writer and its one reader, side by side.

``SessionFile.load(path)`` (or ``SessionFile(arrays)`` for what ``sim.session.simulate_session``
returns) checks the layout once; every reader (``movin infer``, ``movin evaluate``, ``movin bench``,
``movin calibrate`` / ``segment``, the replay source, the preview) then takes the frames from
``frames()`` and the optional keys from the properties, and none re-checks them. ``save`` writes
an uncompressed ``.npz`` that loads with ``np.load`` and no pickle.

Required: ``points`` (P, 3) float sensor frame and ``frame_offsets`` (F+1,) int, from 0, never
decreasing, ending at P. Checked when present: ``timestamps`` (F,), ``foreground`` (P,),
``empty_frames`` (0..F), ``T_world_sensor`` (4, 4), ``sensor`` (a ``SensorSpec`` JSON string),
``person`` (P,) integers 0..``people`` (several performers: ``sim.people``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from model.sensor import SensorSpec

REQUIRED = ("points", "frame_offsets")


class SessionFileError(ValueError):
    """A session file that cannot be used; the message names the file and what is wrong."""


class SessionFile:
    """A validated session: its arrays, read-only views of its frames, its optional parts."""

    def __init__(self, arrays: Mapping[str, np.ndarray], path: str | os.PathLike[str] | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.arrays = dict(arrays)
        where = f"session {str(self.path)!r}" if self.path is not None else "session"
        missing = [k for k in REQUIRED if k not in self.arrays]
        if missing:
            raise SessionFileError(f"{where} is missing keys {missing} (not a session file)")
        points = np.asarray(self.arrays["points"])
        offsets = np.asarray(self.arrays["frame_offsets"])
        if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.floating):
            raise SessionFileError(f"{where}: 'points' is {points.dtype} {points.shape}, expected float (P, 3)")
        if offsets.ndim != 1 or len(offsets) < 1 or not np.issubdtype(offsets.dtype, np.integer) \
                or offsets[0] != 0 or offsets[-1] != len(points) or (np.diff(offsets) < 0).any():
            raise SessionFileError(f"{where}: 'frame_offsets' (shape {offsets.shape}) does not index the "
                                   f"{len(points)} points (from 0, never decreasing, ending at P)")
        self.points = points.astype(np.float32, copy=False)  # (P, 3) sensor frame
        self.offsets = offsets.astype(np.int64, copy=False)  # (F+1,)
        F, P = self.n_frames, len(points)
        for key, shape in (("timestamps", (F,)), ("foreground", (P,)), ("T_world_sensor", (4, 4)), ("person", (P,))):
            if key in self.arrays and np.shape(self.arrays[key]) != shape:
                raise SessionFileError(f"{where}: {key!r} has shape {np.shape(self.arrays[key])}, expected {shape}")
        if "empty_frames" in self.arrays:
            e = self.arrays["empty_frames"]
            if np.ndim(e) != 0 or not np.issubdtype(np.asarray(e).dtype, np.integer) or not 0 <= int(e) <= F:
                raise SessionFileError(f"{where}: 'empty_frames' is {np.asarray(e).tolist()!r}, "
                                       f"expected an integer in 0..{F}")
        if "person" in self.arrays:
            person = np.asarray(self.arrays["person"])
            n = int(self.arrays["people"]) if "people" in self.arrays else 0
            if not np.issubdtype(person.dtype, np.integer) or (len(person) and not (0 <= person.min() and
                                                                                    person.max() <= n)):
                raise SessionFileError(f"{where}: 'person' must hold integers 0..{n} (the 'people' count)")
        self.sensor: SensorSpec | None = None
        if "sensor" in self.arrays:
            try:
                self.sensor = SensorSpec.from_json(str(self.arrays["sensor"]))
            except (TypeError, ValueError, KeyError) as e:
                raise SessionFileError(f"{where}: 'sensor' is not a sensor description: {e}") from None

    # --- reading and writing ----------------------------------------------------------------------

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SessionFile:
        path = Path(path)
        if not path.is_file():
            raise SessionFileError(f"cannot read session {str(path)!r}: no such file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (OSError, ValueError, EOFError) as e:
            raise SessionFileError(f"cannot read session {str(path)!r}: {e}") from None
        return cls(arrays, path)

    def save(self, path: str | os.PathLike[str]) -> Path:
        path = Path(path)
        np.savez(path, **self.arrays)
        return path

    # --- contents -----------------------------------------------------------------------------------

    @property
    def n_frames(self) -> int:
        return len(self.offsets) - 1

    def frame_slice(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))

    def frame(self, i: int) -> np.ndarray:
        """(N, 3) float32 sensor points of frame i (a view)."""
        return self.points[self.frame_slice(i)]

    def frames(self) -> list[np.ndarray]:
        """Every frame's (N, 3) float32 sensor points, in order (views)."""
        return [self.frame(i) for i in range(self.n_frames)]

    @property
    def timestamps(self) -> np.ndarray:
        """(F,) seconds; frame k / rate when the file has none."""
        if "timestamps" in self.arrays:
            return np.asarray(self.arrays["timestamps"], dtype=np.float64)
        rate = self.sensor.rate_hz if self.sensor is not None else 20.0
        return np.arange(self.n_frames, dtype=np.float64) / rate

    @property
    def empty_frames(self) -> int:
        """Leading frames of the empty room (0 when the file does not say)."""
        return int(self.arrays["empty_frames"]) if "empty_frames" in self.arrays else 0

    @property
    def people(self) -> int:
        """Performers in the session: 1 unless ``sim.people`` made it with more."""
        return int(self.arrays["people"]) if "people" in self.arrays else 1

    @property
    def foreground(self) -> np.ndarray | None:
        """(P,) bool ground truth person mask (simulated sessions), or None."""
        return np.asarray(self.arrays["foreground"], dtype=bool) if "foreground" in self.arrays else None

    @property
    def T_world_sensor(self) -> np.ndarray | None:
        """(4, 4) the simulated sensor's true pose in the clip's world, or None."""
        return np.asarray(self.arrays["T_world_sensor"], dtype=np.float64) if "T_world_sensor" in self.arrays \
            else None

    def __contains__(self, key: str) -> bool:
        return key in self.arrays

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]
