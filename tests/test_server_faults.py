"""Faults an installation meets: a full data disk, a page on another origin, hostile edges of the
protocols, departed sensors, and a stop signal with connections open.

A full disk is a fake: a file object that raises ``ENOSPC`` after so many bytes (``FullDisk``) and
a fake free-space function, so no test needs root or a small filesystem (the measured run on a
20 MB tmpfs is ``scripts/attack_server.py --data-dir``). Servers are real uvicorns on loopback with
the test double of tests/server_doubles.py for the model.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_doubles import Feeder, fake_factory, scene, sensor_info, wait_until
from test_recorder import make_frames
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from calibration.store import Calibration, atomic_write_all
from formats.protocol import ProtocolError, encode_lidar_frame
from formats.recording import Recorder, RecordingState
from server.app import create_app
from server.ingest import check_frame
from server.limits import CLOSE_ORIGIN, parse_origins, same_origin
from server.main import ServerThread
from server.settings import Settings

pytestmark = pytest.mark.timeout(90)

ROOT = Path(__file__).resolve().parents[1]
MiB = 1024 * 1024


class FullDisk(io.RawIOBase):
    """A writable file that takes ``room`` bytes, then fails every write with ENOSPC."""

    def __init__(self, path: Path, room: int) -> None:
        self._f = open(path, "xb")
        self.room = room

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        data = bytes(data)
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self._f.write(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()

    def close(self) -> None:
        super().close()
        self._f.close()


def _server(tmp_path, factory=None, **settings):
    settings.setdefault("data_dir", tmp_path / "data")
    return ServerThread(create_app(Settings(port=0, **settings), estimator_factory=factory or fake_factory()))


def _metric(srv, name: str) -> float:
    total = 0.0
    for line in httpx.get(f"{srv.url}/api/metrics").text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            total += float(line.rsplit(" ", 1)[1])
    return total


def _calibrated(srv, sc, sensor: str) -> None:
    """Stream the empty room to ``sensor`` and store a ground calibration."""
    with connect(f"{srv.ws_url}/ws/lidar/{sensor}") as ws:
        start = (sensor_info(srv, sensor) or {}).get("frames_processed", 0)
        for i, f in enumerate(sc.empty[:10]):  # one at a time: the session queue drops what waits
            ws.send(encode_lidar_frame(time.time(), f))
            assert wait_until(lambda i=i: (sensor_info(srv, sensor) or {}).get("frames_processed") == start + i + 1)
        r = httpx.post(f"{srv.url}/api/sensors/{sensor}/calibration/ground", json={"frames": 10}, timeout=30)
        assert r.status_code == 200, r.text


def _until_closed(ws, timeout: float = 10.0):
    """Read until the server closes ``ws``; the close frame it sent (None: none came)."""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ws.recv(timeout=max(deadline - time.monotonic(), 0.01))
    except ConnectionClosed as e:
        return e.rcvd
    raise AssertionError(f"not closed within {timeout} s")


@pytest.fixture(scope="module")
def sc():
    return scene()


# --- the recorder alone ---------------------------------------------------------------------------------


def test_a_failed_write_marks_the_recording_failed_and_keeps_what_was_flushed(tmp_path):
    failures = []
    path = tmp_path / "r.mcap"
    rec = Recorder(path, "demo", flush_interval=0.01, on_failure=failures.append,
                   open_file=lambda p: FullDisk(p, 60_000))
    for k, f in enumerate(make_frames(40)):  # one at a time, so that flushes come between them
        rec.offer(f)
        wait_until(lambda k=k: rec.stats.frames > k or rec.state == RecordingState.FAILED)
    assert wait_until(lambda: rec.state == RecordingState.FAILED)
    rec.stop()
    assert failures == [rec] and isinstance(rec.error, OSError) and rec.error.errno == errno.ENOSPC
    assert path.is_file() and 0 < path.stat().st_size <= 60_000 and not rec.removed
    from formats.recording import read_recording

    kept = read_recording(path, points=False)  # up to the last good flush, torn tail cut off
    assert kept.meta["sensor"] == "demo" and len(kept.poses) >= 1


def test_a_failure_before_any_frame_reached_the_disk_leaves_no_file(tmp_path):
    path = tmp_path / "r.mcap"
    rec = Recorder(path, "demo", flush_interval=10.0, open_file=lambda p: FullDisk(p, 4000))
    for f in make_frames(30):  # ~300 KB of points: the first flush (at stop) fails
        rec.offer(f)
    rec.stop()
    assert rec.state == RecordingState.FAILED and rec.removed and not path.exists()


def test_a_recorder_that_cannot_write_its_header_raises_and_leaves_no_file(tmp_path):
    path = tmp_path / "r.mcap"
    with pytest.raises(OSError) as e:
        Recorder(path, "demo", open_file=lambda p: FullDisk(p, 10))
    assert e.value.errno == errno.ENOSPC and not path.exists()


# --- the disk through the API ---------------------------------------------------------------------------


def test_disk_full_while_recording_is_a_state_and_a_new_start_without_room_is_507(tmp_path, sc):
    with _server(tmp_path) as srv:
        recordings = srv.app.state.recordings
        recordings.open_file = lambda p: FullDisk(p, 200_000)
        with connect(f"{srv.ws_url}/ws/lidar/r") as ws:
            _record_until_the_disk_is_full(srv, ws, sc, recordings)


def _record_until_the_disk_is_full(srv, ws, sc, recordings) -> None:
    app = srv.app
    feeder = Feeder(ws, sc.people)
    try:
        assert wait_until(lambda: (sensor_info(srv, "r") or {}).get("frames_processed", 0) > 2)
        r = httpx.post(f"{srv.url}/api/sensors/r/recordings")
        assert r.status_code == 201 and r.json()["state"] == "recording"
        rid = r.json()["id"]
        assert wait_until(lambda: httpx.get(f"{srv.url}/api/recordings/{rid}").json()["state"] == "failed", 20)
        info = httpx.get(f"{srv.url}/api/recordings/{rid}").json()
        assert info["active"] is False and "No space left on device" in info["error"]
        listed = [x for x in httpx.get(f"{srv.url}/api/recordings").json() if x["id"] == rid]
        assert listed and listed[0]["state"] == "failed"
        assert _metric(srv, "movin_recording_failures_total") == 1
        r = httpx.post(f"{srv.url}/api/sensors/r/recordings/stop")
        assert r.status_code == 409 and "failed while writing" in r.json()["detail"]
        assert not any(p.stat().st_size == 0 for p in recordings.dir.glob("*.mcap"))
        # No room left: a new start is refused, naming the folder and the free space.
        app.state.movin.free_bytes = lambda path: 3 * MiB
        r = httpx.post(f"{srv.url}/api/sensors/r/recordings")
        assert r.status_code == 507
        assert str(recordings.dir) in r.json()["detail"] and "3.0 MiB free" in r.json()["detail"]
        health = httpx.get(f"{srv.url}/api/health").json()
        assert health["free_bytes"] == 3 * MiB and "low disk space" in health["warnings"][0]
        # A start whose file cannot get its header: 507, and no file.
        app.state.movin.free_bytes = lambda path: 10 * 1024 * MiB
        assert httpx.get(f"{srv.url}/api/health").json()["warnings"] == []
        recordings.open_file = lambda p: FullDisk(p, 100)
        before = set(recordings.dir.glob("*.mcap"))
        r = httpx.post(f"{srv.url}/api/sensors/r/recordings")
        assert r.status_code == 507 and "No space left on device" in r.json()["detail"]
        assert set(recordings.dir.glob("*.mcap")) == before
        assert sensor_info(srv, "r")["frames_processed"] > 0  # serving went on
    finally:
        feeder.stop()


def test_a_calibration_that_cannot_be_saved_is_not_in_force(tmp_path, sc, monkeypatch):
    with _server(tmp_path) as srv:
        server = srv.app.state.movin
        _calibrated(srv, sc, "c")
        before = httpx.get(f"{srv.url}/api/sensors/c/calibration?background=false").json()

        def full(*args, **kwargs):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(server.calibrator, "save", full)
        with connect(f"{srv.ws_url}/ws/lidar/c") as ws:
            ws.send(encode_lidar_frame(time.time(), sc.empty[0]))
            assert wait_until(lambda: sensor_info(srv, "c")["frames_processed"] >= 11)
        r = httpx.post(f"{srv.url}/api/sensors/c/calibration/ground", json={"frames": 1}, timeout=30)
        assert r.status_code == 507, r.text
        detail = r.json()["detail"]
        assert "could not be saved" in detail and "not in force" in detail and "previous calibration" in detail
        doc = dict(before, ground={**before["ground"], "height": before["ground"]["height"] + 0.5})
        r = httpx.put(f"{srv.url}/api/sensors/c/calibration", json=doc, timeout=30)
        assert r.status_code == 507 and "not in force" in r.json()["detail"]
        after = httpx.get(f"{srv.url}/api/sensors/c/calibration?background=false").json()
        assert after["ground"] == before["ground"]  # neither the fit nor the document was applied


def test_a_calibration_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    a, b = tmp_path / "x.background.npz", tmp_path / "x.json"
    atomic_write_all([(a, b"old npz"), (b, b"old json")])
    calls = []
    real = os.fsync

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 2:  # the second file: the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd)

    monkeypatch.setattr("calibration.store.os.fsync", fsync)
    with pytest.raises(OSError):
        atomic_write_all([(a, b"new npz"), (b, b"new json")])
    assert a.read_bytes() == b"old npz" and b.read_bytes() == b"old json"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.background.npz", "x.json"]  # no temporary left
    assert Calibration is not None


# --- origins --------------------------------------------------------------------------------------------


def test_same_origin_and_allow_list_rules():
    assert same_origin("http://127.0.0.1:8000", "127.0.0.1:8000", "ws")
    assert same_origin("http://LOCALHOST:8000/", "localhost:8000", "http")
    assert same_origin("http://example.org", "example.org:80", "http")
    assert same_origin("http://[::1]:8000", "[::1]:8000", "ws")
    assert not same_origin("http://127.0.0.1:8001", "127.0.0.1:8000", "ws")
    assert not same_origin("https://127.0.0.1:8000", "127.0.0.1:8000", "ws")  # scheme differs
    assert not same_origin("http://evil.example", "127.0.0.1:8000", "http")
    assert not same_origin("null", "127.0.0.1:8000", "http")
    assert not same_origin("http://127.0.0.1:8000", None, "http")
    assert parse_origins(" http://a:1/, HTTP://B ") == {"http://a:1", "http://b"}
    with pytest.raises(ValueError, match="allowed_origins entry 'ftp://x'"):
        Settings(allowed_origins="ftp://x")


def test_a_page_on_another_origin_can_neither_read_poses_nor_send_frames(tmp_path, sc, caplog):
    with _server(tmp_path, allowed_origins="http://studio.example:3000") as srv:
        here = f"http://127.0.0.1:{srv.port}"
        evil = {"Origin": "http://127.0.0.1:9999"}
        with caplog.at_level(logging.WARNING, logger="server.limits"):
            for path in ("/ws/pose/o", "/ws/lidar/o", "/ws/points/o"):
                with connect(f"{srv.ws_url}{path}", additional_headers=evil) as ws:
                    with pytest.raises(ConnectionClosed) as closed:
                        ws.recv(timeout=5)
                    assert closed.value.rcvd.code == CLOSE_ORIGIN
                    assert closed.value.rcvd.reason == "origin http://127.0.0.1:9999 not allowed"
            r = httpx.post(f"{srv.url}/api/sensors/o/recordings", headers=evil)
            assert r.status_code == 403 and "origin http://127.0.0.1:9999 not allowed" in r.json()["detail"]
            assert httpx.get(f"{srv.url}/api/health", headers=evil).status_code == 200  # reads: CORS covers them
        assert sensor_info(srv, "o") is None  # no session came of the refused ingest
        assert any("refused a websocket to /ws/pose/o" in r.getMessage() for r in caplog.records)
        assert sum("refused" in r.getMessage() for r in caplog.records) == 2  # one per kind: then quiet
        assert _metric(srv, "movin_origin_refused_total") == 4
        # The server's own page, an allowed origin, and clients without an Origin all get through.
        for headers in ({"Origin": here}, {"Origin": "http://studio.example:3000"}, {}):
            with connect(f"{srv.ws_url}/ws/lidar/o", additional_headers=headers) as ws:
                ws.send(encode_lidar_frame(time.time(), sc.empty[0]))
            with connect(f"{srv.ws_url}/ws/pose/o", additional_headers=headers) as ws:
                assert json.loads(ws.recv(timeout=5))["type"] == "skeleton"
        assert wait_until(lambda: (sensor_info(srv, "o") or {}).get("frames_in") == 3)
        r = httpx.post(f"{srv.url}/api/sensors/o/recordings/stop", headers={"Origin": here})
        assert r.status_code == 409  # past the origin check: the sensor is just not recording


# --- protocol edges -------------------------------------------------------------------------------------


def test_a_chunked_body_over_the_limit_gets_413_even_while_the_client_still_sends(tmp_path):
    with _server(tmp_path, token="t") as srv:
        sock = socket.create_connection(("127.0.0.1", srv.port))
        sock.sendall(b"POST /api/sensors/x/calibration/ground HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer t\r\n"
                     b"Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n")
        chunk = b"10000\r\n" + b" " * 65536 + b"\r\n"
        for _ in range(32):  # 2 MiB against a 64 KiB limit, all sent before reading the answer
            sock.sendall(chunk)
        sock.sendall(b"0\r\n\r\n")
        sock.settimeout(10)
        data = b""
        while chunk_in := sock.recv(65536):
            data += chunk_in
        sock.close()
        assert data.startswith(b"HTTP/1.1 413 "), data[:200]
        assert b"over 65536 bytes, the limit of POST /api/sensors/x/calibration/ground" in data


def test_a_message_over_the_limit_in_fragments_closes_with_1009(tmp_path):
    with _server(tmp_path) as srv:
        for size in (1 * MiB, 64 * 1024):
            with connect(f"{srv.ws_url}/ws/lidar/f", max_size=None) as ws:
                with pytest.raises(ConnectionClosed) as closed:
                    ws.send(iter([b"\0" * size] * (8 * MiB // size)))
                    ws.recv(timeout=10)
                assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009, closed.value
        assert httpx.get(f"{srv.url}/api/health").status_code == 200


def test_head_answers_on_read_routes_and_stays_out_of_the_openapi_document(tmp_path):
    with _server(tmp_path) as srv:
        for path in ("/api/health", "/api/sensors", "/api/metrics", "/api/recordings", "/"):
            get, head = httpx.get(srv.url + path), httpx.head(srv.url + path)
            assert head.status_code == get.status_code, path
            assert head.content == b"" and head.headers["content-type"] == get.headers["content-type"], path
        assert httpx.head(srv.url + "/api/sensors/nobody").status_code == 404
        spec = httpx.get(srv.url + "/openapi.json").json()
        assert not any("head" in ops for ops in spec["paths"].values())


def test_check_frame_bounds_and_repairs():
    pts = np.array([[1.0, 2.0, 0.5], [3e38, 0.0, 0.0], [0.0, -1001.0, 0.0], [-999.0, 0.0, 0.0]], np.float32)
    kw = {"max_timestamp_s": 2.0 ** 32, "max_coordinate_m": 1000.0}
    for bad in (-1.0, 1e300, 2.0 ** 32 + 1):
        with pytest.raises(ProtocolError, match="outside 0..4.29497e\\+09 s"):
            check_frame(bad, pts, previous=None, elapsed_s=None, offset=0.0, **kw)
    t, kept, offset, repairs = check_frame(10.0, pts, previous=None, elapsed_s=None, offset=0.0, **kw)
    assert (t, offset, repairs) == (10.0, 0.0, ["points"])
    assert kept.tolist() == [[1.0, 2.0, 0.5], [-999.0, 0.0, 0.0]]
    # The clock steps back by 1 s: this frame goes after the previous one, the next ones keep their
    # spacing, shifted by the same step; only the step is a repair.
    t, _, offset, repairs = check_frame(9.05, pts[:1], previous=10.0, elapsed_s=0.05, offset=0.0, **kw)
    assert t == pytest.approx(10.05) and offset == pytest.approx(1.0) and repairs == ["timestamp"]
    t, _, offset, repairs = check_frame(9.10, pts[:1], previous=10.05, elapsed_s=0.05, offset=offset, **kw)
    assert t == pytest.approx(10.10) and offset == pytest.approx(1.0) and repairs == []
    t, _, _, repairs = check_frame(10.0, pts[:1], previous=10.0, elapsed_s=0.0, offset=0.0, **kw)
    assert t == pytest.approx(10.001) and repairs == ["timestamp"]  # the same timestamp twice


def test_bad_timestamps_are_refused_and_backwards_ones_and_far_points_repaired(tmp_path, sc):
    with _server(tmp_path) as srv, connect(f"{srv.ws_url}/ws/lidar/t") as ws:
        frame = sc.empty[0]
        for t in (-5.0, 1e300):
            ws.send(encode_lidar_frame(t, frame))
            assert "is outside 0..4.29497e+09 s" in json.loads(ws.recv(timeout=5))["message"]
        ws.send(encode_lidar_frame(100.0, frame))
        ws.send(encode_lidar_frame(99.0, frame))  # backwards
        warning = json.loads(ws.recv(timeout=5))
        assert warning["type"] == "warning" and "not after the previous frame's" in warning["message"]
        far = np.concatenate([frame, [[3e38, 0, 0]]]).astype(np.float32)
        ws.send(encode_lidar_frame(101.0, far))
        assert wait_until(lambda: sensor_info(srv, "t")["frames_processed"] == 3)
        info = sensor_info(srv, "t")
        assert info["frames_rejected"] == 2 and info["frames_repaired"] == 2
        metrics = httpx.get(f"{srv.url}/api/metrics").text
        assert 'movin_frames_repaired_total{reason="timestamp",sensor="t"} 1' in metrics
        assert 'movin_frames_repaired_total{reason="points",sensor="t"} 1' in metrics
        assert 'movin_frames_dropped_total{reason="invalid",sensor="t"} 2' in metrics


# --- departed sensors -----------------------------------------------------------------------------------


def test_a_departed_sensor_is_evicted_and_comes_back_with_its_calibration(tmp_path, sc):
    factory = fake_factory()
    with _server(tmp_path, factory, session_idle_s=0.5) as srv:
        server = srv.app.state.movin
        _calibrated(srv, sc, "gone")
        assert wait_until(lambda: sensor_info(srv, "gone") is None, 20)
        assert _metric(srv, "movin_sessions_evicted_total") == 1
        assert (tmp_path / "data" / "calibrations" / "gone.json").is_file()
        made = len(factory.made)
        with connect(f"{srv.ws_url}/ws/lidar/gone") as ws:
            ws.send(encode_lidar_frame(time.time(), sc.empty[0]))
            assert wait_until(lambda: (sensor_info(srv, "gone") or {}).get("frames_processed") == 1)
            info = sensor_info(srv, "gone")
            assert info["calibrated"] and info["state"] in ("tracking", "lost")
            assert len(factory.made) == made  # the evicted session's model instance was reused
            time.sleep(1.5)  # connected, even if silent: never evicted
            assert sensor_info(srv, "gone") is not None
        assert len(server.sessions_list()) <= 1


def test_a_recording_or_a_driver_keeps_a_session(tmp_path, sc):
    with _server(tmp_path, session_idle_s=100.0) as srv:
        server = srv.app.state.movin
        with connect(f"{srv.ws_url}/ws/lidar/k") as ws:
            ws.send(encode_lidar_frame(time.time(), sc.empty[0]))
            assert wait_until(lambda: (sensor_info(srv, "k") or {}).get("frames_processed") == 1)
            assert httpx.post(f"{srv.url}/api/sensors/k/recordings").status_code == 201
        later = time.time() + 1000
        assert server.idle_sessions(now=later) == []  # recording
        assert httpx.post(f"{srv.url}/api/sensors/k/recordings/stop").status_code == 200
        evicted = server.idle_sessions(now=later)
        assert [s.sensor for s in evicted] == ["k"]
        server.retire(evicted[0])


# --- stopping -------------------------------------------------------------------------------------------

_SERVE = """
import sys
sys.path.insert(0, {tests!r})
from server_doubles import fake_factory
from server.app import create_app
from server.main import _Server, uvicorn_config
from server.settings import Settings
settings = Settings(port=0, data_dir={data!r})
server = _Server(uvicorn_config(create_app(settings, estimator_factory=fake_factory()), settings),
                 on_ready=lambda host, port: print("PORT", port, flush=True))
