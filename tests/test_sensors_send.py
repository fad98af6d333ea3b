"""``movin send``: frames to a real server's ingest in the binary protocol; poses come back; the server
restarts mid-stream and ``send`` resumes by itself; a wrong token is refused with a clear message.
Also: ``--source`` takes every SOURCE string, and a sensor that stops sending shows as stale.

The subprocess tests (``movin serve --source none`` and ``movin send`` as a user runs them, on a free
loopback port) are slow: ``pytest -m slow tests/test_sensors_send.py``.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_doubles import fake_factory, wait_until
from websockets.sync.client import connect

from formats.sources import SourceError
from sensors.send import Sender, ingest_url
from server.app import create_app
from server.main import ServerThread
from server.settings import Settings
from server.sources import make_source

ROOT = Path(__file__).resolve().parents[1]
CLIP = ROOT / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"
SENSOR = "lidar1"


def _session_file(path: Path, n: int = 30) -> Path:
    rng = np.random.default_rng(0)
    frames = [rng.uniform(-3, 3, size=(50 + k, 3)).astype(np.float32) for k in range(n)]
    np.savez(path, points=np.concatenate(frames), frame_offsets=np.cumsum([0] + [len(f) for f in frames]),
             timestamps=np.arange(n) / 20.0, empty_frames=np.int64(0))
    return path


def test_ctrl_c_asks_the_sender_to_stop_and_a_second_one_raises(tmp_path):
    """SIGINT sets the stop flag the loops check, so no KeyboardInterrupt is thrown through the
    websocket library; a second one raises at once; the previous handler comes back after run."""
    from sensors import open_source

    sender = Sender(open_source(f"replay:{_session_file(tmp_path / 's.npz')}"), "ws://127.0.0.1:9/ws/lidar/x",
                    SENSOR, print_fn=lambda line: None)
    before = signal.getsignal(signal.SIGINT)
    previous = sender._stop_on_interrupt()
    try:
        signal.raise_signal(signal.SIGINT)
        assert sender._stop.is_set() and sender._done()
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert signal.getsignal(signal.SIGINT) is before
    # off the main thread no handler is installed (signals are only handled there)
    out = []
    thread = threading.Thread(target=lambda: out.append(sender._stop_on_interrupt()))
    thread.start()
    thread.join()
    assert out == [None] and signal.getsignal(signal.SIGINT) is before


# ---- in process: a real uvicorn with a stand-in model ------------------------------------------


def test_sender_streams_a_session_to_the_ingest_and_the_sensor_goes_stale(tmp_path, monkeypatch):
    settings = Settings(port=0, data_dir=tmp_path / "data")
    lines: list[str] = []
    with ServerThread(create_app(settings, estimator_factory=fake_factory())) as srv:
        from sensors import open_source

        source = open_source(f"replay:{_session_file(tmp_path / 's.npz')}")
        sender = Sender(source, srv.ws_url, SENSOR, report_s=0.5, print_fn=lines.append)
        assert sender.run() == 0
        info = httpx.get(srv.url + f"/api/sensors/{SENSOR}").json()
        assert info["frames_in"] == 30 and info["frames_rejected"] == 0
        assert info["stale"] is False
        monkeypatch.setattr("server.session.STALE_AFTER_S", 0.2)
        wait_until(lambda: httpx.get(srv.url + "/api/sensors").json()[0]["stale"])
        assert httpx.get(srv.url + "/api/sensors").json()[0]["stale"] is True
    assert sender.stats.sent == 30 and sender.stats.points == sum(50 + k for k in range(30))
    assert re.search(r"send: done: 64 points/frame, 0 dropped \(sent 30, reconnects 0", lines[-1]), lines


class LiveFake:
    """A live device: frame k comes once the sender has sent k frames (so none is dropped however
    loaded the machine is), stamped with the device's own clock."""

    live = True
    rate_hz = 20.0
    name = "fake:live"

    def __init__(self, n: int) -> None:
        from sensors import SourceStats

        self.n, self.stats, self.sender = n, SourceStats(), None

    def frames(self):
        from sensors import SensorFrame

        for k in range(self.n):
            wait_until(lambda k=k: self.sender.stats.sent >= k, step=0.002)
            yield SensorFrame(np.full((k + 1, 3), k, np.float32), 1.7e9 + 0.05 * k)

    def close(self) -> None:
        pass


