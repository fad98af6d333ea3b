"""Each sensor profile's scan pattern against its data sheet, and the caster that casts any pattern."""

import json

import numpy as np
import pytest

from formats.profiles import PROFILES, SensorProfile, get_profile, grid_profile, session_profile
from model.sensor import SensorSpec


def _angles_deg(profile, frame=0):
    az, el = profile.angles(frame)
    return np.degrees(az), np.degrees(el)


def test_mlx_is_the_papers_grid_exactly():
    p = get_profile("mlx")
    assert (p.rows, p.cols, p.rate_hz, p.returns_per_frame) == (56, 192, 20.0, 10752)
    assert p.spec() == SensorSpec()
    np.testing.assert_array_equal(p.directions(), SensorSpec().beam_directions())
    az, el = _angles_deg(p)
    assert az.max() < 60 and az.min() > -60 and el.max() < 17.5 and el.min() > -17.5
    assert grid_profile(SensorSpec()) is p


@pytest.mark.parametrize("name, rings, top, bottom, cols, rate", [
    ("os1-64", 64, 22.5, -22.5, 1024, 20.0),   # Ouster OS1 Rev 7: 45 deg uniform, 1024x20
    ("qt128", 128, 52.6, -52.6, 900, 10.0),    # Hesai QT128C2X: 105.2 deg, 0.4 deg azimuth, 10 Hz
    ("vlp16", 16, 15.0, -15.0, 1800, 10.0),    # Velodyne VLP-16: +-15 deg at 2 deg, 0.2 deg at 10 Hz
])
def test_spinning_rings_match_their_data_sheets(name, rings, top, bottom, cols, rate):
    p = get_profile(name)
    assert p.pattern == "rings" and p.rate_hz == rate and p.returns_per_frame == rings * cols
    ring_el = p.ring_elevations_deg()
    assert len(ring_el) == rings and ring_el[0] == pytest.approx(top) and ring_el[-1] == pytest.approx(bottom)
    np.testing.assert_allclose(np.diff(ring_el), -(top - bottom) / (rings - 1))
    az, el = _angles_deg(p)
    np.testing.assert_allclose(np.unique(np.round(el, 6))[::-1], np.round(ring_el, 6), atol=1e-5)
    step = np.diff(np.sort(np.unique(np.round(az, 6))))
    np.testing.assert_allclose(step, 360.0 / cols, atol=1e-4)  # the full turn, evenly
    d = p.directions()
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert not p.time_varying
    if name == "vlp16":
        assert ring_el[0] - ring_el[1] == pytest.approx(2.0) and 360.0 / cols == pytest.approx(0.2)


def test_mid360_rosette_is_non_repeating_and_fills_its_field_of_view():
    """Livox Mid-360: 200,000 points/s at 10 Hz (20,000 a frame), 360 x -7..52 deg, never the same twice."""
    p = get_profile("mid360")
    assert p.pattern == "rosette" and p.time_varying and p.rate_hz == 10.0
    assert p.returns_per_frame == 20_000
    frames = [_angles_deg(p, k) for k in range(10)]
    for az, el in frames:
        assert az.min() >= -180 and az.max() < 180 and el.min() >= -7 - 1e-9 and el.max() <= 52 + 1e-9
    np.testing.assert_array_equal(p.directions(3), p.directions(3))  # frame k is always the same frame
    assert not np.allclose(p.directions(0), p.directions(1))
    # one frame leaves gaps between its sweeps; ten frames fill every 1 deg cell of the view
    def filled(az, el):
        h, _, _ = np.histogram2d(az, el, bins=(360, 59), range=((-180, 180), (-7, 52)))
        return float((h > 0).mean())
    one = filled(*frames[0])
    ten = filled(np.concatenate([f[0] for f in frames]), np.concatenate([f[1] for f in frames]))
    assert one < 0.75 and ten > 0.999


