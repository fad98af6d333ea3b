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


class SourceError(ValueError):
    """A SOURCE that cannot be opened; the message names it and why (a missing extra included)."""


class MissingExtra(SourceError):
    """The vendor library a source needs is not installed; the message names the pip extra."""

    def __init__(self, source: str, module: str, extra: str) -> None:
        super().__init__(f"{source}: needs the Python package {module!r}, which is not installed; "
                         f"install it with: pip install -e \".[{extra}]\" (or \".[sensors]\" for all)")
        self.module = module
        self.extra = extra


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
