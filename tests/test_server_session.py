"""server.session: the guarded state machine, drop-oldest queue, capture jobs, tracking/lost.

The sessions run a real ``tracker.LiveTracker`` with the fake estimator and a stand-in segmenter
that finds the person (or not), blocks or fails on command.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from server_doubles import FakeEstimator, wait_until

from calibration.segment import PeopleSegmentation, Segmentation
from server.hub import Hub
from server.metrics import Metrics, labels
from server.session import InvalidTransition, Phase, Session, SessionBusy, SessionState, StateMachine
from tracker import LiveTracker

S = SessionState


def test_allowed_transitions_follow_the_documented_cycle():
    m = StateMachine("x")
    assert m.state == Phase.UNCALIBRATED
    m.to(Phase.CALIBRATING)
    m.to(Phase.ACTIVE)
    m.to(Phase.CALIBRATING)
    m.to(Phase.ACTIVE)
    m.to(Phase.UNCALIBRATED)
    m.to(Phase.ACTIVE)  # a stored or PUT calibration


@pytest.mark.parametrize("path", [(Phase.ACTIVE, Phase.ACTIVE), (Phase.CALIBRATING, Phase.CALIBRATING)])
def test_bad_transition_raises_naming_both_states(path):
    m = StateMachine("lidar7")
    with pytest.raises(InvalidTransition) as err:
        for state in path:
            m.to(state)
    message = str(err.value)
    assert "lidar7" in message and f"to {path[-1].value!r}" in message


def test_expect_guards_against_a_race():
    m = StateMachine("x", Phase.ACTIVE)
    with pytest.raises(InvalidTransition, match="expected state"):
        m.to(Phase.UNCALIBRATED, expect=Phase.CALIBRATING)


class _Scene:
    """A stand-in segmenter (and its factory): the person found or not, a call blocked or failing."""

    def __init__(self) -> None:
        self.found = True
        self.fail_on: set[int] = set()
        self.calls = 0
        self.release = threading.Event()
        self.release.set()
        self.entered = threading.Event()

    def __call__(self, calibration) -> _Scene:
        return self

    def apply(self, s_points):
        self.entered.set()
        self.release.wait(5)
        self.calls += 1
        if self.calls in self.fail_on:
            raise RuntimeError("boom")
        n = len(s_points)
        return Segmentation(s_points, np.zeros(n, bool), np.zeros((256, 3), np.float32), np.full(256, self.found),
                            self.found, "ok" if self.found else "no person")

    def segment(self, s_points, priors=()):
        return PeopleSegmentation.of(self.apply(s_points))


class _Calibrator:
    def __init__(self, fail: str | None = None) -> None:
        self.fail = fail
        self.fits: list[int] = []

    def fit(self, sensor, frames, *, base, ground, background, **params):
        if self.fail:
            raise ValueError(self.fail)
        self.fits.append(len(frames))
        return {"ground": ground, "background": background, "frames": len(frames)}


class _Collect:
    def __init__(self) -> None:
        self.results = []
        self.event = threading.Event()

    def offer(self, result) -> None:
        self.results.append(result)
        self.event.set()


def _session(scene=None, calibrator=None, lost_after=3, **kw) -> tuple[Session, _Collect, Metrics]:
    hub, metrics, out = Hub(), Metrics(), _Collect()
    hub.subscribe("x", out)
    tracker = LiveTracker(FakeEstimator(), segmenter_factory=scene or _Scene(), lost_after=lost_after)
    s = Session("x", hub=hub, metrics=metrics, tracker=tracker, calibrator=calibrator or _Calibrator(), **kw)
    s.start()
    return s, out, metrics


def _wait(predicate, timeout=3.0):
    return wait_until(predicate, timeout, step=0.005)


def _pts(n=5):
    return np.ones((n, 3), np.float32)


def test_queue_drops_the_oldest_frame_and_counts_it():
    pipe = _Scene()
    pipe.release.clear()  # the worker blocks on the first frame
    s, out, metrics = _session(pipe, queue_size=2, calibration={"c": 1})
    try:
        s.submit(0.0, _pts())
        assert pipe.entered.wait(2)
        for i in range(1, 6):
            s.submit(float(i), _pts())
        # frame 0 is in the worker; 1..5 competed for 2 slots: 1, 2, 3 dropped, 4 and 5 kept
        pipe.release.set()
        assert _wait(lambda: len(out.results) == 3)
        assert [r.seq for r in out.results] == [0, 4, 5]
        assert s.frames_dropped == 3
        assert metrics.counter("movin_frames_dropped_total", labels(sensor="x", reason="queue")) == 3
    finally:
        s.stop()


def test_timestamp_is_echoed_and_arrays_are_read_only():
    s, out, _ = _session(calibration={"c": 1})
    try:
        s.submit(123.25, _pts())
        assert out.event.wait(2)
        r = out.results[0]
        assert r.timestamp == 123.25 and r.seq == 0 and r.state == "tracking"
        assert set(r.latency_ms) >= {"queue", "segment", "total"}
        with pytest.raises(ValueError):
            r.s_points[0, 0] = 5.0
    finally:
        s.stop()


def test_the_tracker_runs_on_the_worker_thread_not_the_caller():
    s, out, _ = _session(calibration={"c": 1})
    try:
        s.submit(0.0, _pts())
        assert out.event.wait(2)
        assert s.tracker.estimator.threads == {"session-x"}
        assert out.results[0].pose is not None and out.results[0].calibration == {"c": 1}
    finally:
        s.stop()


def test_a_failing_frame_is_counted_and_the_session_goes_on():
    pipe = _Scene()
    pipe.fail_on = {1}
    s, out, metrics = _session(pipe, calibration={"c": 1})
    try:
        s.submit(0.0, _pts())
        s.submit(1.0, _pts())
        assert _wait(lambda: len(out.results) == 1)
        assert out.results[0].seq == 1
        assert metrics.counter("movin_pipeline_errors_total", labels(sensor="x")) == 1
    finally:
        s.stop()


def test_lost_after_consecutive_misses_then_tracking_again():
    pipe = _Scene()
    s, out, _ = _session(pipe, calibration={"c": 1}, lost_after=2)
    try:
        states = []
        for found in (True, False, False, False, True):
            pipe.found = found
            n = len(out.results)
            s.submit(0.0, _pts())
            assert _wait(lambda n=n: len(out.results) == n + 1)
            states.append(out.results[-1].state)
        assert states == ["tracking", "tracking", "lost", "lost", "tracking"]
        poses = [r.pose is not None for r in out.results]
        assert poses == [True, True, True, False, True]  # the 2nd miss still coasts, then lost
        assert s.tracker.estimator.resets == 2  # the first step, and the next person's fresh history
    finally:
        s.stop()


def test_capture_job_collects_frames_fits_and_returns_to_tracking():
    cal = _Calibrator()
    s, out, _ = _session(calibrator=cal, queue_size=10)
    try:
        job = s.start_capture(4, ground=True, background=True)
        assert s.state == S.CALIBRATING
        with pytest.raises(SessionBusy, match="already"):
            s.start_capture(4, ground=True, background=True)
        for i in range(6):
            s.submit(float(i), _pts())
        assert job.done.wait(3)
        assert job.status == "done" and cal.fits == [4]
        assert s.state == S.TRACKING and s.calibration["frames"] == 4
    finally:
        s.stop()


def test_failed_capture_reports_why_and_goes_back():
    s, _, _ = _session(calibrator=_Calibrator(fail="no floor in view: planes seen: none"), queue_size=10)
    try:
        job = s.start_capture(2, ground=True, background=False)
        s.submit(0.0, _pts())
        s.submit(1.0, _pts())
        assert job.done.wait(3)
        assert job.status == "failed" and "no floor in view" in job.error
        assert s.state == S.UNCALIBRATED
    finally:
        s.stop()


def test_capture_without_frames_times_out():
    s, _, _ = _session(capture_timeout_s=0.2)
    try:
        job = s.start_capture(5, ground=True, background=True)
        assert job.done.wait(3)
        assert job.status == "failed" and "no frames" in job.error and "0 of 5" in job.error
        assert s.state == S.UNCALIBRATED
    finally:
        s.stop()


def test_background_capture_needs_a_ground_first():
    s, _, _ = _session()
    try:
        with pytest.raises(SessionBusy, match="ground"):
            s.start_capture(5, ground=False, background=True)
    finally:
        s.stop()


def test_set_calibration_refused_while_capturing_and_reset_goes_uncalibrated():
    s, _, _ = _session(calibration={"c": 1})
    try:
        s.start_capture(50, ground=True, background=False)
        with pytest.raises(SessionBusy, match="capture"):
            s.set_calibration(None)
    finally:
        s.stop()
    s2, _, _ = _session(calibration={"c": 1})
    try:
        s2.set_calibration(None)
        assert s2.state == S.UNCALIBRATED
    finally:
        s2.stop()
