"""tracker.LiveTracker: the real segmenter on a synthetic room, a fake estimator; the lost/found rule."""

from __future__ import annotations

import numpy as np
import pytest
from server_doubles import FakeEstimator, scene

from calibration.calibrator import Calibrator
from calibration.segment import Segmenter
from model.smoothing import PoseSmoother
from tracker import Estimator, LiveTracker, PoseFilter, build_tracker


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    sc = scene()
    calibration = Calibrator(tmp_path_factory.mktemp("cal")).fit("x", sc.empty[:8], ground=True, background=True)
    return sc, calibration


def test_person_frames_give_poses_with_per_stage_latency_and_the_calibration(calibrated):
    sc, calibration = calibrated
    est = FakeEstimator()
    tracker = LiveTracker(est)
    first = tracker.step(sc.people[0], 1.5)
    assert first.w_points is None and first.state == "uncalibrated" and first.calibration is None
    tracker.set_calibration(calibration)
    out = tracker.step(sc.people[0], 2.0)
    assert out.found and out.pose is not None and set(out.latency_ms) == {"segment", "model"}
    assert out.timestamp == 2.0 and out.state == "tracking" and out.calibration is calibration
    assert out.w_points.shape == sc.people[0].shape and out.foreground.sum() > 50
    # the person stands on the floor 2.5-3.5 m in front of the sensor
    person = out.w_points[out.foreground]
    assert person[:, 1].min() < 0.2 and 2.0 < np.median(person[:, 2]) < 4.0
    assert est.resets == 1  # the new calibration reset the history before the first step


def test_the_smoother_runs_between_model_and_ik_and_resets_with_the_tracker(calibrated):
    class Recording(FakeEstimator):
        def step(self, sampled, valid):
            self.last = super().step(sampled, valid)
            return self.last

    sc, calibration = calibrated
    est = Recording()
    tracker = LiveTracker(est, smoother=PoseSmoother(est.skeleton), calibration=calibration)
    first = tracker.step(sc.people[0], 0.0)
    assert set(first.latency_ms) == {"segment", "model", "smooth"}
    np.testing.assert_allclose(first.pose.root_position, est.last.root_position)  # first frame: as is
    second = tracker.step(sc.people[8], 0.05)
    # the fake pose jumps to the new centroid; the smoothed root follows part of the way
    moved = np.linalg.norm(second.pose.root_position - first.pose.root_position)
    assert 0 < moved < np.linalg.norm(est.last.root_position - first.pose.root_position)
    tracker.reset()
    third = tracker.step(sc.people[16], 0.1)
    np.testing.assert_allclose(third.pose.root_position, est.last.root_position)  # reset: as is again


def test_estimate_false_segments_only_and_counts_nothing(calibrated):
    sc, calibration = calibrated
    est = FakeEstimator()
    tracker = LiveTracker(est, calibration=calibration, lost_after=1)
    out = tracker.step(sc.empty[0], 0.0, estimate=False)
    assert out.pose is None and out.w_points is not None and est.steps == 0
    assert not tracker.lost and tracker.misses == 0


def test_coasts_through_a_dropout_loses_the_person_and_finds_them_again(calibrated):
    """A short dropout coasts, the `lost_after`-th miss still coasts and then loses the person (a
    reset, no poses) until they are found again; before the first person there is nothing to coast on."""
    sc, calibration = calibrated
    segmenter = Segmenter(calibration)
    pattern = "mPPPmmPmmmmmP"  # P: the person in view, m: missed
    segs = [segmenter.apply(sc.people[k] if c == "P" else sc.empty[0]) for k, c in enumerate(pattern)]
    assert [s.found for s in segs] == [c == "P" for c in pattern]
    est = FakeEstimator()
    tracker = LiveTracker(est, lost_after=3)
    poses, states = [], []
    for seg in segs:
        poses.append(tracker.track(seg))
        states.append("L" if tracker.lost else "T")
    assert "".join("-" if p is None else "x" for p in poses) == "-xxxxxxxxx--x"
    assert "".join(states) == "TTTTTTTTTLLLT"
    assert est.steps == 10 and est.resets == 2  # the first step and the one after the loss start afresh


