"""The spherical background's room (its 3D check's points) stays bounded however long the empty
capture: a 400-frame non-repeating capture's calibration document fits the server's PUT limit and
goes GET -> PUT unchanged."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from server_doubles import fake_factory

from calibration.spherical import MAX_ROOM_POINTS, ROOM_DECIMALS, for_pattern, voxel_means
from calibration.store import Calibration
from formats.profiles import get_profile
from server.app import create_app
from server.main import ServerThread
from server.settings import Settings

MID360 = get_profile("mid360")


def box_room_frame(rng: np.random.Generator, n: int, *, half: float = 5.0, floor: float = -0.4,
                   ceiling: float = 2.6, noise: float = 0.02) -> np.ndarray:
    """(n, 3) returns of a 10 x 10 x 3 m box room around the sensor (0.4 m up), in new directions each frame
    (the Mid-360's field of view, -7..52 deg), with Gaussian range noise."""
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-7.0, 52.0, n))
    s_rays = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)  # (n, 3)
    with np.errstate(divide="ignore"):
        t = np.stack([half / np.abs(s_rays[:, 0]), half / np.abs(s_rays[:, 1]),
                      np.where(s_rays[:, 2] > 0, ceiling / s_rays[:, 2], floor / s_rays[:, 2])], axis=1)
    r = t.min(axis=1) + noise * rng.standard_normal(n)
    return s_rays * r[:, None]


@pytest.fixture(scope="module")
def capture_400():
    rng = np.random.default_rng(0)
    return [box_room_frame(rng, 1200) for _ in range(400)]


def test_voxel_means_one_per_cell_and_bounded():
    rng = np.random.default_rng(1)
    plane = np.column_stack([rng.uniform(0, 3, 20000), rng.uniform(0, 3, 20000), 0.01 * rng.standard_normal(20000)])
    cells = np.unique(np.floor(plane / 0.03).astype(np.int64), axis=0)
    voxel, means = voxel_means(plane, 0.03, 10**6)
    assert voxel == 0.03 and len(means) == len(cells)
    np.testing.assert_array_equal(np.unique(np.floor(means / 0.03).astype(np.int64), axis=0), cells)  # in its cell
    voxel, means = voxel_means(plane, 0.03, 2000)
    assert len(means) <= 2000 and voxel > 0.03
    assert np.abs(means[:, 2]).max() < 0.03


@pytest.mark.slow  # 8-11 s: 480,000 returns (the cap binds only past 250,000 cells), a 7 MB document PUT twice
def test_a_400_frame_capture_fits_the_put_limit_and_round_trips(capture_400, tmp_path):
    merged = np.concatenate(capture_400)
    cells = len(np.unique(np.floor(merged / 0.03).astype(np.int64), axis=0))
    assert cells > MAX_ROOM_POINTS  # the capture is one the cap has to bound (main kept all of them)

    # the background is what grows (the ground, a plane, is a few numbers and slow to find here)
    calibration = Calibration(sensor=MID360.spec()).with_background(for_pattern(MID360).fit(capture_400))
    background = calibration.background
    assert len(background.room_points) <= MAX_ROOM_POINTS and background.room_voxel > 0.03
    document = json.dumps(calibration.to_dict()).encode()
    limit = Settings().max_calibration_bytes
    assert len(document) < 0.6 * limit, len(document)

    settings = Settings(port=0, data_dir=tmp_path)
    with ServerThread(create_app(settings, estimator_factory=fake_factory())) as srv:
        url = f"{srv.url}/api/sensors/livox/calibration"
        headers = {"Content-Type": "application/json"}
        r = httpx.put(url, content=document, headers=headers, timeout=30)
        assert r.status_code == 200 and r.json()["background"] == {"kind": "spherical"}, r.text[:300]
        got = httpx.get(url, timeout=30)
        assert got.status_code == 200
        sent = json.loads(document)
        assert got.json()["sensor_id"] == "livox"  # the server names it; the rest reads back as it went in
        assert {k: v for k, v in got.json().items() if k != "sensor_id"} == {
            k: v for k, v in sent.items() if k != "sensor_id"}
        r = httpx.put(url, content=got.content, headers=headers, timeout=30)
        assert r.status_code == 200, r.text[:300]

    back = Calibration.from_dict(got.json()).background
    assert np.abs(back.room_points - background.room_points).max() <= 0.6 * 10.0**-ROOM_DECIMALS
    probe = box_room_frame(np.random.default_rng(7), 3000) * 0.97  # returns 3 % nearer than the room
    np.testing.assert_array_equal(back.foreground_mask(probe), background.foreground_mask(probe))
