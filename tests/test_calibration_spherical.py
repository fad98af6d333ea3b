"""The spherical-bin background on a non-repeating pattern (Livox Mid-360) and on hand-made cases."""

import numpy as np
import pytest

from calibration import synthetic as sy
from calibration.errors import CalibrationError
from calibration.policy import calibrate, segment_eps
from calibration.spherical import SphericalBackground, for_pattern
from calibration.store import Calibration, background_from_arrays
from formats.profiles import get_profile

MID360 = get_profile("mid360")
ROOM = sy.Room(
    furniture=(sy.Box((0.8, 0.0, 2.2), (2.2, 0.74, 3.4)), sy.Box((-3.2, 0.0, 2.5), (-2.4, 1.9, 3.2))),
    props=(sy.Ellipsoid((-1.5, 0.9, 4.5), (0.15, 0.9, 0.15)),),
)
T = sy.sensor_transform(1.2, np.deg2rad(-25.0), np.deg2rad(2.0))  # the view's middle (22.5 deg up) at the body


def _render(frame, people=(), seed=0):
    return sy.render(sy.ProfileFrame(MID360, frame), T, ROOM, people, rng=np.random.default_rng(seed),
                     range_noise=0.02, dropout=0.01)


@pytest.fixture(scope="module")
def fitted():
    return for_pattern(MID360).fit([_render(k, seed=k)[0] for k in range(10)])


def test_non_repeating_pattern_person_at_2_to_5_m(fitted):
    """Every frame samples directions the empty room never did; the person stands out anyway."""
    tp = fp = fn = 0
    for i, z in enumerate((2.0, 3.0, 4.0, 5.0)):
        pts, truth = _render(20 + 7 * i, [sy.person(0.3, z, phase=z)], seed=100 + i)
        up = _above_floor(pts)  # the floor cut takes the soles and the floor's grazing returns
        mask = fitted.foreground_mask(pts)
        tp += int((mask & truth & up).sum())
        fp += int((mask & ~truth & up).sum())
        fn += int((~mask & truth & up).sum())
    assert tp > 300
    assert tp / (tp + fp) >= 0.98 and tp / (tp + fn) >= 0.95, (tp, fp, fn)


def _above_floor(pts, h=0.05):
    return (pts @ T[:3, :3].T + T[:3, 3])[:, 1] > h


def test_empty_frames_it_never_saw_stay_background(fitted):
    """Off the floor (which the segmenter cuts at 3 cm), next to nothing: the floor's grazing bins
    are where a new direction most often lands nearer than every empty-room sample of its bin."""
    for k in (40, 41, 97):
        pts, _ = _render(k, seed=k)
        mask = fitted.foreground_mask(pts)
        # a few isolated returns (grazing the ceiling, a table's rim) are no cluster of 8
        assert mask[_above_floor(pts)].sum() <= 10 and mask.mean() < 0.005


def test_fast_mask_matches_the_naive_one():
    fitted = for_pattern(MID360).fit([_render(k, seed=k)[0] for k in (60, 61)])  # few room points: naive is slow
    pts, truth = _render(33, [sy.person(-0.4, 3.0)], seed=5)
    bad = [[np.nan, 0, 0], [0, 0, 0], [np.inf, 1, 1], [0.05, 0, 0]]  # no return, too near
    pts = np.concatenate([pts[truth], pts[~truth][::8], bad]).astype(np.float32)
    fast, naive = fitted.foreground_mask(pts), fitted.foreground_mask_naive(pts)
    assert (fast != naive).sum() <= 2  # float32 vs float64 on a bin edge
    assert not fast[-4:].any()


