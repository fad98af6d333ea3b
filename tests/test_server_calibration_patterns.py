"""Live REST calibration of any scan pattern: a real uvicorn on loopback, a simulated Livox Mid-360
(``sim.live.VirtualLidar``, a non-repeating rosette at 10 Hz) streamed over ``/ws/lidar``, the
background kinds of ``POST .../calibration/background`` and the ``?profile=`` of the ingest.

The estimator is the test double of tests/server_doubles.py; calibration, store and segmenter are
the production ones. Segmentation is scored from the document ``GET .../calibration`` answers, so
what is scored is what the store and the REST API carry.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from functools import lru_cache

import httpx
import numpy as np
import pytest
from server_doubles import Feeder, fake_factory, scene, sensor_info, wait_until
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from calibration.segment import Segmenter
from calibration.store import Calibration
from formats.protocol import encode_lidar_frame
from server.app import create_app
from server.main import ServerThread
from server.settings import Settings

pytestmark = pytest.mark.timeout(90)

N_EMPTY, N_PEOPLE = 10, 16


@lru_cache(maxsize=1)
def mid360():
    """(empty frames, person frames, their foreground truth) of one fixed simulated take."""
    from sim.live import VirtualLidar

    lidar = VirtualLidar(None, seed=3, empty_frames=N_EMPTY, loop=False, profile="mid360", distance=3.0)
    scans = list(itertools.islice(lidar.scans(), N_EMPTY + 2 * N_PEOPLE))
    people = scans[N_EMPTY::2]
    return [s.points for s in scans[:N_EMPTY]], [s.points for s in people], [s.foreground for s in people]


def calibrate(srv, sensor, ws, empty, *, ground=True, **background):
    """Ground from the recent frames (``ground``), then a background capture; the capture's answer."""
    if ground:
        done = (sensor_info(srv, sensor) or {}).get("frames_processed", 0)
        for i, f in enumerate(empty):  # one at a time: the session's queue keeps only the newest two
            ws.send(encode_lidar_frame(time.time(), f))
            assert wait_until(lambda i=i: (sensor_info(srv, sensor) or {}).get("frames_processed", 0) > done + i, 20)
        r = httpx.post(f"{srv.url}/api/sensors/{sensor}/calibration/ground", json={"frames": len(empty)},
                       timeout=30)
        assert r.status_code == 200, r.text
    feeder = Feeder(ws, empty, hz=40.0)
    try:
        r = httpx.post(f"{srv.url}/api/sensors/{sensor}/calibration/background",
                       json={"frames": len(empty), "timeout_s": 60, **background}, timeout=70)
    finally:
        feeder.stop()
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "done"
    return r.json()


def precision_recall(document, frames, truths):
    """Over the returns the segmenter examined (a dense frame is thinned: docs/sensor-profiles.md)."""
    segmenter = Segmenter(Calibration.from_dict(document))
    tp = fp = fn = 0
    for points, truth in zip(frames, truths, strict=True):
        result = segmenter.apply(points)
        mask, examined = result.foreground, result.examined_mask()
        tp += int((mask & truth).sum())
        fp += int((mask & ~truth).sum())
        fn += int((~mask & truth & examined).sum())
    return tp / max(tp + fp, 1), tp / max(tp + fn, 1), tp


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    settings = Settings(port=0, data_dir=tmp_path_factory.mktemp("data"))
    with ServerThread(create_app(settings, estimator_factory=fake_factory())) as server:
        yield server


