"""The server end to end: a real uvicorn on loopback (ephemeral port), real WebSocket clients.

The estimator is a test double (tests/server_doubles.py); everything else is the production code:
protocol, sessions, the real segmenter and calibration store, REST, auth. A module-wide "good"
sensor streams a walking person at 20 Hz the whole time, and every robustness test checks, by
counting, that it went on while another connection misbehaved (``Unharmed``); that it also kept its
rate is timed by one slow test (``test_good_keeps_its_rate_while_others_misbehave``).
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from server_doubles import fake_factory, scene, sensor_info, wait_until
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from formats.protocol import decode_message, encode_lidar_frame
from server.app import create_app
from server.main import ServerThread
from server.settings import Settings

pytestmark = pytest.mark.timeout(60)


def _frame(points, t=None) -> bytes:
    return encode_lidar_frame(time.time() if t is None else t, points)



def _open(url: str, **kw):
    """A connection kept open across statements (connect() wants a ``with`` otherwise)."""
    return connect(url, **kw).__enter__()




class Feeder:
    """Sends frames to /ws/lidar/{sensor} at ``hz`` on a thread until stopped."""

    def __init__(self, ws, frames, hz=20.0):
        self.ws, self.frames, self.hz = ws, frames, hz
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        due = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.ws.send(_frame(self.frames[self.sent % len(self.frames)]))
            except ConnectionClosed:
                return
            self.sent += 1
            due += 1.0 / self.hz
            self._stop.wait(max(0.0, due - time.perf_counter()))

    def stop(self):
        self._stop.set()
        self._thread.join(2)


def calibrate(srv, sensor, ws, sc, token=None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    ws.send(_frame(sc.empty[0]))
    assert wait_until(lambda: sensor_info(srv, sensor) is not None)  # the session exists: no start-up burst
    for k, f in enumerate(sc.empty[1:5], start=2):  # one at a time: none is dropped as a burst
        ws.send(_frame(f))
        assert wait_until(lambda k=k: (sensor_info(srv, sensor) or {}).get("frames_processed", 0) >= k)
    r = httpx.post(f"{srv.url}/api/sensors/{sensor}/calibration/ground", json={"frames": 5}, headers=headers)
    assert r.status_code == 200, r.text
    feeder = Feeder(ws, sc.empty, hz=40)
    try:
        r = httpx.post(f"{srv.url}/api/sensors/{sensor}/calibration/background",
                       json={"frames": 8, "timeout_s": 20}, headers=headers, timeout=30)
    finally:
        feeder.stop()
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "done" and r.json()["calibration"]["background"] == {"kind": "beam"}


class PoseCounter:
    """Reads /ws/pose/{sensor} on a thread and keeps the arrival time of every pose."""

    def __init__(self, srv, sensor, fmt="json"):
        self.ws = _open(f"{srv.ws_url}/ws/pose/{sensor}?format={fmt}")
        self.skeleton = decode_message(self.ws.recv(timeout=5))
        self.arrivals: list[float] = []
        self.messages: list[dict] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        try:
            for raw in self.ws:
                self.arrivals.append(time.monotonic())
                self.messages.append(decode_message(raw))
        except ConnectionClosed:
            pass

    def since(self, t0: float) -> int:
        return sum(1 for t in list(self.arrivals) if t >= t0)

    def close(self):
        self.ws.close()
        self._thread.join(2)


@pytest.fixture(scope="module")
def sc():
    return scene()


@pytest.fixture(scope="module")
def live(tmp_path_factory, sc):
    """A server with sensor 'good' calibrated, fed at 20 Hz and watched by a pose client."""
    settings = Settings(port=0, data_dir=tmp_path_factory.mktemp("movin"), max_points=20000, capture_timeout_s=1.0)
    srv = ServerThread(create_app(settings, estimator_factory=fake_factory())).start()
    ws = _open(f"{srv.ws_url}/ws/lidar/good", max_size=None)
    calibrate(srv, "good", ws, sc)
    counter = PoseCounter(srv, "good")
    feeder = Feeder(ws, sc.people, hz=20)
    assert wait_until(lambda: len(counter.arrivals) >= 5)
    yield srv, feeder, counter
    feeder.stop()
    counter.close()
    ws.close()
    srv.stop()


class Unharmed:
    """Counts that 'good' went on while a test misbehaved elsewhere: every frame it received by the
    check was processed or counted as dropped, its client still gets poses, the server is healthy.
    Nothing here depends on how fast the machine is (the waits are deadlines, not rates)."""

    def __init__(self, live):
        self.srv, self.feeder, self.counter = live

    def check(self):
        received = sensor_info(self.srv, "good")["frames_in"]
        poses = len(self.counter.messages)

        def drained():
            info = sensor_info(self.srv, "good")
            return info["frames_processed"] + info["frames_dropped"] >= received

        assert wait_until(drained, 20), f"'good' did not get through the {received} frames it received"
        assert wait_until(lambda: len(self.counter.messages) > poses, 20), "'good' stopped sending poses"
        assert httpx.get(f"{self.srv.url}/api/health").json()["status"] == "ok"


class RateWatch:
    """Times that 'good' kept its rate and dropped nothing meanwhile (the slow test only)."""

    def __init__(self, live):
        self.srv, self.feeder, self.counter = live
        self.t0 = time.monotonic()
        self.sent0 = self.feeder.sent
        self.dropped0 = sensor_info(self.srv, "good")["frames_dropped"]

    def check(self):
        sent = self.feeder.sent - self.sent0
        wait_until(lambda: self.counter.since(self.t0) >= 0.8 * sent, 2)  # the last frames through
        elapsed = time.monotonic() - self.t0
        sent = self.feeder.sent - self.sent0
        got = self.counter.since(self.t0)
        assert sent >= 0.8 * 20 * (elapsed - 0.1), f"feeder fell behind: {sent} frames in {elapsed:.2f} s"
        assert got >= 0.8 * sent, f"'good' got {got} poses for {sent} frames in {elapsed:.2f} s"
        assert sensor_info(self.srv, "good")["frames_dropped"] == self.dropped0


def _never_reading_pose_client(srv) -> socket.socket:
    """A pose client of 'good' with a tiny receive buffer that will never read."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", srv.port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET /ws/pose/good HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    return sock