def test_hand_made_sphere_room():
    """A round room 5 m away in every direction: 3 m is foreground, the wall is not; a bin the
    empty room missed borrows its neighbours; with no room around at all, anything is foreground."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(60000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[np.degrees(np.abs(np.arcsin(d[:, 2]))) < 30]  # the view: +-30 deg of elevation
    az, el = np.degrees(np.arctan2(d[:, 1], d[:, 0])), np.degrees(np.arcsin(d[:, 2]))
    hole = (np.abs(az - 10.2) < 0.45) & (np.abs(el) < 0.45)  # one bin the empty room never samples
    bg = SphericalBackground(az_bin_deg=1.0, el_bin_deg=1.0).fit(d[~hole] * 5.0)
    probe = np.array([[np.cos(np.radians(10.2)), np.sin(np.radians(10.2)), 0.0]])  # inside the hole
    assert bg.foreground_mask(probe * 3.0).all() and not bg.foreground_mask(probe * 5.0).any()
    up = np.array([[0.0, 0.0, 1.0]])  # the ceiling direction was never in the view
    assert bg.foreground_mask(up * 4.9).all()
    with pytest.raises(CalibrationError, match="before fit"):
        SphericalBackground().foreground_mask(up)


def test_round_trip_through_arrays_and_the_calibration_file(fitted, tmp_path):
    back = background_from_arrays(fitted.to_arrays())
    pts, _ = _render(50, [sy.person(0.0, 3.0)], seed=9)
    np.testing.assert_array_equal(back.foreground_mask(pts), fitted.foreground_mask(pts))
    fresh = calibrate([_render(k, seed=k)[0] for k in range(2)], profile=MID360)
    assert fresh.parameters["sensor_profile"] == {"name": "mid360"}
    assert fresh.parameters["segment"]["eps"] == pytest.approx(segment_eps(MID360))
    assert fresh.background.to_arrays()["kind"] == "spherical"
    calibration = fresh.with_background(fitted)
    calibration.save(tmp_path / "cal.json")
    loaded = Calibration.load(tmp_path / "cal.json")
    np.testing.assert_array_equal(loaded.background.foreground_mask(pts), calibration.background.foreground_mask(pts))
    assert loaded.parameters["sensor_profile"] == {"name": "mid360"}


def test_bad_parameters_and_arrays_are_refused(fitted):
    with pytest.raises(CalibrationError, match="az_bin_deg"):
        SphericalBackground(az_bin_deg=0.0)
    arrays = fitted.to_arrays()
    with pytest.raises(CalibrationError, match="shapes"):
        SphericalBackground.from_arrays({**arrays, "spread": arrays["spread"][:-1]})
    with pytest.raises(CalibrationError, match="window"):
        SphericalBackground.from_arrays({**arrays, "window": np.array([10_000, 0])})
    with pytest.raises(CalibrationError, match="fixed beam grid"):
        calibrate([_render(0)[0]], profile=MID360, kind="beam")


def test_bins_and_clustering_radius_follow_the_pattern():
    os1 = for_pattern(get_profile("os1-64"))
    assert os1.az_bin_deg == pytest.approx(360 / 1024) and os1.el_bin_deg == pytest.approx(45 / 63)
    mid = for_pattern(MID360)
    assert mid.az_bin_deg == pytest.approx(0.75 * MID360.angular_spacing_deg()[0])
    assert segment_eps(get_profile("mlx")) == 0.15  # the ML-X keeps the tuned default
    assert 0.25 < segment_eps(get_profile("vlp16")) <= 0.3  # 2 deg rings: 17 cm apart at 5 m


def test_a_noisy_depth_camera_floor_from_the_ray_by_ray_mean():
    """5 cm range noise on every pixel (a D455's at 3 m): the ten empty frames averaged pixel by
    pixel give the floor within the calibration targets (0.5 deg, 1 cm)."""
    from calibration.frames import mean_frame
    from calibration.policy import ground_for_profile

    d455 = get_profile("d455")
    T_cam = sy.sensor_transform(1.4, np.deg2rad(-20.0), np.deg2rad(3.0))
    frames = [sy.render(sy.ProfileFrame(d455, 0), T_cam, ROOM, rng=np.random.default_rng(k), range_noise=0.05)[0]
              for k in range(10)]
    assert len(mean_frame(frames)) == pytest.approx(len(frames[0]), rel=0.01)  # one point a pixel
    ground = ground_for_profile(frames, d455)
    s_up = T_cam[:3, :3].T @ np.array([0.0, 1.0, 0.0])
    assert np.degrees(np.arccos(np.clip(ground.plane[:3] @ s_up, -1, 1))) < 0.5
    assert abs(ground.height - 1.4) < 0.01


def test_every_profile_sensor_passes_the_calibration_document_checks():
    """A calibration document of any simulated profile is accepted by the server's checks (which
    bound the beam grid a document may ask for)."""
    import json

    from calibration.store import _sensor_from
    from formats.profiles import PROFILES, get_profile

    for name in PROFILES:
        spec = get_profile(name).spec()
        assert _sensor_from(json.loads(spec.to_json())) == spec, name
    with pytest.raises(CalibrationError, match="at most"):
        _sensor_from({**json.loads(spec.to_json()), "rows": 4096, "cols": 65536})