server.run()
print("EXITED", flush=True)
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_with_connections_open_exits_cleanly(tmp_path, sc, sig):
    script = _SERVE.format(tests=str(ROOT / "tests"), data=str(tmp_path / "data"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=ROOT)
    with contextlib.ExitStack() as stack:
        _stop_with_connections_open(proc, stack, sc, sig)


def _stop_with_connections_open(proc, stack, sc, sig) -> None:
    try:
        port = int(proc.stdout.readline().split()[1])
        url = f"ws://127.0.0.1:{port}"
        paths = [f"/ws/lidar/s{i}" for i in range(3)] + ["/ws/pose/s0"] * 5 + ["/ws/points/s0"]
        clients = [stack.enter_context(connect(url + path)) for path in paths]
        for ws in clients[:3]:
            ws.send(encode_lidar_frame(time.time(), sc.empty[0]))
        assert httpx.post(f"http://127.0.0.1:{port}/api/sensors/s0/recordings").status_code in (201, 404)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "EXITED" in out and f"stopped by {signal.Signals(sig).name}" in err
    closes = [_until_closed(ws) for ws in clients]
    assert all(c is not None and c.code == 1012 for c in closes), closes  # "service restart", each one


# --- in Chromium ----------------------------------------------------------------------------------------

CHROMIUM = "/usr/bin/chromium"
_OTHER_ORIGIN_PAGE = """<!doctype html><meta charset="utf-8"><script>
function probe(url, frame) {
  return new Promise((done) => {
    const ws = new WebSocket(url), r = {opened: false, messages: 0};
    ws.onopen = () => { r.opened = true; if (frame) ws.send(frame); };
    ws.onmessage = () => { r.messages += 1; };
    ws.onclose = (e) => { r.code = e.code; r.reason = e.reason; done(r); };
  });
}
</script>"""


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"SKIPPED: needs Debian's chromium at {CHROMIUM}")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--use-angle=swiftshader",
                                                              "--enable-unsafe-swiftshader", "--no-first-run"])
        yield b
        b.close()