@pytest.mark.slow
def test_good_keeps_its_rate_while_others_misbehave(live, sc):
    """Timed, so slow (CI runs it): a client that never reads and a flooding driver at once, while
    'good' keeps 20 Hz with no drops."""
    srv = live[0]
    watch = RateWatch(live)
    sock = _never_reading_pose_client(srv)
    try:
        with connect(f"{srv.ws_url}/ws/lidar/flood2") as ws:
            for _ in range(60):
                ws.send(_frame(sc.empty[0][:50]))
            assert wait_until(lambda: watch.feeder.sent >= watch.sent0 + 40, 10)  # 2 s of 'good' meanwhile
        watch.check()
    finally:
        sock.close()


# --- streaming -----------------------------------------------------------------------------------


def test_stream_skeleton_then_poses_json_and_binary(live):
    srv, feeder, counter = live
    skel = counter.skeleton
    assert skel["type"] == "skeleton" and len(skel["joint_names"]) == 22 and skel["parents"][0] == -1
    assert len(skel["tpose_rotations"]) == 22 and skel["quaternion_order"] == "xyzw"
    binary = PoseCounter(srv, "good", fmt="binary")
    try:
        assert binary.skeleton == skel  # the same message in both encodings
        assert wait_until(lambda: len(binary.messages) >= 5)
        messages = list(binary.messages)
        seqs = [m["seq"] for m in messages]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        m = messages[-1]
        assert m["type"] == "pose" and len(m["rotations"]) == 22 and len(m["offsets"]) == 22
        assert set(m["latency_ms"]) >= {"queue", "segment", "model", "total"}
        # the fake estimator puts the pelvis at the person's sampled centroid, rotations identity; on
        # the wire, root_position is joint 0, so FK through offsets[1] lands on the pelvis
        pelvis = np.median([np.add(b["root_position"], b["offsets"][1]) for b in messages], axis=0)
        assert 0.2 < pelvis[1] < 1.6 and 2.0 < pelvis[2] < 4.5, pelvis
        assert abs(time.time() - m["timestamp"]) < 2.0  # the ingest timestamp, echoed
        by_seq = {c["seq"]: c for c in counter.messages}
        assert any(s in by_seq and by_seq[s]["root_position"] == b["root_position"] for s, b in
                   ((b["seq"], b) for b in messages)), "json and binary clients see the same poses"
    finally:
        binary.close()


