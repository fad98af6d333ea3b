"""Timestamps on one monotonic clock, whatever the sensor's clock did.

Sensor clocks jump: a LiDAR that syncs to PTP or GPS mid-take steps from seconds-since-boot to
the epoch, a device that reboots starts again at zero, a 32-bit counter wraps, a bag made of two
recordings goes back or forward by hours, a file played in a loop starts over. Everything
downstream (the frame history, the pose stream's timestamps, recordings) wants time that only
goes forward at the sensor's pace, so ``ClockRepair`` re-bases the clock at each jump:

- a step that goes backwards or stands still is a jump;
- a file (no host clock): a step longer than ``period + tolerance_s`` is a jump;
- a live device (``host_clock`` given, the time frames arrive here): a step that disagrees with
  the time that passed on the host by more than ``tolerance_s`` is a jump (a real pause of the
  device shows on both clocks, so it is kept).

At a jump the frame is placed one step after the previous one (the host's elapsed time when
there is a host clock, else one nominal period) and every later frame keeps that offset, so the
steps between frames are the sensor's own everywhere except across the jump. Each jump is counted
in ``SourceStats.clock_jumps``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import numpy as np

from sensors.base import SensorFrame, Source, SourceStats, skip_malformed

DEFAULT_TOLERANCE_S = 1.0


class ClockRepair:
    """Maps one sensor's timestamps to a monotonic timeline (``repair(t) -> t'``)."""

    def __init__(self, rate_hz: float = 20.0, *, tolerance_s: float = DEFAULT_TOLERANCE_S,
                 host_clock: Callable[[], float] | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"ClockRepair: rate_hz must be > 0, got {rate_hz!r}")
        if not tolerance_s > 0:
            raise ValueError(f"ClockRepair: tolerance_s must be > 0, got {tolerance_s!r}")
        self.period = 1.0 / float(rate_hz)
        self.tolerance_s = float(tolerance_s)
        self.host_clock = host_clock
        self.jumps = 0
        self._offset = 0.0
        self._last_in: float | None = None
        self._last_out = 0.0
        self._last_host = 0.0

    def __call__(self, t: float) -> float:
        t = float(t)
        host = self.host_clock() if self.host_clock is not None else 0.0
        if self._last_in is None:
            if not math.isfinite(t):
                t, self.jumps = 0.0, self.jumps + 1
            self._last_in, self._last_out, self._last_host = t, t, host
            return t
        host_dt = host - self._last_host
        step = (host_dt if host_dt > 0 else self.period) if self.host_clock is not None else self.period
        if self._is_jump(t, host_dt):
            self.jumps += 1
            if not math.isfinite(t):  # no reading at all: continue on the repaired clock only
                self._last_out += step
                self._last_host = host
                self._last_in = self._last_out - self._offset
                return self._last_out
            self._offset = self._last_out + step - t
        out = t + self._offset
        self._last_in, self._last_out, self._last_host = t, out, host
        return out

    def _is_jump(self, t: float, host_dt: float) -> bool:
        if not math.isfinite(t):
            return True
        dt = t - self._last_in
        if dt <= 0:
            return True
        if self.host_clock is not None:
            return abs(dt - host_dt) > self.tolerance_s
        return dt > self.period + self.tolerance_s


class ClockRepairedSource:
    """A ``Source`` whose frames come out with repaired timestamps and clean points.

    Points leave as C-contiguous (N, 3) float32 with non-finite rows removed (organized clouds
    mark missing returns with NaN; the wire protocol refuses them). A frame whose points are not
    (N, 3) is counted as malformed and skipped. One ``ClockRepair`` spans every ``frames()`` call,
    so a file played again continues on the same clock.
    """

    def __init__(self, inner: Source, *, tolerance_s: float = DEFAULT_TOLERANCE_S,
                 host_clock: Callable[[], float] = time.monotonic) -> None:
        self.inner = inner
        self.repair = ClockRepair(inner.rate_hz or 20.0, tolerance_s=tolerance_s,
                                  host_clock=host_clock if inner.live else None)

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def live(self) -> bool:
        return self.inner.live

    @property
    def rate_hz(self) -> float:
        return self.inner.rate_hz

    @property
    def stats(self) -> SourceStats:
        return self.inner.stats

    def __getattr__(self, name: str):  # source-specific extras (empty_frames, topic, ...)
        return getattr(self.inner, name)

    def frames(self) -> Iterator[SensorFrame]:
        stats = self.inner.stats
        for frame in self.inner.frames():
            points = clean_points(frame.points)
            if points is None:
                skip_malformed(stats, f"frame points of shape {np.shape(frame.points)}, expected (N, 3)")
                continue
            before = self.repair.jumps
            timestamp = self.repair(frame.timestamp)
            stats.clock_jumps += self.repair.jumps - before
            yield SensorFrame(points, timestamp)

    def close(self) -> None:
        self.inner.close()


def clean_points(points) -> np.ndarray | None:
    """(N, 3) float32, finite rows only; None when the array is not (N, 3)."""
    try:
        p = np.asarray(points, dtype=np.float32)
    except (TypeError, ValueError):
        return None
    if p.ndim != 2 or p.shape[1] != 3:
        return None
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():
        p = p[finite]
    return np.ascontiguousarray(p)