@pytest.mark.browser
@pytest.mark.slow
def test_chromium_page_on_another_port_can_neither_read_poses_nor_send_frames(tmp_path, sc, browser):
    import http.server
    import threading

    (tmp_path / "page").mkdir()
    (tmp_path / "page" / "index.html").write_text(_OTHER_ORIGIN_PAGE)
    handler = lambda *a, **kw: http.server.SimpleHTTPRequestHandler(*a, directory=str(tmp_path / "page"), **kw)  # noqa: E731
    pages = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=pages.serve_forever, daemon=True).start()
    try:
        with _server(tmp_path) as srv, connect(f"{srv.ws_url}/ws/lidar/ref") as ws:
            feeder = Feeder(ws, sc.people)
            try:
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{pages.server_address[1]}/index.html")
                base = f"ws://127.0.0.1:{srv.port}"
                pose = page.evaluate(f"probe('{base}/ws/pose/ref')")
                lidar = page.evaluate(f"probe('{base}/ws/lidar/browser', new Uint8Array(32))")
                page.close()
                for r in (pose, lidar):
                    assert r["code"] == CLOSE_ORIGIN and r["messages"] == 0, r
                    assert r["reason"].startswith("origin http://127.0.0.1:") and r["reason"].endswith("not allowed")
                assert sensor_info(srv, "browser") is None
            finally:
                feeder.stop()
    finally:
        pages.shutdown()