def test_unknown_format_and_bad_sensor_name_get_errors(live):
    srv = live[0]
    with connect(f"{srv.ws_url}/ws/pose/good?format=xml") as ws:
        error = json.loads(ws.recv(timeout=5))
        assert error["type"] == "error" and "unknown format 'xml'" in error["message"]
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1003
    with connect(f"{srv.ws_url}/ws/lidar/.hidden") as ws:
        assert "does not match" in json.loads(ws.recv(timeout=5))["message"]


# --- ingest robustness ---------------------------------------------------------------------------


BAD_FRAMES = [
    (b"\x00\x01garbage bytes that are not a frame", "bad magic"),
    (b"MOVL\x01\x00", "truncated header: 6 bytes"),
    (struct.pack("<4sHHdI", b"MOVL", 1, 0, 1.0, 10) + b"\x00" * 116,
     "point count says 10 (120 bytes) but payload holds 116"),
    (struct.pack("<4sHHdI", b"MOVL", 2, 0, 1.0, 0), "unsupported version 2"),
    (encode_lidar_frame(1.0, np.array([[1, 2, 3], [np.nan, 0, 0]], np.float32)),
     "non-finite coordinates at point index 1"),
    (encode_lidar_frame(1.0, np.array([[1, np.inf, 3]], np.float32)), "non-finite coordinates at point index 0"),
    (struct.pack("<4sHHdI", b"MOVL", 1, 0, float("nan"), 0), "timestamp must be finite"),
    (struct.pack("<4sHHdI", b"MOVL", 1, 0, 1.0, 50000), "too many points: 50000 (max 20000)"),
    ("not json at all", "bad JSON"),
    ('{"timestamp": 1.0}', "missing key 'points'"),
    ('{"timestamp": 1.0, "points": [[1, 2]]}', "points[0] must be [x, y, z]"),
    ('{"timestamp": 1.0, "points": [[1, 2, NaN]]}', "non-finite coordinates"),
]


def test_malformed_frames_are_answered_and_the_session_goes_on(live, sc):
    srv = live[0]
    watch = Unharmed(live)
    with connect(f"{srv.ws_url}/ws/lidar/bad") as ws:
        for payload, expected in BAD_FRAMES:
            ws.send(payload)
            error = json.loads(ws.recv(timeout=5))
            assert error["type"] == "error" and expected in error["message"], (expected, error)
        ws.send(_frame(sc.empty[0]))
        ws.send(json.dumps({"timestamp": 2.0, "points": sc.empty[1][:100].tolist()}))
        assert wait_until(lambda: sensor_info(srv, "bad")["frames_processed"] == 2)
        assert sensor_info(srv, "bad")["frames_rejected"] == len(BAD_FRAMES)
    metrics = httpx.get(f"{srv.url}/api/metrics").text
    assert f'movin_frames_dropped_total{{reason="invalid",sensor="bad"}} {len(BAD_FRAMES)}' in metrics
    watch.check()


def test_a_100_mb_frame_is_refused_unread(live):
    srv = live[0]
    watch = Unharmed(live)
    # A separate process sends it, as a real client would: masking 100 MB in this process would
    # starve the server threads that share its interpreter and spoil the rate check.
    script = f"""
import struct, sys
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
big = struct.pack("<4sHHdI", b"MOVL", 1, 0, 1.0, 100 * 2**20 // 12) + bytes(100 * 2**20)
with connect("{srv.ws_url}/ws/lidar/huge", max_size=None, close_timeout=2) as ws:
    try:
        ws.send(big)
        ws.recv(timeout=5)
    except (ConnectionClosed, OSError):
        pass
    closed = ws.protocol.close_rcvd
    print("CLOSE", None if closed is None else closed.code, None if closed is None else closed.reason)
"""
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    line = next(x for x in run.stdout.splitlines() if x.startswith("CLOSE"))
    # None when the reset beat the close frame to the client (it was still writing)
    assert line == "CLOSE None None" or line.startswith("CLOSE 1009 frame with 104857620 bytes exceeds limit"), line
    # The same, deterministic: a frame header announcing 100 MB is enough to be refused.
    sock = _raw_websocket(srv, "/ws/lidar/huge")
    sock.sendall(struct.pack("!BBQ", 0x82, 0x80 | 127, 100 * 2**20) + os.urandom(4))
    sock.settimeout(5)
    reply = sock.recv(256)
    sock.close()
    assert reply[0] == 0x88 and struct.unpack("!H", reply[2:4])[0] == 1009, reply  # close, message too big
    assert b"exceeds limit" in reply
    info = sensor_info(srv, "huge")
    assert info["frames_in"] == 0 and info["clients"].get("ingest", 0) == 0
    watch.check()