@pytest.mark.slow  # 4-8 s: a Mid-360 take streamed, fitted, its 8 MB document read and written back
def test_a_non_repeating_pattern_gets_spherical_bins_from_its_frames(srv):
    """No profile given: the frames say the pattern never repeats, and how dense it is."""
    empty, people, truths = mid360()
    with connect(f"{srv.ws_url}/ws/lidar/livox", max_size=2**24) as ws:
        answer = calibrate(srv, "livox", ws, empty)
    assert answer["calibration"]["background"] == {"kind": "spherical"}
    r = httpx.get(f"{srv.url}/api/sensors/livox/calibration", timeout=30)
    document = r.json()
    record = document["parameters"]["background"]
    assert record["requested"] == "auto" and record["pattern_from"] == "frames"
    assert record["pattern"] == "non-repeating"
    assert record["spacing_deg"][0] == pytest.approx(1.03, rel=0.05)  # the Mid-360's frame: 20,000 over 360 x 59 deg
    assert document["parameters"]["segment"]["min_cluster_points"] == 8  # a sparse pattern's clustering
    precision, recall, tp = precision_recall(document, people, truths)
    assert tp > 400 and precision >= 0.98 and recall >= 0.95, (precision, recall, tp)

    # the document goes back in as it came out (within max_calibration_bytes), kind and all
    assert len(r.content) < Settings().max_calibration_bytes
    r = httpx.put(f"{srv.url}/api/sensors/livox/calibration", content=r.content,
                  headers={"Content-Type": "application/json"}, timeout=30)
    assert r.status_code == 200 and r.json()["background"] == {"kind": "spherical"}, r.text


def test_a_sensor_that_names_its_profile_gets_its_bins(srv):
    empty, people, truths = mid360()
    with connect(f"{srv.ws_url}/ws/lidar/mid?profile=mid360", max_size=2**24) as ws:
        calibrate(srv, "mid", ws, empty, kind="spherical")
        assert sensor_info(srv, "mid")["profile"] == "mid360"
    document = httpx.get(f"{srv.url}/api/sensors/mid/calibration", timeout=30).json()
    assert document["parameters"]["background"]["pattern_from"] == "profile"
    assert document["parameters"]["sensor_profile"] == {"name": "mid360"}
    assert document["sensor"]["rate_hz"] == 10.0  # the profile's spec
    assert document["background"]["arrays"]["params"]["data"][0] == pytest.approx(0.75 * 1.0305, rel=1e-3)
    precision, recall, _ = precision_recall(document, people, truths)
    assert precision >= 0.98 and recall >= 0.95, (precision, recall)


def test_auto_on_the_ml_x_grid_is_per_beam_and_beam_voxel_work_as_before(srv):
    sc = scene()
    with connect(f"{srv.ws_url}/ws/lidar/mlx") as ws:
        answer = calibrate(srv, "mlx", ws, sc.empty[:6])
        assert answer["calibration"]["background"] == {"kind": "beam"}
        for kind in ("voxel", "beam", "spherical"):
            answer = calibrate(srv, "mlx", ws, sc.empty[:6], ground=False, kind=kind)
            assert answer["calibration"]["background"] == {"kind": kind}
    record = httpx.get(f"{srv.url}/api/sensors/mlx/calibration?background=false").json()["parameters"]["background"]
    assert record["requested"] == "spherical" and record["pattern"] == "fixed"
    assert record["spacing_deg"] == pytest.approx([0.625, 0.625], rel=1e-3)  # 120 deg / 192, 35 deg / 56


