"""server.pipeline: the real segmenter and calibration store on a synthetic room, a fake estimator."""

from __future__ import annotations

import numpy as np
import pytest
from server_doubles import FakeEstimator, scene

from calibration.errors import CalibrationError
from server.pipeline import Calibrator, Dropout, Pipeline


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    sc = scene()
    calibrator = Calibrator(tmp_path_factory.mktemp("cal"))
    calibration = calibrator.fit("x", sc.empty[:8], ground=True, background=True)
    return sc, calibrator, calibration


def test_fit_finds_the_known_floor_and_persists(calibrated):
    sc, calibrator, calibration = calibrated
    assert abs(calibration.ground.height - 1.3) < 0.02
    assert calibration.background is not None
    loaded = calibrator.load("x")
    assert np.allclose(loaded.T_world_sensor, calibration.T_world_sensor)
    assert calibrator.delete("x") and calibrator.load("x") is None and not calibrator.delete("x")
    calibrator.save("x", calibration)


def test_person_frames_give_poses_with_per_stage_latency(calibrated):
    sc, _, calibration = calibrated
    est = FakeEstimator()
    pipe = Pipeline(est)
    assert pipe.process(sc.people[0]).w_points is None  # not calibrated yet
    pipe.set_calibration(calibration)
    out = pipe.process(sc.people[0])
    assert out.found and out.pose is not None and set(out.latency_ms) == {"segment", "model"}
    assert out.w_points.shape == sc.people[0].shape and out.foreground.sum() > 50
    # the person stands on the floor 2.5-3.5 m in front of the sensor
    person = out.w_points[out.foreground]
    assert person[:, 1].min() < 0.2 and 2.0 < np.median(person[:, 2]) < 4.0
    assert est.resets == 1  # the new calibration reset the history before the first step


def test_the_smoother_runs_between_model_and_ik_and_resets_with_the_pipeline(calibrated):
    from model.smoothing import PoseSmoother

    class Recording(FakeEstimator):
        def step(self, sampled, valid):
            self.last = super().step(sampled, valid)
            return self.last

    sc, _, calibration = calibrated
    est = Recording()
    pipe = Pipeline(est, smoother=PoseSmoother(est.skeleton))
    pipe.set_calibration(calibration)
    first = pipe.process(sc.people[0])
    assert set(first.latency_ms) == {"segment", "model", "smooth"}
    np.testing.assert_allclose(first.pose.root_position, est.last.root_position)  # first frame: as is
    second = pipe.process(sc.people[8])
    # the fake pose jumps to the new centroid; the smoothed root follows part of the way
    moved = np.linalg.norm(second.pose.root_position - first.pose.root_position)
    assert 0 < moved < np.linalg.norm(est.last.root_position - first.pose.root_position)
    pipe.reset()
    third = pipe.process(sc.people[16])
    np.testing.assert_allclose(third.pose.root_position, est.last.root_position)  # reset: as is again


def test_coasting_through_a_dropout_and_not_without_a_person(calibrated):
    sc, _, calibration = calibrated
    est = FakeEstimator()
    pipe = Pipeline(est)
    pipe.set_calibration(calibration)
    empty = sc.empty[0]
    assert pipe.process(empty, coast=True).pose is None  # nobody seen since the reset: nothing to coast on
    assert pipe.process(sc.people[1]).found
    coasted = pipe.process(empty, coast=True)
    assert not coasted.found and coasted.pose is not None and est.steps == 2
    assert pipe.process(empty, coast=False).pose is None
    assert pipe.process(sc.people[2], estimate=False).pose is None and est.steps == 2


def test_evaluate_coasts_and_loses_the_person_as_a_live_session_does(calibrated):
    """`movin evaluate` runs the frames as a session would: a short dropout coasts, `lost_after`
    misses lose the person (reset, no poses) until they are found again."""
    from calibration.segment import Segmenter
    from server.offline import _estimate_live
    from server.settings import Settings

    sc, _, calibration = calibrated
    assert Settings().lost_after == 3
    segmenter = Segmenter(calibration)
    pattern = "PPPmmPmmmmmP"  # P: the person in view, m: missed
    segs = [segmenter.apply(sc.people[k] if c == "P" else sc.empty[0]) for k, c in enumerate(pattern)]
    assert [s.found for s in segs] == [c == "P" for c in pattern]
    est = FakeEstimator()
    pipe = Pipeline(est)
    pipe.set_calibration(calibration)
    poses = _estimate_live(pipe, segs)
    assert "".join("-" if p is None else "x" for p in poses) == "xxxxxxxxx--x"  # 3rd miss coasts, then lost
    assert est.steps == 10 and est.resets == 2  # the first step and the one after the loss start afresh


def test_dropout_rule_loses_a_tracked_person_at_the_lost_after_th_miss():
    d = Dropout(3)
    assert [d.update(False, tracking=True) for _ in range(2)] == [False, False]  # coasting
    assert d.update(True, tracking=True) is False and d.misses == 0  # found again: the count restarts
    assert [d.update(False, tracking=True) for _ in range(3)] == [False, False, True]
    assert d.update(False, tracking=False) is False  # already lost: nothing more to do
    d.clear()
    assert d.misses == 0


def test_bad_documents_and_parameters_are_refused(calibrated):
    _, calibrator, calibration = calibrated
    doc = calibration.to_dict()
    with pytest.raises(CalibrationError, match="format"):
        calibrator.from_document("y", {**doc, "format": "nope"})
    assert calibrator.from_document("y", doc).sensor_id == "y"
    for segment in ({"n_points": "abc"}, {"eps": None}, {"n_points": 10**15}, {"n_points": 10**8}):
        with pytest.raises(CalibrationError, match="calibration"):
            calibrator.from_document("y", {**doc, "parameters": {"segment": segment}})
    with pytest.raises(CalibrationError, match="unknown calibration parameters"):
        calibrator.fit("y", [], ground=True, bogus=1)
    with pytest.raises(CalibrationError, match="no floor"):
        calibrator.fit("y", [np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)], ground=True)
