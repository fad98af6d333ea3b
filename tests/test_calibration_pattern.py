"""The scan pattern read off empty-room frames, and the live calibration's choice of background
(calibration/pattern.py, Calibrator.fit's ``kind`` and ``profile``)."""

import numpy as np
import pytest

from calibration import synthetic as sy
from calibration.background import BeamBackground, VoxelBackground
from calibration.calibrator import Calibrator
from calibration.errors import CalibrationError
from calibration.pattern import (
    EstimatedPattern,
    estimate_pattern,
    frame_spacing_deg,
    on_grid,
    repeats,
)
from calibration.policy import choose_background, resolve_profile
from calibration.spherical import SphericalBackground, for_pattern
from formats.profiles import PROFILES
from model.sensor import SensorSpec

ROOM = sy.Room(furniture=(sy.Box((0.8, 0.0, 2.2), (2.2, 0.74, 3.4)),))
T = sy.sensor_transform(1.2, np.deg2rad(-10.0), np.deg2rad(2.0))


def _frames(name, n=3, first=0):
    profile = PROFILES[name]
    return [sy.render(sy.ProfileFrame(profile, k), T, ROOM, rng=np.random.default_rng(k), range_noise=0.01,
                      dropout=0.01)[0] for k in range(first, first + n)]


def _points(az_deg, el_deg, r=3.0):
    az, el = np.radians(az_deg), np.radians(el_deg)
    return (r * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)).astype(np.float32)


def test_hand_made_grid_has_its_spacing_and_repeats():
    """1 degree apart in azimuth, 2 in elevation: exactly those gaps; the same rays again repeat,
    the rays moved by half a gap do not."""
    g_el, g_az = np.meshgrid(np.arange(-10.0, 10.0, 2.0), np.arange(-30.0, 30.0, 1.0), indexing="ij")
    frame = _points(g_az.ravel(), g_el.ravel())
    az, el = frame_spacing_deg(frame)
    assert az == pytest.approx(1.0, abs=1e-3) and el == pytest.approx(2.0, abs=1e-3)
    assert repeats([frame, frame * 1.5], min(az, el))  # the same rays at another range
    assert not repeats([frame, _points(g_az.ravel() + 0.5, g_el.ravel() + 1.0)], min(az, el))
    pattern = estimate_pattern([frame, frame])
    assert not pattern.time_varying and pattern.angular_spacing_deg() == pytest.approx((1.0, 2.0), abs=1e-3)


@pytest.mark.parametrize("name, tolerance", [("vlp16", 0.02), ("os1-64", 0.02), ("d455", 0.15), ("mid360", 0.05)])
def test_estimated_spacing_is_the_profiles(name, tolerance):
    """Rings (VLP-16: 0.2 x 2 degrees; OS1-64), a depth camera's pixels (not on an azimuth/elevation
    grid: within 15 %) and the Mid-360's rosette (no two frames alike) from three empty frames."""
    profile = PROFILES[name]
    pattern = estimate_pattern(_frames(name))
    assert pattern.time_varying == profile.time_varying
    expected = np.array(profile.angular_spacing_deg())
    assert np.allclose(pattern.angular_spacing_deg(), expected, rtol=tolerance), (pattern, expected)


def test_only_the_ml_x_frames_lie_on_the_ml_x_grid():
    spec = SensorSpec()
    assert on_grid(_frames("mlx", 2), spec)
    for name in ("mid360", "vlp16", "d455"):
        assert not on_grid(_frames(name, 2), spec), name
    assert not on_grid(_frames("mlx", 2), SensorSpec(rows=28, cols=96))  # a grid, not this one