def _raw_websocket(srv, path: str) -> socket.socket:
    """A hand-made WebSocket handshake, so a test can misbehave below the client library."""
    sock = socket.create_connection(("127.0.0.1", srv.port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    response = b""
    while b"\r\n\r\n" not in response:
        response += sock.recv(1)
    assert b" 101 " in response.split(b"\r\n")[0], response
    return sock


def test_a_client_that_disconnects_mid_frame(live, sc):
    srv = live[0]
    watch = Unharmed(live)
    sock = _raw_websocket(srv, "/ws/lidar/cut")
    payload = _frame(sc.empty[0])
    mask = os.urandom(4)
    header = struct.pack("!BBQ", 0x82, 0x80 | 127, len(payload)) + mask
    masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload[:5000]))
    sock.sendall(header + masked)  # half a frame, then gone
    sock.close()
    assert wait_until(lambda: (sensor_info(srv, "cut") or {}).get("clients", {}).get("ingest", 0) == 0)
    with connect(f"{srv.ws_url}/ws/lidar/cut") as ws:  # the sensor takes a new connection
        ws.send(_frame(sc.empty[0]))
        assert wait_until(lambda: sensor_info(srv, "cut")["frames_processed"] == 1)
    watch.check()


def test_a_pose_client_that_never_reads(live):
    srv = live[0]
    watch = Unharmed(live)
    sock = _never_reading_pose_client(srv)
    try:
        poses = len(watch.counter.messages)  # ...and never reads, while 'good' streams 40 poses
        assert wait_until(lambda: len(watch.counter.messages) >= poses + 40, 20)
        clients = sensor_info(srv, "good")["clients"]
        assert clients.get("pose", 0) >= 2  # it is connected, the fixture's client too
        watch.check()
    finally:
        sock.close()


def test_rate_limit_drops_and_reports(live, sc):
    srv = live[0]
    watch = Unharmed(live)
    small = sc.empty[0][:50]
    with connect(f"{srv.ws_url}/ws/lidar/flood") as ws:
        for _ in range(60):
            ws.send(_frame(small))  # burst 20, 60/s: most of these are over the limit
        error = json.loads(ws.recv(timeout=5))
        assert "rate limit" in error["message"]
    metrics = httpx.get(f"{srv.url}/api/metrics").text
    key = 'movin_frames_dropped_total{reason="rate",sensor="flood"}'
    line = next(x for x in metrics.splitlines() if x.startswith(key))
    assert float(line.split()[-1]) >= 30
    watch.check()


def test_a_new_driver_takes_over_thesensor_info(live, sc):
    srv = live[0]
    first = _open(f"{srv.ws_url}/ws/lidar/takeover")
    first.send(_frame(sc.empty[0]))
    assert wait_until(lambda: (sensor_info(srv, "takeover") or {}).get("frames_processed") == 1)
    with connect(f"{srv.ws_url}/ws/lidar/takeover") as second:
        second.send(_frame(sc.empty[0]))
        first.send(_frame(sc.empty[0]))
        assert "took over" in json.loads(first.recv(timeout=5))["message"]
        with pytest.raises(ConnectionClosed):
            first.recv(timeout=5)
        assert first.protocol.close_rcvd.code == 4409
        second.send(_frame(sc.empty[0]))
        assert wait_until(lambda: sensor_info(srv, "takeover")["frames_processed"] == 3)


# --- REST ----------------------------------------------------------------------------------------


def test_health_sensors_metrics(live):
    srv = live[0]
    health = httpx.get(f"{srv.url}/api/health").json()
    assert health["status"] == "ok" and health["protocol"] == 1
    sensors = {s["sensor"]: s for s in httpx.get(f"{srv.url}/api/sensors").json()}
    assert sensors["good"]["state"] == "tracking" and sensors["good"]["calibrated"]
    assert sensors["good"]["clients"]["pose"] >= 1 and sensors["good"]["clients"]["ingest"] == 1
    r = httpx.get(f"{srv.url}/api/metrics")
    assert r.headers["content-type"].startswith("text/plain")
    for needle in ('movin_frames_in_total{sensor="good"}', 'stage="total"', "movin_clients{",
                   'movin_session_state{sensor="good",state="tracking"} 1'):
        assert needle in r.text
    assert httpx.get(f"{srv.url}/api/sensors/nope").status_code == 404
    assert httpx.get(f"{srv.url}/openapi.json").json()["info"]["title"] == "MOVIN"