@pytest.mark.browser
@pytest.mark.slow
def test_the_viewer_panel_shows_a_recording_that_failed_on_a_full_disk(tmp_path, sc, browser):
    from server.viewer import vendor_missing

    if vendor_missing():
        pytest.skip("SKIPPED: three.js is not vendored: run scripts/setup.sh")
    with _server(tmp_path) as srv, connect(f"{srv.ws_url}/ws/lidar/r") as ws:
        srv.app.state.recordings.open_file = lambda p: FullDisk(p, 200_000)
        feeder = Feeder(ws, sc.people)
        try:
            assert wait_until(lambda: (sensor_info(srv, "r") or {}).get("frames_processed", 0) > 2)
            page = browser.new_page()
            page.goto(f"{srv.url}/?sensor=r")  # the server's own origin: its writes pass the origin check
            page.wait_for_function("document.getElementById('recLabel').textContent === 'Start recording'")
            page.click("#btnRecord")
            page.wait_for_function("!document.getElementById('recError').classList.contains('hidden')",
                                   timeout=30_000)
            text = page.inner_text("#recError")
            assert text.startswith("Recording r-") and "failed: writing failed: [Errno 28] No space left" in text
            assert page.inner_text("#recLabel") == "Start recording"
            page.close()
        finally:
            feeder.stop()