def test_auto_is_per_beam_on_the_grid_and_spherical_elsewhere():
    spec = SensorSpec()
    choice = choose_background(_frames("mlx", 2), "auto", spec=spec)
    assert isinstance(choice.model, BeamBackground) and choice.pattern is None
    assert choice.record == {"requested": "auto", "kind": "beam", "pattern_from": "frames"}
    assert isinstance(choose_background([], "auto", spec=spec, profile=PROFILES["mlx"]).model, BeamBackground)

    choice = choose_background(_frames("mid360", 3), "auto", spec=spec)
    assert isinstance(choice.model, SphericalBackground) and choice.model.room_radius > 0  # the 3D room check
    assert choice.record["pattern"] == "non-repeating" and choice.record["pattern_from"] == "frames"
    assert choice.model.az_bin_deg == pytest.approx(for_pattern(PROFILES["mid360"]).az_bin_deg, rel=0.05)

    choice = choose_background(_frames("vlp16", 2), "auto", spec=spec, profile=PROFILES["vlp16"])
    assert choice.pattern is PROFILES["vlp16"] and choice.record["pattern_from"] == "profile"
    assert (choice.model.az_bin_deg, choice.model.el_bin_deg) == pytest.approx((0.2, 2.0))
    # asked for by name: as asked, whatever the pattern
    assert isinstance(choose_background(_frames("mid360", 1), "beam", spec=spec).model, BeamBackground)
    assert isinstance(choose_background(_frames("mid360", 1), "voxel", spec=spec).model, VoxelBackground)
    assert isinstance(choose_background(_frames("mlx", 2), "spherical", spec=spec).model, SphericalBackground)


def test_fit_records_the_choice_and_sizes_the_clustering(tmp_path):
    empty = _frames("mid360", 4)
    calibrator = Calibrator(tmp_path)
    calibration = calibrator.fit("m", empty, ground=True, background=True)
    assert isinstance(calibration.background, SphericalBackground)
    assert calibration.parameters["background"]["kind"] == "spherical"
    assert calibration.parameters["segment"]["min_cluster_points"] == 8  # a sparse pattern
    assert "sensor_profile" not in calibration.parameters and calibration.sensor == SensorSpec()
    loaded = calibrator.load("m")  # the store keeps which background it has
    assert isinstance(loaded.background, SphericalBackground) and loaded.parameters == calibration.parameters

    named = calibrator.fit("n", empty, ground=True, background=True, profile="mid360")
    assert named.parameters["sensor_profile"] == {"name": "mid360"}
    assert named.sensor == PROFILES["mid360"].spec() and named.sensor.rate_hz == 10.0
    # a segment parameter the calibration already has wins over the pattern's
    tuned = calibrator.fit("n", empty, base=named.with_parameters(segment={"eps": 0.2}), ground=False,
                           background=True, profile="mid360")
    assert tuned.parameters["segment"]["eps"] == 0.2 and tuned.parameters["segment"]["min_cluster_points"] == 8
    beam = calibrator.fit("b", _frames("mlx", 3), ground=True, background=True, kind="beam")
    assert isinstance(beam.background, BeamBackground) and "segment" not in beam.parameters


def test_bad_kinds_and_profiles_are_refused(tmp_path):
    with pytest.raises(CalibrationError, match=r"background kind 'rosette' is not one of auto, beam, voxel, spherical"):
        Calibrator(tmp_path).fit("x", _frames("mlx", 1), ground=True, background=True, kind="rosette")
    with pytest.raises(CalibrationError, match=r"unknown sensor profile 'hdl64'; known: mlx, mid360"):
        Calibrator(tmp_path).fit("x", _frames("mlx", 1), ground=True, profile="hdl64")
    with pytest.raises(CalibrationError, match="unknown sensor profile") as error:
        resolve_profile("x" * 10_000)
    assert len(str(error.value)) < 200  # the name is not echoed whole
    assert resolve_profile(None) is None and resolve_profile("d455") is PROFILES["d455"]
    with pytest.raises(CalibrationError, match="per-beam background needs a fixed beam grid; sensor profile 'vlp16'"):
        Calibrator(tmp_path).fit("x", _frames("vlp16", 1), ground=False, base=Calibrator(tmp_path).fit(
            "x", _frames("mlx", 1)), background=True, kind="beam", profile="vlp16")
    with pytest.raises(CalibrationError, match="too few to measure"):
        frame_spacing_deg(_points(np.arange(5.0), np.zeros(5)))
    with pytest.raises(CalibrationError, match="no neighbours along both"):
        frame_spacing_deg(_points(np.arange(0.0, 40.0, 0.5), np.zeros(80)))  # one line: no elevation gap
    assert EstimatedPattern(1.0, 1.0, time_varying=True).pattern == "non-repeating"