@pytest.mark.parametrize("name, w, h, hfov, vfov, rate", [
    ("d455", 424, 240, 87.0, 58.0, 30.0),          # RealSense D455 depth: 87 x 58 deg, 30 fps
    ("kinect-nfov", 640, 576, 75.0, 65.0, 30.0),   # Azure Kinect NFOV unbinned
])
def test_depth_cameras_are_pinhole_grids(name, w, h, hfov, vfov, rate):
    p = get_profile(name)
    assert (p.pattern, p.cols, p.rows, p.rate_hz, p.returns_per_frame) == ("pinhole", w, h, rate, w * h)
    d = p.directions().reshape(h, w, 3)
    # the image's outer edges are the field of view: the edge pixel centres sit half a pixel in
    fx, fy = p.focal_px()
    assert np.degrees(2 * np.arctan((w / 2) / fx)) == pytest.approx(hfov)
    assert np.degrees(2 * np.arctan((h / 2) / fy)) == pytest.approx(vfov)
    mid_row, mid_col = d[h // 2], d[:, w // 2]
    half_px = np.degrees(np.arctan(0.5 / fx))
    assert np.degrees(np.arctan2(mid_row[0, 1], mid_row[0, 0])) == pytest.approx(hfov / 2, abs=2 * half_px)
    assert np.degrees(np.arctan2(mid_col[-1, 2], mid_col[-1, 0])) == pytest.approx(-vfov / 2, abs=0.2)
    # a pinhole: every pixel ray on the image plane x = 1 in a grid of equal steps
    plane = d / d[..., :1]
    np.testing.assert_allclose(np.diff(plane[..., 1], axis=1), -1 / fx, atol=1e-9)
    np.testing.assert_allclose(np.diff(plane[..., 2], axis=0), -1 / fy, atol=1e-9)
    # noise grows as range^2 (D455: 2 % at 4 m)
    if name == "d455":
        assert float(p.range_noise_std(np.array(4.0))) == pytest.approx(0.02 * 4.0, rel=0.05)


def test_profile_json_round_trip_and_bad_names():
    for p in PROFILES.values():
        assert SensorProfile.from_json(p.to_json()) == p
        assert p.source
    with pytest.raises(ValueError, match="unknown sensor profile 'hdl64'"):
        get_profile("hdl64")
    with pytest.raises(ValueError, match="unknown keys"):
        SensorProfile.from_json(json.dumps({**json.loads(PROFILES["mlx"].to_json()), "fps": 3}))
    with pytest.raises(ValueError, match="pattern must be one of"):
        SensorProfile("x", "spiral", 10.0, 90.0, -10.0, 10.0, 0.1, 10.0, 0.01, rows=2, cols=2)
    assert session_profile({}) is PROFILES["mlx"]  # session files from before profiles


@pytest.mark.parametrize("name", ["mid360", "os1-64", "d455"])
def test_profile_caster_misses_no_body_hit(name):
    """The per-part cones select every ray that hits the body: same hits as casting every ray at a
    scene of the posed body (the slow, obviously correct way)."""
    from sim.assets import demo_clip_path
    from sim.lidar import _scene, _t_hit
    from sim.session import Rig

    rig = Rig(demo_clip_path(), seed=2, profile=name, distance=2.5, room="none")
    sensor = rig.sensor
    for k in (0, 17):
        t, fg = sensor.true_ranges(rig.pose(k), k)
        g_dirs = sensor.rays(k)[1]
        rays = np.concatenate([np.broadcast_to(sensor.origin, g_dirs.shape), g_dirs], axis=1)
        t_all = _t_hit(_scene(rig.body_vertices(k), rig.body.triangles), rays, 1)
        assert fg.sum() > 50
        np.testing.assert_array_equal(fg, np.isfinite(t_all))
        np.testing.assert_allclose(t[fg], t_all[fg], atol=1e-3)  # float32 far from the origin: < 1 mm


def test_profile_session_carries_the_profile_and_its_rate():
    from sim.assets import demo_clip_path
    from sim.session import simulate_session

    s = simulate_session(demo_clip_path(), seed=1, empty_frames=2, profile="vlp16", room="floor")
    p = session_profile(s)
    assert p == PROFILES["vlp16"]
    np.testing.assert_allclose(np.diff(s["timestamps"]), 0.1)
    assert s["beam_index"].max() < p.returns_per_frame
    assert SensorSpec.from_json(str(s["sensor"])).rate_hz == 10.0
    with pytest.raises(ValueError, match="not both"):
        simulate_session(demo_clip_path(), profile="vlp16", spec=SensorSpec())


def test_dataset_variations_take_a_profile():
    """The dataset builder's set-ups for another sensor: the same draws, that sensor, its noise."""
    from sim.variations import dataset_variations

    plain = dataset_variations(np.random.default_rng(4))
    d455 = dataset_variations(np.random.default_rng(4), profile="d455")
    assert "profile" not in plain and d455["profile"] == "d455"
    assert d455["distance"] == plain["distance"] and d455["seed"] == plain["seed"]
    assert d455["noise_std"] == pytest.approx(plain["noise_std"] * PROFILES["d455"].range_std / 0.015)
