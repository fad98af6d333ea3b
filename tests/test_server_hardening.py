"""No door where one client can hurt the others.

Each test is one of eight holes, attacked on a real uvicorn on loopback (ephemeral
port) the way a hostile or broken client would, below the client libraries where it has to be
(raw sockets). The estimator is the test double of tests/server_doubles.py; the rest is production
code. Timeouts are set to a second or so here, so the tests wait for events, not for the defaults.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import re
import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_doubles import Feeder, fake_factory, scene, sensor_info, wait_until
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from calibration.errors import CalibrationError
from calibration.store import Calibration
from formats.protocol import DEFAULT_MAX_POINTS, ProtocolError, decode_lidar_json, encode_lidar_frame
from server.app import create_app
from server.ingest import TokenBucket
from server.main import ServerThread
from server.settings import Settings

pytestmark = pytest.mark.timeout(60)

TOKEN = "s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOT = Path(__file__).resolve().parents[1]


# --- helpers ---------------------------------------------------------------------------------------




def _frame(points, t=None) -> bytes:
    return encode_lidar_frame(time.time() if t is None else t, points)


class _Errors(logging.Handler):
    """Collects ERROR records (tracebacks) of the server's and uvicorn's loggers."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def __enter__(self):
        for name in ("uvicorn.error", "server", "movin"):
            logging.getLogger(name).addHandler(self)
        return self

    def __exit__(self, *exc):
        for name in ("uvicorn.error", "server", "movin"):
            logging.getLogger(name).removeHandler(self)


def _server(tmp_path, **settings):
    settings.setdefault("data_dir", tmp_path)
    return ServerThread(create_app(Settings(port=0, **settings), estimator_factory=fake_factory()))