def test_a_live_source_goes_out_as_movl_frames_with_the_devices_timestamps():
    from websockets.sync.server import serve

    from formats.protocol import decode_lidar_frame

    received, requests = [], []

    def handler(ws):
        requests.append((ws.request.path, ws.request.headers.get("Authorization")))
        for message in ws:
            received.append(decode_lidar_frame(message))

    with serve(handler, "127.0.0.1", 0) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        port = server.socket.getsockname()[1]
        source = LiveFake(6)
        sender = Sender(source, f"ws://127.0.0.1:{port}", "front", token="t0k", max_frames=6,
                        print_fn=lambda line: None)
        source.sender = sender
        assert sender.run() == 0
        wait_until(lambda: len(received) >= 6)
        server.shutdown()
    assert requests == [("/ws/lidar/front", "Bearer t0k")]
    assert [f.timestamp for f in received] == [1.7e9 + 0.05 * k for k in range(6)]
    assert [f.points.tolist() for f in received] == [[[k, k, k]] * (k + 1) for k in range(6)]
    assert sender.stats.dropped == 0 and sender.queue.dropped == 0


def _collecting_server():
    """A bare WebSocket server that decodes every MOVL frame it gets: (server, port, frames)."""
    from websockets.sync.server import serve

    from formats.protocol import decode_lidar_frame

    received = []

    def handler(ws):
        for message in ws:
            received.append(decode_lidar_frame(message))

    server = serve(handler, "127.0.0.1", 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.socket.getsockname()[1], received


def test_send_replays_a_recording(tmp_path, capsys):
    from formats.recording import Recorder
    from sensors.send import cmd_send
    from server.hub import FrameResult

    rng = np.random.default_rng(3)
    clouds = [rng.uniform(-2, 2, size=(20 + k, 3)).astype(np.float32) for k in range(8)]
    recorder = Recorder(tmp_path / "r.mcap", SENSOR)
    for k, points in enumerate(clouds):
        recorder.offer(FrameResult(SENSOR, k, 50.0 + k / 20, points, None, None, None, {"total": 1.0}, "uncalibrated"))
    recorder.stop()
    server, port, received = _collecting_server()
    with server:
        assert cmd_send([f"replay:{tmp_path / 'r.mcap'}", "--to", f"ws://127.0.0.1:{port}", "--sensor", "x"]) == 0
        wait_until(lambda: len(received) >= len(clouds))
        server.shutdown()
    assert [len(f.points) for f in received] == [len(c) for c in clouds]
    assert all(np.array_equal(f.points, c) for f, c in zip(received, clouds))
    assert "sent 8, reconnects 0" in capsys.readouterr().out
    assert cmd_send([f"replay:{tmp_path / 'absent.mcap'}", "--to", f"ws://127.0.0.1:{port}", "--sensor", "x"]) == 2


def test_ingest_url():
    assert ingest_url("ws://host:8000", "a b") == "ws://host:8000/ws/lidar/a%20b"
    assert ingest_url("http://host:8000/", "s") == "ws://host:8000/ws/lidar/s"
    with pytest.raises(ValueError, match="--to must be ws://HOST:PORT"):
        ingest_url("host:8000", "s")


def test_serve_source_takes_sensor_sources(tmp_path):
    pytest.importorskip("rosbags", reason="rosbags is not installed (pip install -e '.[ros]')")
    from sensors.ros import write_bag

    frames = [np.full((k + 1, 3), k, np.float32) for k in range(4)]
    bag = write_bag(tmp_path / "run.bag", frames, [3.0, 3.05, 3.15, 3.2])
    Settings(source=f"ros:{bag}")  # accepted by the settings
    source = make_source(f"ros:{bag}", "s")
    got = list(itertools.islice(source._frames(), 6))  # (seconds to the next frame, points), looped
    assert [d for d, _ in got] == pytest.approx([0.05, 0.1, 0.05, 1 / 15, 0.05, 0.1])  # last: one period (15 Hz)
    assert [len(p) for _, p in got] == [1, 2, 3, 4, 1, 2]
    with pytest.raises(SourceError, match=r"--source ros:.*absent.bag.*no such bag"):
        make_source(f"ros:{tmp_path / 'absent.bag'}", "s")
    with pytest.raises(ValueError, match="source must be none, sim:CLIP.bvh, replay:FILE or a sensor SOURCE"):
        Settings(source="kinect:0")


# ---- as a user runs them: subprocesses ---------------------------------------------------------


class Proc:
    """A `movin` subprocess whose output is collected on a thread."""

    def __init__(self, args: list[str], env: dict | None = None) -> None:
        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, "-m", "server.cli", *args], cwd=ROOT, text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})))
        self._thread = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)
        self._thread.start()

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                m = re.search(pattern, line)
                if m:
                    return m
            if self.proc.poll() is not None and not self._thread.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} in the output:\n{self.text}")

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def stop(self, sig=signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            code = self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(5)
        self._thread.join(5)
        return code


def _serve(data: Path, port: int = 0, env: dict | None = None) -> tuple[Proc, int]:
    proc = Proc(["serve", "--source", "none", "--port", str(port), "--data-dir", str(data),
                 "--log-level", "warning"], env)
    url = proc.wait_for(r"viewer:\s+http://127\.0\.0\.1:(\d+)/")
    return proc, int(url.group(1))


def _store_calibration(data: Path) -> None:
    """The calibration a user makes once (movin calibrate, or the viewer's buttons), for the sim's room."""
    from calibration.policy import calibrate
    from sensors.virtual import VirtualSource

    empty = [f.points for f in itertools.islice(VirtualSource(CLIP, loop=False).frames(), 20)]
    (data / "calibrations").mkdir(parents=True)
    calibrate(empty).save(data / "calibrations" / f"{SENSOR}.json")


def _poses(port: int, n: int, timeout: float = 60.0) -> list[dict]:
    out: list[dict] = []
    deadline = time.monotonic() + timeout
    with connect(f"ws://127.0.0.1:{port}/ws/pose/{SENSOR}") as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "skeleton"
        while len(out) < n and time.monotonic() < deadline:
            msg = json.loads(ws.recv(timeout=max(deadline - time.monotonic(), 0.1)))
            if msg["type"] == "pose":
                out.append(msg)
    return out


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_send_sim_to_serve_poses_come_back_and_it_resumes_after_a_restart(tmp_path):
    data = tmp_path / "data"
    _store_calibration(data)
    server, port = _serve(data)
    send = None
    try:
        send = Proc(["send", f"sim:{CLIP}", "--to", f"ws://127.0.0.1:{port}", "--sensor", SENSOR, "--report", "1"])
        before = _poses(port, 10)
        assert len(before) == 10 and all(len(p["rotations"]) == 22 for p in before)
        assert np.all(np.diff([p["seq"] for p in before]) >= 1)
        send.wait_for(r"send: [\d.]+ frames/s, \d+ points/frame, \d+ dropped")
        assert server.stop() in (0, -signal.SIGTERM)
        send.wait_for(r"send: (connection lost|cannot reach the server)")
        server, port2 = _serve(data, port)  # the same address: send finds it again by itself
        assert port2 == port
        send.wait_for(r"send: connected again to ws://127\.0\.0\.1")
        after = _poses(port, 10)
        assert len(after) == 10
        info = httpx.get(f"http://127.0.0.1:{port}/api/sensors/{SENSOR}").json()
        assert info["state"] == "tracking" and info["source"] == "websocket" and info["stale"] is False
    finally:
        code = send.stop(signal.SIGINT) if send else None
        server.stop()
    print(send.text)
    assert code == 0, send.text
    final = re.search(r"send: done: (\d+) points/frame, (\d+) dropped \(sent (\d+), reconnects (\d+)", send.text)
    assert final and int(final.group(1)) > 1000 and int(final.group(4)) >= 1, send.text


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_wrong_token_is_refused_with_a_clear_message(tmp_path):
    server, port = _serve(tmp_path / "data", env={"MOVIN_TOKEN": "s3cret"})
    try:
        args = ["send", f"sim:{CLIP}", "--to", f"ws://127.0.0.1:{port}", "--sensor", SENSOR]
        wrong = Proc([*args, "--token", "guess"], env={"MOVIN_TOKEN": ""})
        assert wrong.proc.wait(60) == 3
        wrong.stop()
        assert "refused the token given (wrong token): WebSocket close 1008" in wrong.text, wrong.text
        missing = Proc(args, env={"MOVIN_TOKEN": ""})
        assert missing.proc.wait(60) == 3
        missing.stop()
        assert "requires a token and none was given" in missing.text, missing.text
        right = Proc([*args, "--frames", "5"], env={"MOVIN_TOKEN": "s3cret"})
        assert right.proc.wait(60) == 0, right.text
        right.stop()
        assert "sent 5, reconnects 0" in right.text
        assert httpx.get(f"http://127.0.0.1:{port}/api/sensors/{SENSOR}").json()["frames_in"] == 5
    finally:
        server.stop()


# ---- back-off and why a connection ended -------------------------------------------------------


def test_backoff_doubles_with_jitter_to_its_cap_and_resets():
    from sensors.send import Backoff

    mid = Backoff(0.25, 4.0, 0.25, rand=lambda: 0.5)  # no jitter at the middle of the draw
    assert [mid.next() for _ in range(7)] == [0.25, 0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    mid.reset()
    assert mid.next() == 0.25
    low, high = Backoff(0.25, 4.0, 0.25, rand=lambda: 0.0), Backoff(0.25, 4.0, 0.25, rand=lambda: 0.999999)
    assert [round(low.next(), 4) for _ in range(6)] == [0.1875, 0.375, 0.75, 1.5, 3.0, 3.0]
    assert [round(high.next(), 3) for _ in range(6)] == [0.312, 0.625, 1.25, 2.5, 4.0, 4.0]  # never over the cap
    # The fewest waits 20 s of refusals allow: the worst draw, every time.
    low.reset()
    t, n = 0.0, 1
    while (t := t + low.next()) < 20:
        n += 1
    assert n <= 10
    with pytest.raises(ValueError):
        Backoff(1.0, 0.5)


class _FakeServer:
    """A websockets server on loopback whose ``handler(ws)`` plays a broken server; counts connections."""

    def __init__(self, handler):
        from websockets.sync.server import serve

        self.connections = 0

        def handle(ws):
            self.connections += 1
            handler(ws)

        self._server = serve(handle, "127.0.0.1", 0, max_size=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def close(self):
        self._server.shutdown()
        self._thread.join(5)


def _sender(tmp_path, port: int, lines: list[str]) -> Sender:
    from sensors import open_source

    sender = Sender(open_source(f"replay:{_session_file(tmp_path / 's.npz', n=400)}"), f"ws://127.0.0.1:{port}",
                    SENSOR, print_fn=lines.append)
    return sender


def test_accept_then_close_backs_off_instead_of_reconnecting_at_once(tmp_path):
    from sensors.send import Backoff

    lines: list[str] = []
    server = _FakeServer(lambda ws: ws.close(1011, "boom"))
    try:
        sender = _sender(tmp_path, server.port, lines)
        sender.backoff = Backoff(0.01, 0.08, 0.25, rand=lambda: 0.5)

        def stop_after_six():
            wait_until(lambda: server.connections >= 6 or sender._stop.is_set(), 60, step=0.005)
            sender._stop.set()

        threading.Thread(target=stop_after_six, daemon=True).start()
        assert sender.run() == 0
    finally:
        server.close()
    waits = [float(m.group(1)) for line in lines if (m := re.search(r"retrying in ([\d.]+) s", line))]
    assert waits == [0.01, 0.02, 0.04], lines  # the same reason again: printed 3 times, then every 10th
    assert sender.backoff.failures >= 5  # a handshake alone never reset it
    ended = [line for line in lines if "connection lost" in line]
    assert ended[0] == "send: connection lost: the server closed it (1011 internal error: boom); retrying in 0.01 s"
    assert "(2 times in a row)" in ended[1]


def test_a_message_too_big_from_the_server_is_named(tmp_path):
    from sensors.send import MAX_MESSAGE_BYTES, Backoff

    def too_big(ws):
        ws.send(b"x" * (2 * MAX_MESSAGE_BYTES))
        try:
            ws.recv(timeout=5)
        except Exception:  # noqa: BLE001 - the client closes with 1009
            pass

    lines: list[str] = []
    server = _FakeServer(too_big)
    try:
        sender = _sender(tmp_path, server.port, lines)
        sender.backoff = Backoff(0.01, 0.02, 0.0)
        threading.Thread(target=lambda: (wait_for_lines(lines, "message too big"), sender._stop.set()),
                         daemon=True).start()
        assert sender.run() == 0
    finally:
        server.close()
    line = next(line for line in lines if "message too big" in line)
    assert line.startswith("send: connection lost: the server sent a message too big (over 1048576 bytes; "
                           "closed with 1009 message too big"), line
    assert len(line) < 300


def wait_for_lines(lines: list[str], text: str, timeout: float = 20.0) -> None:
    wait_until(lambda: any(text in line for line in lines), timeout)


def test_only_a_connection_that_stayed_up_and_carried_frames_resets_the_backoff(tmp_path, monkeypatch):
    from sensors import send

    sender = _sender(tmp_path, 9, [])
    now = [100.0]
    monkeypatch.setattr(send.time, "monotonic", lambda: now[0])
    for _ in range(4):
        sender.backoff.next()
    now[0] += send.STABLE_S + 1  # up long enough, but no frame sent on it
    sender._ended(100.0, sender.stats.sent)
    assert sender.backoff.failures == 4
    sender.stats.sent += 3
    now[0] = 100.0 + send.STABLE_S / 2  # frames sent, but down again within STABLE_S
    sender._ended(100.0, 0)
    assert sender.backoff.failures == 4
    now[0] = 100.0 + send.STABLE_S
    sender._ended(100.0, 0)
    assert sender.backoff.failures == 0


class _Firehose:
    """A live source of 20,000-point frames as fast as they are taken (fills a stalled socket fast)."""

    name, live = "firehose", True

    def __init__(self) -> None:
        from sensors.base import SourceStats

        self.stats = SourceStats()
        self._closed = threading.Event()
        self._points = np.zeros((20_000, 3), np.float32)

    def frames(self):
        from sensors.base import SensorFrame

        while not self._closed.is_set():
            yield SensorFrame(self._points, time.time())
            time.sleep(0.01)

    def close(self) -> None:
        self._closed.set()


def test_a_server_that_stops_taking_frames_is_dropped_as_stalled(monkeypatch):
    from sensors import send

    monkeypatch.setattr(send, "SEND_TIMEOUT_S", 0.5)
    release = threading.Event()
    server = _FakeServer(lambda ws: release.wait(30))  # accepts, never reads: the sends fill up and block
    lines: list[str] = []
    try:
        sender = Sender(_Firehose(), f"ws://127.0.0.1:{server.port}", SENSOR, print_fn=lines.append)
        sender.backoff = send.Backoff(0.01, 0.02, 0.0)
        threading.Thread(target=lambda: (wait_for_lines(lines, "stalled", 60), sender._stop.set()),
                         daemon=True).start()
        assert sender.run() == 0
    finally:
        release.set()
        server.close()
    assert any(line.startswith("send: connection lost: the server took no frame for 0.5 s (stalled)")
               for line in lines), lines