def test_bad_kinds_profiles_and_spherical_documents_are_refused(srv):
    sc = scene()
    with connect(f"{srv.ws_url}/ws/lidar/nope?profile=hdl64") as ws:
        message = json.loads(ws.recv(timeout=5))["message"]
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        assert ws.protocol.close_rcvd.code == 1008
    assert message.startswith("query parameter 'profile': unknown sensor profile 'hdl64'; known: mlx, mid360")
    assert sensor_info(srv, "nope") is None

    with connect(f"{srv.ws_url}/ws/lidar/kinds") as ws:
        ws.send(encode_lidar_frame(time.time(), sc.empty[0]))
        assert wait_until(lambda: (sensor_info(srv, "kinds") or {}).get("frames_processed") == 1)
        r = httpx.post(f"{srv.url}/api/sensors/kinds/calibration/background", json={"kind": "rosette"})
        assert r.status_code == 422
        (error,) = r.json()["detail"]
        assert error["loc"] == ["body", "kind"] and "'auto', 'beam', 'voxel' or 'spherical'" in error["msg"]

    empty, _, _ = mid360()
    document = httpx.get(f"{srv.url}/api/sensors/livox/calibration", timeout=30).json()
    if document.get("background") is None:  # run alone: calibrate it here
        with connect(f"{srv.ws_url}/ws/lidar/livox", max_size=2**24) as ws:
            calibrate(srv, "livox", ws, empty)
        document = httpx.get(f"{srv.url}/api/sensors/livox/calibration", timeout=30).json()
    arrays = document["background"]["arrays"]
    for name, index, value, named in (("spread", 7, math.nan, "'spread'[7] is nan"),
                                      ("spread", 0, -1.0, "'spread'[0] is -1.0"),
                                      ("params", 7, math.nan, "background.params.min_range"),
                                      ("params", 6, math.inf, "background.params.neighbourhood"),
                                      ("room_points", 4, 1e30, "'room_points'[4]")):
        data = list(arrays[name]["data"])
        data[index] = value
        bad = dict(document, background=dict(document["background"],
                                              arrays=dict(arrays, **{name: dict(arrays[name], data=data)})))
        r = httpx.put(f"{srv.url}/api/sensors/livox/calibration", content=json.dumps(bad),
                      headers={"Content-Type": "application/json"}, timeout=30)
        assert r.status_code == 422 and named in r.json()["detail"], (name, r.text[:300])
    assert np.isfinite(np.asarray(arrays["spread"]["data"], dtype=float)).all()


def test_a_replayed_session_says_its_profile_and_calibrates_for_it(tmp_path):
    """``--source replay:SESSION.npz`` of a Mid-360 session: its profile goes to the session, and
    the calibration from its empty prefix is the profile's spherical one."""
    from formats.profiles import PROFILES
    from server.sources import make_source

    empty, people, _ = mid360()
    frames = empty + people
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in frames])])
    np.savez(tmp_path / "m.npz", points=np.concatenate(frames), frame_offsets=offsets,
             timestamps=np.arange(len(frames)) / 10.0, empty_frames=len(empty),
             sensor_profile=np.array(PROFILES["mid360"].to_json()))
    source = make_source(f"replay:{tmp_path / 'm.npz'}", "rp")
    assert source.profile == "mid360"
    app = create_app(Settings(port=0, data_dir=tmp_path / "data"), estimator_factory=fake_factory(), sources=[source])
    with ServerThread(app) as srv:
        assert wait_until(lambda: ((sensor_info(srv, "rp") or {}).get("capture") or {}).get("status") == "done", 30)
        assert sensor_info(srv, "rp")["profile"] == "mid360"
        document = httpx.get(f"{srv.url}/api/sensors/rp/calibration?background=false").json()
    assert document["background"]["kind"] == "spherical"
    assert document["parameters"]["background"]["pattern_from"] == "profile"


def test_movin_send_names_the_profile_on_the_ingest_url():
    from sensors.send import Sender, ingest_url

    assert ingest_url("ws://h:8000", "front", "mid360") == "ws://h:8000/ws/lidar/front?profile=mid360"
    assert ingest_url("ws://h:8000/ws/lidar/x?token=t", "x", "d455") == "ws://h:8000/ws/lidar/x?token=t&profile=d455"
    assert ingest_url("ws://h:8000", "front") == "ws://h:8000/ws/lidar/front"

    class Source:
        name, live, rate_hz, profile = "sim:x", False, 20.0, "mlx"

    assert Sender(Source(), "ws://h:8000", "s").endpoint.endswith("/ws/lidar/s?profile=mlx")  # the source's own
    assert Sender(Source(), "ws://h:8000", "s", profile="vlp16").endpoint.endswith("?profile=vlp16")
