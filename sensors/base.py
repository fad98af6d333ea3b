"""What every sensor source gives: frames of points in the sensor's own frame, with a timestamp.

A source is opened from a ``SOURCE`` string (``sensors.open_source``) and yields ``SensorFrame``
objects. Points are (N, 3) float32 in metres in the sensor frame (x forward, y left, z up, ROS REP
103); ``timestamp`` is seconds on one clock per source (the device's, or the file's, monotonic
within a take; ``sensors`` repairs jumps before frames leave it). A malformed packet or message is
counted in ``SourceStats.malformed`` and skipped, never raised.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

MAX_NOTES = 5  # malformed reasons kept in SourceStats.notes


@dataclass(frozen=True)
class SensorFrame:
    points: np.ndarray  # (N, 3) float32, sensor frame, metres
    timestamp: float  # seconds


@dataclass
class SourceStats:
    frames: int = 0  # frames yielded
    packets: int = 0  # packets or messages read
    malformed: int = 0  # packets or messages skipped as malformed
    dropped: int = 0  # frames dropped (incomplete, late, over a limit)
    clock_jumps: int = 0  # timestamp jumps repaired
    notes: list[str] = field(default_factory=list)  # the first few malformed reasons, for the log


@runtime_checkable
class Source(Protocol):
    """An opened source. ``frames()`` yields until the file ends (files) or ``close()`` (live)."""

    name: str  # the SOURCE string it was opened from
    live: bool  # a device (paced by itself) rather than a file (paced by its timestamps)
    rate_hz: float  # nominal frame rate
    stats: SourceStats

    def frames(self) -> Iterator[SensorFrame]: ...

    def close(self) -> None: ...


def skip_malformed(stats: SourceStats, reason: str) -> None:
    """Count one malformed packet or message; keep the first few reasons for the log."""
    stats.malformed += 1
    if len(stats.notes) < MAX_NOTES:
        stats.notes.append(reason)
