"""Clock repair: jumps in a sensor's timestamps (back, forward, NaN, a file played again) leave one
monotonic timeline with the sensor's own steps everywhere else; a real pause of a device is kept."""

from __future__ import annotations

import numpy as np
import pytest

from sensors.base import SensorFrame, SourceStats
from sensors.clock import ClockRepair, ClockRepairedSource


class HostClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_steady_clock_is_untouched():
    repair = ClockRepair(20.0)
    stamps = 5.0 + np.arange(50) * 0.05
    assert [repair(t) for t in stamps] == pytest.approx(stamps)
    assert repair.jumps == 0


def test_file_jumps_back_and_forward_are_rebased():
    repair = ClockRepair(20.0, tolerance_s=1.0)
    # 3 frames, then the device reboots (back to 0), then PTP lock (to the epoch), then a duplicate
    stamps = [10.0, 10.05, 10.1, 0.0, 0.05, 1.7e9, 1.7e9 + 0.05, 1.7e9 + 0.05, 1.7e9 + 0.1]
    out = [repair(t) for t in stamps]
    assert out == pytest.approx([10.0, 10.05, 10.1, 10.15, 10.2, 10.25, 10.3, 10.35, 10.4])
    assert repair.jumps == 3
    assert np.all(np.diff(out) > 0)


def test_a_file_gap_within_the_tolerance_is_kept():
    repair = ClockRepair(20.0, tolerance_s=1.0)
    out = [repair(t) for t in (1.0, 1.05, 1.9, 1.95)]  # a 0.85 s gap: frames lost, not a jump
    assert out == pytest.approx([1.0, 1.05, 1.9, 1.95]) and repair.jumps == 0


def test_live_device_judged_against_the_host_clock():
    host = HostClock()
    repair = ClockRepair(20.0, tolerance_s=0.5, host_clock=host)
    out = []
    for k in range(3):
        out.append(repair(1000.0 + 0.05 * k))
        host.now += 0.05
    host.now += 5.0  # the device really paused for 5 s: both clocks agree, kept
    out.append(repair(1000.1 + 5.05))
    host.now += 0.05
    out.append(repair(3.0))  # it rebooted: its clock says -1002 s, the host 0.05 s
    host.now += 0.05
    out.append(repair(3.05))
    assert out == pytest.approx([1000.0, 1000.05, 1000.1, 1005.15, 1005.2, 1005.25])
    assert repair.jumps == 1


def test_nan_timestamps_continue_on_the_repaired_clock():
    repair = ClockRepair(20.0)
    out = [repair(t) for t in (2.0, float("nan"), 2.1, 2.15)]
    assert out == pytest.approx([2.0, 2.05, 2.1, 2.15]) and repair.jumps == 1


def test_bad_parameters_are_named():
    with pytest.raises(ValueError, match="rate_hz must be > 0, got 0"):
        ClockRepair(0)
    with pytest.raises(ValueError, match="tolerance_s must be > 0"):
        ClockRepair(20, tolerance_s=0)


class FileSource:
    """A file of three frames; each frames() call starts over, as a looped file does."""

    live = False
    rate_hz = 20.0
    name = "test:file"

    def __init__(self) -> None:
        self.stats = SourceStats()

    def frames(self):
        yield SensorFrame(np.array([[1.0, 0.0, 0.0]], np.float64), 0.0)
        yield SensorFrame(np.array([[1.0, np.nan, 0.0], [2.0, 0.0, 0.0]]), 0.05)
        yield SensorFrame(np.zeros((4, 2)), 0.1)  # not (N, 3): malformed
        yield SensorFrame(np.zeros((0, 3)), 0.15)

    def close(self) -> None:
        pass


def test_repaired_source_cleans_points_and_keeps_the_clock_across_a_replay():
    source = ClockRepairedSource(FileSource())
    first, second = list(source.frames()), list(source.frames())
    stamps = [f.timestamp for f in first + second]
    assert stamps == pytest.approx([0.0, 0.05, 0.15, 0.2, 0.25, 0.35])
    assert source.stats.clock_jumps == 1 and source.stats.malformed == 2
    assert first[1].points.dtype == np.float32 and first[1].points.tolist() == [[2.0, 0.0, 0.0]]
    assert first[2].points.shape == (0, 3)
    assert source.name == "test:file" and source.rate_hz == 20.0 and not source.live