def test_calibration_rest_round_trip(live, sc):
    srv = live[0]
    base = f"{srv.url}/api/sensors"
    assert httpx.get(f"{base}/rt/calibration").status_code == 404
    assert httpx.post(f"{base}/rt/calibration/ground", json={}).status_code == 404  # not connected
    doc = httpx.get(f"{base}/good/calibration").json()
    assert doc["format"] == "movin-calibration" and doc["background"]["kind"] == "beam"
    with connect(f"{srv.ws_url}/ws/lidar/rt") as ws:
        ws.send(_frame(sc.empty[0]))
        assert wait_until(lambda: (sensor_info(srv, "rt") or {}).get("frames_processed") == 1)
        r = httpx.post(f"{base}/rt/calibration/background", json={"frames": 3, "wait": False})
        assert r.status_code == 409 and "ground" in r.json()["detail"]
        bad = dict(doc, T_world_sensor=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 2]])
        r = httpx.put(f"{base}/rt/calibration", json=bad)
        assert r.status_code == 422 and "T_world_sensor" in r.json()["detail"]
        r = httpx.put(f"{base}/rt/calibration", json=doc)
        assert r.status_code == 200 and r.json()["state"] == "tracking", r.text
        assert httpx.get(f"{base}/rt/calibration").json()["sensor_id"] == "rt"
        r = httpx.post(f"{base}/rt/calibration/ground", json={"frames": 0})
        assert r.status_code == 422  # below the bound
        r = httpx.post(f"{base}/rt/calibration/ground", json={"frames": 1, "distance_threshold": 0.03})
        assert r.status_code == 200 and abs(r.json()["ground"]["height"] - 1.3) < 0.05
        r = httpx.post(f"{base}/rt/calibration/background", json={"frames": 50, "wait": False})
        assert r.status_code == 202 and r.json()["status"] == "capturing"
        assert httpx.get(f"{base}/rt/calibration/background").json()["status"] == "capturing"
        assert httpx.delete(f"{base}/rt/calibration").status_code == 409  # capture running
    assert wait_until(lambda: httpx.get(f"{base}/rt/calibration/background").json()["status"] == "failed", 15)
    assert httpx.delete(f"{base}/rt/calibration").status_code == 204
    assert httpx.get(f"{base}/rt/calibration").status_code == 404
    assert sensor_info(srv, "rt")["state"] == "uncalibrated"


def test_calibration_survives_a_restart(tmp_path, sc):
    settings = Settings(port=0, data_dir=tmp_path)
    with ServerThread(create_app(settings, estimator_factory=fake_factory())) as srv:
        with connect(f"{srv.ws_url}/ws/lidar/keep") as ws:
            calibrate(srv, "keep", ws, sc)
    assert (tmp_path / "calibrations" / "keep.json").exists()
    with ServerThread(create_app(settings, estimator_factory=fake_factory())) as srv:
        assert httpx.get(f"{srv.url}/api/sensors/keep/calibration").json()["ground"] is not None
        counter = PoseCounter(srv, "keep")
        try:
            with connect(f"{srv.ws_url}/ws/lidar/keep") as ws:
                assert sensor_info(srv, "keep")["state"] == "tracking"
                for f in sc.people[:5]:
                    ws.send(_frame(f))
                assert wait_until(lambda: len(counter.messages) >= 3)
        finally:
            counter.close()


# --- security ------------------------------------------------------------------------------------


