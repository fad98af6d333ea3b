"""calibration.calibrator: fitting, persisting and validating each sensor's calibration."""

from __future__ import annotations

import numpy as np
import pytest
from server_doubles import scene

from calibration.calibrator import Calibrator
from calibration.errors import CalibrationError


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