def test_step_and_track_make_the_same_poses(calibrated):
    """`movin evaluate` segments once and calls `track`; the others call `step`: the same rule."""
    sc, calibration = calibrated
    frames = [sc.people[k] if k % 4 else sc.empty[k] for k in range(12)]
    a = LiveTracker(FakeEstimator(), calibration=calibration, lost_after=2)
    stepped = [r.pose for r in a.run(frames)]
    segmenter = Segmenter(calibration)
    b = LiveTracker(FakeEstimator(), lost_after=2)
    tracked = [b.track(segmenter.apply(f)) for f in frames]
    assert [p is None for p in stepped] == [p is None for p in tracked]
    for p, q in zip(stepped, tracked):
        if p is not None:
            np.testing.assert_allclose(p.positions, q.positions)


def test_a_new_calibration_clears_the_loss(calibrated):
    sc, calibration = calibrated
    tracker = LiveTracker(FakeEstimator(), calibration=calibration, lost_after=1)
    tracker.step(sc.people[0], 0.0)
    tracker.step(sc.empty[0], 0.05)
    assert tracker.lost
    tracker.set_calibration(calibration)
    out = tracker.step(sc.empty[0], 0.1)
    assert out.pose is None and tracker.lost  # a fresh start: nothing to coast on, the miss counts again
    assert tracker.step(sc.people[1], 0.15).state == "tracking"


def test_run_paces_frames_on_an_injected_clock(calibrated):
    sc, calibration = calibrated
    now = [0.0]
    waits = []

    def sleep(s):
        waits.append(round(s, 6))
        now[0] += s

    tracker = LiveTracker(FakeEstimator(), calibration=calibration)
    results = list(tracker.run(sc.people[:3], [5.0, 5.1, 5.2], rate_hz=10.0, clock=lambda: now[0], sleep=sleep))
    assert waits == [0.1, 0.1] and [r.timestamp for r in results] == [5.0, 5.1, 5.2]
    assert all("total" in r.latency_ms for r in results)


def test_the_seams_are_typed_protocols():
    from model.baseline import PointFitBaseline
    from model.ik import FootContactIK

    est = FakeEstimator()
    assert isinstance(est, Estimator) and isinstance(PointFitBaseline(), Estimator)
    assert isinstance(PoseSmoother(est.skeleton), PoseFilter) and isinstance(FootContactIK(est.skeleton), PoseFilter)
    tracker = build_tracker(est, smoothing=False)
    assert tracker.smoother is None and isinstance(tracker.ik, FootContactIK)
    with pytest.raises(ValueError, match="lost_after"):
        LiveTracker(est, lost_after=0)


def test_the_frames_timestamp_reaches_an_estimator_that_keeps_history_by_time(calibrated):
    """The shipped model takes `timestamp=` (its history at fixed times back); the tracker
    hands it each frame's, in `step` and in `track`; an estimator without the parameter gets none."""

    class Timed(FakeEstimator):
        def __init__(self):
            super().__init__()
            self.stamps = []

        def step(self, sampled, valid, timestamp=None):
            self.stamps.append(timestamp)
            return super().step(sampled, valid)

    sc, calibration = calibrated
    est = Timed()
    list(LiveTracker(est, calibration=calibration).run(sc.people[:3], [7.0, 7.05, 7.1]))
    LiveTracker(est).track(Segmenter(calibration).apply(sc.people[3]), timestamp=9.5)
    assert est.stamps == [7.0, 7.05, 7.1, 9.5]
    plain = FakeEstimator()
    assert LiveTracker(plain, calibration=calibration).step(sc.people[0], 3.0).pose is not None and plain.steps == 1