def test_token_guards_writes_and_ingest(tmp_path, sc):
    settings = Settings(port=0, data_dir=tmp_path, token="s3cret")
    with ServerThread(create_app(settings, estimator_factory=fake_factory())) as srv:
        assert httpx.get(f"{srv.url}/api/health").status_code == 200  # reads stay open
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic s3cret"}):
            r = httpx.delete(f"{srv.url}/api/sensors/x/calibration", headers=headers)
            assert r.status_code == 401 and r.json() == {"detail": "Unauthorized"}
        assert httpx.delete(f"{srv.url}/api/sensors/x/calibration?token=wrong").status_code == 401
        assert httpx.delete(f"{srv.url}/api/sensors/x/calibration",
                            headers={"Authorization": "Bearer s3cret"}).status_code == 404
        for url in (f"{srv.ws_url}/ws/lidar/x", f"{srv.ws_url}/ws/lidar/x?token=nope"):
            with connect(url) as ws:
                with pytest.raises(ConnectionClosed):
                    ws.recv(timeout=5)
                assert ws.protocol.close_rcvd.code == 1008 and ws.protocol.close_rcvd.reason == ""
        with connect(f"{srv.ws_url}/ws/lidar/x?token=s3cret") as ws:
            ws.send(_frame(sc.empty[0]))
            assert wait_until(lambda: (sensor_info(srv, "x") or {}).get("frames_processed") == 1)
        with connect(f"{srv.ws_url}/ws/lidar/y", additional_headers={"Authorization": "Bearer s3cret"}) as ws:
            ws.send(_frame(sc.empty[0]))
            assert wait_until(lambda: (sensor_info(srv, "y") or {}).get("frames_processed") == 1)


# --- sources -------------------------------------------------------------------------------------


def test_replay_source_calibrates_from_its_empty_prefix_and_streams(tmp_path, sc):
    from server.sources import make_source

    frames = sc.empty[:8] + sc.people[:40]
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in frames])])
    np.savez(tmp_path / "s.npz", points=np.concatenate(frames), frame_offsets=offsets,
             timestamps=np.arange(len(frames)) / 20.0, empty_frames=8)
    source = make_source(f"replay:{tmp_path / 's.npz'}", "rp")
    app = create_app(Settings(port=0, data_dir=tmp_path), estimator_factory=fake_factory(), sources=[source])
    with ServerThread(app) as srv:
        counter = PoseCounter(srv, "rp")
        try:
            assert wait_until(lambda: len(counter.arrivals) >= 12, 10)
            info = sensor_info(srv, "rp")
            assert info["state"] == "tracking" and info["capture"]["status"] == "done"
            assert info["source"].startswith("replay:")
            with connect(f"{srv.ws_url}/ws/lidar/rp") as ws:  # a driver may not hijack a source's sensor
                assert "fed by the server's source" in json.loads(ws.recv(timeout=5))["message"]
        finally:
            counter.close()
        gaps = np.diff(counter.arrivals[-10:])
        assert 0.03 < float(np.median(gaps)) < 0.08  # the recorded 20 Hz timing


def test_replay_of_a_recording_uses_the_recorded_calibration(tmp_path, sc):
    from calibration.calibrator import Calibrator
    from formats.recording import Recorder
    from server.hub import FrameResult
    from server.sources import make_source

    calibration = Calibrator(tmp_path / "elsewhere").fit("cam", sc.empty[:5], ground=True, background=True)
    recorder = Recorder(tmp_path / "take.mcap", "cam")
    for i, f in enumerate(sc.people[:20]):
        recorder.offer(FrameResult("cam", i, 100.0 + i / 20, f, None, None, None, {"total": 0.0}, "tracking",
                                   calibration=calibration))
    recorder.stop()
    source = make_source(f"replay:{tmp_path / 'take.mcap'}", "cam")
    data = tmp_path / "data"
    app = create_app(Settings(port=0, data_dir=data), estimator_factory=fake_factory(), sources=[source])
    with ServerThread(app) as srv:
        counter = PoseCounter(srv, "cam")
        try:
            assert wait_until(lambda: len(counter.arrivals) >= 10, 10)
        finally:
            counter.close()
        doc = httpx.get(f"{srv.url}/api/sensors/cam/calibration").json()
        assert abs(doc["ground"]["height"] - 1.3) < 0.05 and sensor_info(srv, "cam")["state"] == "tracking"
    assert not (data / "calibrations" / "cam.json").exists()  # a replay does not overwrite the sensor's own
    with pytest.raises(ValueError, match="no such file"):
        make_source(f"replay:{tmp_path / 'missing.mcap'}", "cam")
    (tmp_path / "junk.mcap").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.mcap"):
        make_source(f"replay:{tmp_path / 'junk.mcap'}", "cam")