def _raw(srv, rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket()
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", srv.port))
    sock.settimeout(10)
    return sock


def _handshake(path: str) -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    return (f"GET {path} HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()


def _read_until_closed(sock: socket.socket, timeout: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and how long that took."""
    t0 = time.monotonic()
    sock.settimeout(timeout)
    data = b""
    while True:
        chunk = sock.recv(65536)
        if not chunk:
            return data, time.monotonic() - t0
        data += chunk


def _status(data: bytes) -> int:
    return int(data.split(b" ", 2)[1])


@pytest.fixture(scope="module")
def sc():
    return scene()


# --- 1. authentication before the body, a body limit per route --------------------------------------


def test_an_unauthenticated_50_mb_put_is_refused_before_its_body(tmp_path):
    with _server(tmp_path, token=TOKEN) as srv, _Errors() as errors:
        sock = _raw(srv)
        # 50 MB announced, 1 KB sent: the answer must not wait for the other 49.999 MB.
        sock.sendall(b"PUT /api/sensors/x/calibration HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 52428800\r\n\r\n" + b"[" * 1024)
        data, _ = _read_until_closed(sock, 5)
        sock.close()
        assert _status(data) == 401 and data.endswith(b'{"detail": "Unauthorized"}'), data[:300]
        assert b"connection: close" in data.lower()
        # A small deeply nested body: 401 too (the token is checked first), not the parser's 400.
        r = httpx.put(f"{srv.url}/api/sensors/x/calibration", content=b"[" * 100_000 + b"]" * 100_000,
                      headers={"content-type": "application/json"})
        assert r.status_code == 401
        # With the token, a body over the route's limit gets 413 at once, unread.
        sock = _raw(srv)
        sock.sendall(b"PUT /api/sensors/x/calibration HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer s3cret\r\n"
                     b"Content-Length: 52428800\r\n\r\n{")
        data, _ = _read_until_closed(sock, 5)
        sock.close()
        assert _status(data) == 413 and b"limit of PUT /api/sensors/x/calibration" in data, data[:300]
        assert httpx.get(f"{srv.url}/api/health").status_code == 200
    assert not errors.records


def test_a_chunked_body_is_counted_against_the_route_limit(tmp_path):
    headers = {**AUTH, "content-type": "application/json"}
    with _server(tmp_path, token=TOKEN, max_body_bytes=1000, max_calibration_bytes=5000) as srv:
        def chunked(n_bytes):
            yield b"{"
            for _ in range(n_bytes // 100):
                yield b" " * 100
            yield b"}"

        r = httpx.post(f"{srv.url}/api/sensors/x/calibration/ground", content=chunked(3000), headers=headers)
        assert r.status_code == 413 and "over 1000 bytes" in r.json()["detail"]
        r = httpx.post(f"{srv.url}/api/sensors/x/calibration/ground", content=chunked(500), headers=headers)
        assert r.status_code == 404  # within the limit: parsed, valid, and the sensor is not connected
        # The calibration route has its own, larger limit.
        r = httpx.put(f"{srv.url}/api/sensors/x/calibration", content=chunked(3000), headers=headers)
        assert r.status_code == 422
        r = httpx.put(f"{srv.url}/api/sensors/x/calibration", content=chunked(6000), headers=headers)
        assert r.status_code == 413


async def _asgi_call(app, method, path, body_parts, headers=()):
    """Drive an ASGI app by hand; returns (status, body, how many body messages it pulled)."""
    pulled = 0
    parts = list(body_parts)

    async def receive():
        nonlocal pulled
        pulled += 1
        if parts:
            chunk = parts.pop(0)
            return {"type": "http.request", "body": chunk, "more_body": bool(parts)}
        return {"type": "http.disconnect"}

    sent = []

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "method": method, "path": path, "query_string": b"",
             "headers": [(k.lower().encode(), v.encode()) for k, v in headers]}
    await app(scope, receive, send)
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return status, body, pulled


def test_request_guard_reads_no_body_without_the_token_and_stops_at_the_limit():
    import asyncio

    from server.limits import BodyLimit, RequestGuard

    reached = []

    async def app(scope, receive, send):
        message = await receive()
        reached.append(message["body"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    guard = RequestGuard(app, token=TOKEN, max_body_bytes=10, limits=[BodyLimit("PUT", r"/big", 100)])
    run = asyncio.run
    status, _, pulled = run(_asgi_call(guard, "POST", "/x", [b"a" * 5] * 1000))
    assert (status, pulled, reached) == (401, 0, [])  # no token: not one body message read
    status, _, pulled = run(_asgi_call(guard, "POST", "/x", [b"a" * 5] * 1000, [("Authorization", "Bearer s3cret")]))
    # 15 bytes > 10: refused there, unseen by the route; the rest is read and dropped after the
    # answer (server.limits.LINGER_BYTES), so closing does not reset the connection under it.
    assert status == 413 and pulled == 1000 and reached == []
    status, _, _ = run(_asgi_call(guard, "PUT", "/big", [b"a" * 5] * 10, [("Authorization", "Bearer s3cret")]))
    assert status == 200 and reached == [b"a" * 50]  # the route got the whole body, once
    status, _, _ = run(_asgi_call(guard, "GET", "/x", [b""]))
    assert status == 200  # reads stay open
    reached.clear()
    status, _, pulled = run(_asgi_call(guard, "POST", "/x", [b"a"], [("Authorization", "Bearer s3cret"),
                                                                    ("Content-Length", "11")]))
    assert status == 413 and reached == []  # a declared length over the limit: refused, the route never sees it
    status, _, pulled = run(_asgi_call(guard, "POST", "/x", [b"a"], [("Authorization", "Bearer s3cret"),
                                                                    ("Content-Length", "11"),
                                                                    ("Expect", "100-continue")]))
    assert status == 413 and pulled == 0  # a client waiting for "100 Continue": nothing read, not invited


# --- 2. JSON ingest cannot take the interpreter from other sensors ----------------------------------


def test_token_bucket_charges_a_cost_and_says_how_long_towait_until():
    now = [0.0]
    bucket = TokenBucket(1000, 2000, clock=lambda: now[0])
    assert bucket.take(1500) and not bucket.take(1000)
    assert bucket.delay(1000) == pytest.approx(0.5)
    now[0] = 0.5  # 500 back: 1000 in the bucket
    assert bucket.delay(1000) == 0.0
    assert bucket.take(1000) and not bucket.take(1)


def test_json_over_the_size_limit_is_refused_and_over_the_budget_waits(tmp_path, sc):
    points = sc.empty[1][:300].astype(np.float64).round(2)
    small = json.dumps({"timestamp": 1.0, "points": points.tolist()})  # ~7 KB
    assert 5000 < len(small) < 8000
    with _server(tmp_path, max_json_bytes=8000, json_bytes_per_s=10_000) as srv:
        with connect(f"{srv.ws_url}/ws/lidar/j") as ws:
            ws.send(json.dumps({"timestamp": 0.5, "points": sc.empty[1][:2000].tolist()}))  # > 8000
            error = json.loads(ws.recv(timeout=5))
            assert "over max_json_bytes (8000)" in error["message"] and "binary MOVL" in error["message"]
            t0 = time.monotonic()
            for _ in range(4):  # the burst (10,000: one second) pays for one; 10,000 a second for the rest
                ws.send(small)
            assert wait_until(lambda: (sensor_info(srv, "j") or {}).get("frames_processed") == 4)
            assert time.monotonic() - t0 >= (4 * len(small) - 10_000) / 10_000 - 0.05  # read no faster
            info = sensor_info(srv, "j")
            assert info["frames_rejected"] == 1 and info["frames_dropped"] == 0  # slowed down, not dropped
            ws.send(_frame(sc.empty[0]))  # binary frames do not pay the JSON budget
            assert wait_until(lambda: sensor_info(srv, "j")["frames_processed"] == 5)


# --- 3. timeouts for incomplete requests, a cap on connections ------------------------------------


def test_requests_that_never_complete_are_closed(tmp_path):
    with _server(tmp_path, token=TOKEN, request_timeout_s=1.0) as srv, _Errors() as errors:
        headers_never_end = _raw(srv)
        headers_never_end.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        body_never_arrives = _raw(srv)
        body_never_arrives.sendall(b"POST /api/sensors/x/calibration/ground HTTP/1.1\r\nHost: x\r\n"
                                   b"Authorization: Bearer s3cret\r\nContent-Length: 100\r\n\r\n{")
        silent = _raw(srv)  # connects and sends nothing
        for sock in (headers_never_end, body_never_arrives, silent):
            data, took = _read_until_closed(sock, 10)
            sock.close()
            assert took < 5 and _status(data) == 408, (data[:200], took)
        # a keep-alive connection that completes its requests is not cut
        with httpx.Client(base_url=srv.url) as client:
            for _ in range(3):
                assert client.get("/api/health").status_code == 200
                time.sleep(0.5)
    assert not errors.records


def test_over_the_connection_cap_a_new_client_is_refused_and_sensors_go_on(tmp_path, sc):
    with _server(tmp_path, max_connections=4) as srv, _Errors() as errors:
        sensor = connect(f"{srv.ws_url}/ws/lidar/keep").__enter__()
        sensor.send(_frame(sc.empty[0]))
        assert wait_until(lambda: (sensor_info(srv, "keep") or {}).get("frames_processed") == 1)
        idle = [_raw(srv) for _ in range(3)]  # with the sensor: 4 open
        assert wait_until(lambda: srv.connections == 4)
        refused = _raw(srv)
        data, _ = _read_until_closed(refused, 5)
        assert _status(data) == 503 and b"too many connections (max 4)" in data
        with pytest.raises(InvalidStatus) as info:
            connect(f"{srv.ws_url}/ws/pose/keep", open_timeout=5)
        assert info.value.response.status_code == 503
        session = srv.app.state.movin.session("keep")  # read in process: the cap refuses a REST call now
        for i in range(5):  # the sensor already connected streams on, a frame at a time
            sensor.send(_frame(sc.empty[i % len(sc.empty)]))
            assert wait_until(lambda i=i: session.frames_processed == i + 2)
        for sock in idle + [refused]:
            sock.close()
        assert wait_until(lambda: _try_health(srv))  # room again
        assert wait_until(lambda: sensor_info(srv, "keep")["frames_processed"] == 6)
        sensor.close()
    assert not errors.records


def _try_health(srv) -> bool:
    try:
        return httpx.get(f"{srv.url}/api/health").status_code == 200
    except httpx.HTTPError:
        return False


# --- 4/6. non-finite and out-of-range numbers: 422 naming the field, never a 500 ---------------------


@pytest.mark.parametrize("path, body, field", [
    ("/calibration/ground", b'{"distance_threshold": NaN}', "distance_threshold"),
    ("/calibration/ground", b'{"distance_threshold": Infinity}', "distance_threshold"),
    ("/calibration/ground", b'{"distance_threshold": -Infinity}', "distance_threshold"),
    ("/calibration/ground", b'{"frames": 1' + b"0" * 400 + b"}", "frames"),
    ("/calibration/background", b'{"timeout_s": NaN}', "timeout_s"),
    ("/calibration/background", b'{"timeout_s": Infinity}', "timeout_s"),
])
def test_non_finite_numbers_in_a_request_get_422_naming_the_field(tmp_path, path, body, field):
    with _server(tmp_path, token=TOKEN) as srv:
        r = httpx.post(f"{srv.url}/api/sensors/x{path}", content=body,
                       headers={**AUTH, "content-type": "application/json"})
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert any(e["loc"][-1] == field for e in detail), detail
        json.dumps(r.json(), allow_nan=False)  # strict JSON, nothing it cannot encode


def _document():
    from calibration.ground import GroundEstimate
    from calibration.store import default_transform

    T = default_transform(1.3)
    ground = GroundEstimate(plane=np.array([0.0, 0.0, 1.0, 1.3]), T_world_sensor=T, height=1.3, pitch=0.0,
                            roll=0.0, n_inliers=1000, rms=0.01)
    from calibration.background import BeamBackground
    from model.sensor import SensorSpec

    spec = SensorSpec()
    bg = BeamBackground(spec)
    bg.range = np.full(spec.n_beams, 5.0, np.float32)
    bg.range[:10] = np.inf  # beams that never returned: a legitimate infinity
    bg.spread = np.zeros(spec.n_beams, np.float32)
    bg.hit_fraction = np.ones(spec.n_beams, np.float32)
    bg._update_threshold()
    return Calibration(sensor_id="x", T_world_sensor=T, ground=ground, background=bg, sensor=spec).to_dict()


BAD_DOCUMENTS = [
    (lambda d: d["background"]["arrays"]["params"]["data"].__setitem__(0, math.nan), "background.params.margin"),
    (lambda d: d["background"]["arrays"]["params"]["data"].__setitem__(3, 7.0), "background.params.quantile"),
    (lambda d: d["background"]["arrays"]["spread"]["data"].__setitem__(5, math.nan), "'spread'[5]"),
    (lambda d: d["background"]["arrays"]["hit_fraction"]["data"].__setitem__(5, 2.0), "'hit_fraction'[5]"),
    (lambda d: d["T_world_sensor"][0].__setitem__(3, 1e308), "T_world_sensor[0][3]"),
    (lambda d: d["ground"].__setitem__("height", math.nan), "ground.height"),
    (lambda d: d["ground"].__setitem__("pitch", 1e308), "ground.pitch"),
    (lambda d: d["sensor"].__setitem__("h_fov_deg", math.nan), "sensor.h_fov_deg"),
    (lambda d: d["sensor"].__setitem__("rows", 10**401), "sensor.rows"),
    (lambda d: d["sensor"].__setitem__("max_range", math.inf), "sensor.max_range"),
    (lambda d: d["parameters"].__setitem__("ground", {"distance_threshold": math.nan}), "parameters.ground"),
]


@pytest.mark.parametrize("change, field", BAD_DOCUMENTS)
def test_calibration_documents_that_would_stop_a_sensor_are_refused(change, field):
    doc = _document()
    Calibration.from_dict(json.loads(json.dumps(doc)))  # the good one loads, infinite ranges and all
    change(doc)
    with pytest.raises(CalibrationError, match=re.escape(field)):
        Calibration.from_dict(doc)


def test_put_calibration_with_nan_or_1e308_gets_422(tmp_path):
    with _server(tmp_path, token=TOKEN) as srv, _Errors() as errors:
        for change, field in BAD_DOCUMENTS[:1] + BAD_DOCUMENTS[4:6] + BAD_DOCUMENTS[7:8]:
            doc = _document()
            change(doc)
            r = httpx.put(f"{srv.url}/api/sensors/x/calibration", content=json.dumps(doc).encode(),
                          headers={**AUTH, "content-type": "application/json"})
            assert r.status_code == 422 and field in r.json()["detail"], (field, r.text)
        r = httpx.put(f"{srv.url}/api/sensors/x/calibration", content=json.dumps(_document()).encode(),
                      headers={**AUTH, "content-type": "application/json"})
        assert r.status_code == 200, r.text
        # Read back (beams that never returned have an infinite range: JSON has no Infinity), and
        # written again unchanged.
        r = httpx.get(f"{srv.url}/api/sensors/x/calibration")
        assert r.status_code == 200, r.text
        doc = r.json()
        assert Calibration.from_dict(doc).background.range[0] == np.inf
        r = httpx.put(f"{srv.url}/api/sensors/x/calibration", json=doc, headers=AUTH)
        assert r.status_code == 200, r.text
        r = httpx.get(f"{srv.url}/api/sensors/x/calibration?background=NaN")
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "background"]
    assert not errors.records


@pytest.mark.parametrize("name", ["max_ingest_hz", "capture_timeout_s", "request_timeout_s", "client_timeout_s"])
@pytest.mark.parametrize("value", ["nan", "inf"])
def test_settings_refuse_non_finite_numbers(name, value):
    from server.settings import resolve

    with pytest.raises(ValueError, match=name):
        resolve(environ={f"MOVIN_{name.upper()}": value})


# --- 5. JSON ingest frames that used to kill the connection ---------------------------------------


HOSTILE_JSON = [
    ('{"timestamp": 1' + "0" * 400 + ', "points": []}', "timestamp must be a finite number"),
    ('{"timestamp": 1.0, "points": [[1' + "0" * 400 + ', 0, 0]]}', "points[0] has a number out of range"),
    ('{"timestamp": 1.0, "points": [[' + "9" * 5000 + ', 0, 0]]}', "bad JSON"),
    ('{"timestamp": 1.0, "points": ' + "[" * 100_000 + "]" * 100_000 + "}", "bad JSON"),
]


@pytest.mark.parametrize("text, message", HOSTILE_JSON)
def test_hostile_json_raises_protocol_error(text, message):
    with pytest.raises(ProtocolError, match=re.escape(message)) as info:
        decode_lidar_json(text)
    assert len(str(info.value)) < 300  # no 5,000-digit echo


def test_hostile_json_frames_get_an_error_and_the_connection_goes_on(tmp_path, sc):
    with _server(tmp_path) as srv, _Errors() as errors:
        with connect(f"{srv.ws_url}/ws/lidar/h", max_size=None) as ws:
            for i, (text, message) in enumerate(HOSTILE_JSON):
                ws.send(text)
                error = json.loads(ws.recv(timeout=10))
                assert error["type"] == "error" and message in error["message"] and error["frame"] == i, error
            ws.send(_frame(sc.empty[0]))
            assert wait_until(lambda: (sensor_info(srv, "h") or {}).get("frames_processed") == 1)
            assert sensor_info(srv, "h")["frames_rejected"] == len(HOSTILE_JSON)
    assert not errors.records


# --- 7. one policy for clients that do not read, on every stream ----------------------------------


def test_stream_clients_that_never_read_are_closed_on_every_stream(tmp_path, sc):
    with _server(tmp_path, client_timeout_s=1.0) as srv, _Errors() as errors:
        ingest = connect(f"{srv.ws_url}/ws/lidar/s").__enter__()
        feeder = Feeder(ingest, sc.people)
        try:
            assert wait_until(lambda: (sensor_info(srv, "s") or {}).get("frames_processed", 0) >= 2)
            stuck = {}
            for kind, path in (("pose", "/ws/pose/s"), ("points", "/ws/points/s?max_points=100000")):
                sock = _raw(srv, rcvbuf=4096)
                sock.sendall(_handshake(path))  # ...and never reads
                stuck[kind] = sock
            assert wait_until(lambda: sensor_info(srv, "s")["clients"].get("points", 0) == 1, 5)
            t0 = time.monotonic()
            assert wait_until(lambda: not sensor_info(srv, "s")["clients"].get("pose")
                         and not sensor_info(srv, "s")["clients"].get("points"), 30), sensor_info(srv, "s")["clients"]
            assert time.monotonic() - t0 < 30
            # a client that reads is not touched
            with connect(f"{srv.ws_url}/ws/pose/s") as reader:
                reader.recv(timeout=5)
                time.sleep(2.0)  # two ping intervals
                assert sensor_info(srv, "s")["clients"].get("pose") == 1
            for sock in stuck.values():
                sock.close()
            assert feeder.sent > 0 and sensor_info(srv, "s")["clients"].get("ingest") == 1  # the sensor reads: kept
        finally:
            feeder.stop()
            ingest.close()
    assert not errors.records


# --- 8. the documented max_points is the enforced one ----------------------------------------------


def test_protocol_doc_gives_the_max_points_the_server_enforces():
    text = (ROOT / "docs" / "protocol.md").read_text()
    found = re.findall(r"`max_points` \(default ([\d  ,]+)", text)
    assert found, "docs/protocol.md no longer states the max_points default"
    documented = {int(re.sub(r"[^\d]", "", f)) for f in found}
    assert documented == {Settings().max_points} == {DEFAULT_MAX_POINTS}
    assert f"(max {Settings().max_points})" in text  # the error example
