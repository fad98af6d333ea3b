"""The browser viewer: the MOVC point feed, the page in headless Chromium against a live server.

Chromium is Debian's (/usr/bin/chromium), driven by Playwright's Python client; WebGL runs on
SwiftShader. The end-to-end test runs a real `movin demo` (MOVIN_DEMO_CHECKPOINT=path picks the
weights if the shipped ones are not there yet); the other page test uses an in-process server with
the virtual LiDAR and a stand-in estimator, so the page logic is tested whatever the model's state.
``MOVIN_VIEWER_SCREENSHOT=docs/viewer.png`` makes the demo test save the screenshot the docs show.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from server.hub import FrameResult
from server.viewer import (
    FLAG_CALIBRATED,
    FLAG_JOINTS,
    FLAG_MASK,
    FLAG_POSE,
    POINTS_HEADER,
    VENDOR,
    decimate,
    decode_points,
    encode_points,
)

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run"]
DEMO_CLIP = ROOT / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"

COUNT_PIXELS = """() => {
  const c = document.getElementById('canvas');
  const gl = c.getContext('webgl2') || c.getContext('webgl');
  const w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
  const px = new Uint8Array(w * h * 4);
  gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
  let lit = 0, person = 0, bone = 0;
  for (let i = 0; i < px.length; i += 4) {
    const r = px[i], g = px[i + 1], b = px[i + 2];
    if (Math.max(r, g, b) > 60) lit++;
    if (r > 180 && g > 90 && g < 190 && b < 90) person++;      // #ff8c2a
    if (g > 150 && b > 140 && r < 140) bone++;                // #5fe0d0
  }
  return {w, h, lit, person, bone};
}"""


# --- the point feed, without a browser ------------------------------------------------------------


def _result(n=50, fg=True, pose=None, seq=7):
    rng = np.random.default_rng(0)
    s = rng.normal(size=(n, 3)).astype(np.float32)
    mask = (np.arange(n) % 5 == 0) if fg else None
    return FrameResult("demo", seq, 12.5, s, s + 1, mask, pose, {"total": 4.5}, "tracking")


def test_points_message_round_trip():
    T = np.eye(4)
    T[:3, 3] = [0.1, 1.3, -0.2]
    r = _result()
    data = encode_points(r, T)
    assert data[:4] == b"MOVC" and POINTS_HEADER.size == 96
    got = decode_points(data)
    assert got["flags"] == FLAG_CALIBRATED | FLAG_MASK
    assert got["seq"] == 7 and got["timestamp"] == 12.5 and got["total"] == 50
    assert got["latency_ms"] == pytest.approx(4.5)
    np.testing.assert_array_equal(got["points"], r.s_points)
    np.testing.assert_array_equal(got["mask"], r.foreground)
    np.testing.assert_allclose(got["T_world_sensor"], T, atol=1e-6)
    # column-major, as three.js Matrix4.fromArray reads it: the translation is elements 12..14
    m = np.frombuffer(data, "<f4", 16, 32)
    np.testing.assert_allclose(m[12:15], [0.1, 1.3, -0.2], atol=1e-6)


def test_points_message_uncalibrated_and_with_pose():
    r = _result(fg=False, pose=object())
    got = decode_points(encode_points(r, None))
    assert got["flags"] == FLAG_POSE and got["mask"] is None
    # the default transform shows the raw cloud upright: sensor z (up) -> world y
    np.testing.assert_allclose(got["T_world_sensor"][:3, :3] @ [0, 0, 1], [0, 1, 0], atol=1e-6)
    with pytest.raises(ValueError, match="need"):
        decode_points(encode_points(r, None)[:-4])
    with pytest.raises(ValueError, match="MOVC"):
        decode_points(b"XXXX" + encode_points(r, None)[4:])


def test_points_message_carries_the_server_joints():
    class P:
        positions = np.arange(66, dtype=np.float64).reshape(22, 3) / 10

    for n, fg in ((51, True), (51, False), (0, True)):  # odd counts: the mask needs padding before the joints
        got = decode_points(encode_points(_result(n=n, fg=fg, pose=P()), None))
        assert got["flags"] & FLAG_JOINTS and got["flags"] & FLAG_POSE
        np.testing.assert_allclose(got["joints"], P.positions, atol=1e-6)
        assert len(got["points"]) == n


def test_decimation_keeps_every_person_point():
    fg = np.zeros(1000, bool)
    fg[100:130] = True
    keep = decimate(1000, fg, 200)
    assert len(keep) == 200 and fg[keep].sum() == 30 and np.all(np.diff(keep) > 0)
    assert decimate(100, fg[:100], 200) is None
    got = decode_points(encode_points(_result(n=1000), None, max_points=100))
    # 200 of the 1000 points are the person: over the budget, the person alone fills it
    assert len(got["points"]) == 100 and got["total"] == 1000 and got["mask"].all()


def test_vendored_three_matches_the_lock():
    lock = json.loads((ROOT / "package-lock.json").read_text())
    version = lock["packages"]["node_modules/three"]["version"]
    assert json.loads((ROOT / "package.json").read_text())["dependencies"]["three"] == version  # pinned
    if not (VENDOR / "three.module.js").is_file():
        pytest.skip("three.js is not vendored yet: run scripts/setup.sh")
    assert (VENDOR / "VERSION").read_text().strip() == version
    revision = re.search(r"REVISION = '(\d+)'", (VENDOR / "three.core.js").read_text()).group(1)
    assert version.split(".")[1] == revision


def test_page_and_feed_are_served(tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import Settings
    from tests.server_doubles import fake_factory

    app = create_app(Settings(data_dir=tmp_path), estimator_factory=fake_factory())
    with TestClient(app) as client:
        if (VENDOR / "three.module.js").is_file():
            r = client.get("/")
            assert r.status_code == 200 and "/web/viewer.js" in r.text
            assert client.get("/web/vendor/three/three.module.js").status_code == 200
        assert client.get("/web/viewer.js").status_code == 200
        with client.websocket_connect("/ws/points/demo?max_points=abc") as ws:
            msg = json.loads(ws.receive_text())
            assert msg["type"] == "error" and "max_points" in msg["message"]
        with client.websocket_connect("/ws/points/demo") as ws:
            assert json.loads(ws.receive_text())["type"] == "hello"
        monkeypatch.setattr("server.viewer.VENDOR", tmp_path / "nothing")
        r = client.get("/")
        assert r.status_code == 503 and "scripts/setup.sh" in r.text


# --- the page in Chromium ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"SKIPPED: needs Debian's chromium at {CHROMIUM}")
    if not (VENDOR / "three.module.js").is_file():
        pytest.skip("SKIPPED: three.js is not vendored: run scripts/setup.sh")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _stats(page) -> dict:
    return page.evaluate("window.movinViewer ? window.movinViewer.stats : null")


def _wait(page, condition: str, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if page.evaluate(condition):
            return
        time.sleep(0.1)
    raise AssertionError(f"{what} within {timeout} s; stats: {_stats(page)}")


def _server(base: str, sensor: str) -> dict:
    """The server's own account of ``sensor`` (``GET /api/sensors``)."""
    return next(s for s in httpx.get(f"{base}/api/sensors", timeout=10).json() if s["sensor"] == sensor)


def check_live_page(page, base: str, sensor: str = "demo") -> dict:
    """The viewer's end-to-end checks; returns the measurements."""
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{base}/")
    _wait(page, "window.movinViewer && window.movinViewer.stats.connected", 20, "the page did not connect")
    _wait(page, "window.movinViewer.stats.frames > 5", 10, "no point frames")
    # The page keeps up with the server, whatever rate a loaded machine leaves it: the point frames
    # it counts rise with the frames the server processed over the same 3 s.
    p0, f0, t0 = _server(base, sensor)["frames_processed"], _stats(page)["frames"], time.monotonic()
    time.sleep(3.0)
    p1, f1, t1 = _server(base, sensor)["frames_processed"], _stats(page)["frames"], time.monotonic()
    rate, served = (f1 - f0) / (t1 - t0), p1 - p0
    assert served > 0 and f1 - f0 >= 0.75 * served, (
        f"stats.frames rose by {f1 - f0} ({rate:.1f}/s) while the server processed {served} frames")
    stats = _stats(page)
    assert stats["points"] > 0 and stats["sensor"] == sensor
    server_fps = _server(base, sensor)["fps"]
    assert abs(stats["fps"] - server_fps) <= 0.25 * server_fps + 2, (stats, server_fps)

    _wait(page, "window.movinViewer.stats.renders > 2", 5, "nothing rendered")
    # The demo clip loops: look a few times, so a frame where the performer is out of view
    # (the loop's seam) does not count as "nothing drawn".
    for _ in range(5):
        pixels = page.evaluate(COUNT_PIXELS)
        if pixels["person"] > 20:
            break
        time.sleep(0.4)
    assert pixels["lit"] > 0.01 * pixels["w"] * pixels["h"], pixels
    assert pixels["person"] > 20, f"no person drawn: {pixels}"

    before = httpx.get(f"{base}/api/sensors/{sensor}/calibration?background=false").json()
    time.sleep(1.1)  # the calibration's `created` has a resolution of one second
    page.click("#btnGround")
    _wait(page, "[...document.querySelectorAll('#log li')].some(li => /ground estimated|calibration failed/"
                ".test(li.textContent))", 20, "estimate ground gave no answer")
    after = httpx.get(f"{base}/api/sensors/{sensor}/calibration?background=false").json()
    assert after["created"] != before["created"], "estimate ground did not change the calibration"
    assert after["ground"] is not None
    _wait(page, f"document.getElementById('calCreated').textContent !== {json.dumps('—')}", 5,
          "the panel does not show the calibration")
    assert not errors, errors
    return {"rate": rate, "pixels": pixels, "points": stats["points"], "person": stats["person"]}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DemoProcess:
    """`movin demo` in a subprocess, its output in a file (a full pipe would stall it)."""

    def __init__(self, tmp: Path, extra: list[str] = ()) -> None:
        self.port = _free_port()
        self.log_path = tmp / "demo.log"
        self._log = self.log_path.open("w")
        args = [sys.executable, "-m", "server.cli", "demo", "--no-browser", "--port", str(self.port),
                "--data-dir", str(tmp / "data"), *extra]
        if os.environ.get("MOVIN_DEMO_CHECKPOINT"):
            args += ["--checkpoint", os.environ["MOVIN_DEMO_CHECKPOINT"]]
        self.proc = subprocess.Popen(args, cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.url = f"http://127.0.0.1:{self.port}"

    def wait_streaming(self, timeout: float = 90) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                text = self.log_path.read_text()
                if "checkpoint" in text and "does not exist" in text:
                    pytest.skip(f"SKIPPED: movin demo has no model weights yet: {text.strip().splitlines()[-1]}")
                raise AssertionError(f"movin demo exited:\n{text[-3000:]}")
            try:
                s = httpx.get(f"{self.url}/api/sensors/demo", timeout=2)
                if s.status_code == 200 and s.json().get("calibrated") and s.json().get("poses", 0) > 0:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise AssertionError(f"movin demo did not stream within {timeout} s:\n{self.log_path.read_text()[-3000:]}")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self._log.close()


@pytest.mark.browser
@pytest.mark.slow
def test_viewer_on_movin_demo(browser, tmp_path):
    """The viewer's end-to-end check against a real `movin demo`."""
    demo = DemoProcess(tmp_path)
    try:
        demo.wait_streaming()
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        got = check_live_page(page, demo.url)
        assert _stats(page)["poses"] > 0, "the page got no poses from the demo"
        print(f"viewer on movin demo: {got}")
        shot = os.environ.get("MOVIN_VIEWER_SCREENSHOT")  # docs/viewer.png is made this way
        if shot:
            page.set_viewport_size({"width": 1440, "height": 860})
            time.sleep(2.0)
            page.screenshot(path=shot)
        page.close()
    finally:
        demo.stop()


class LocalServer:
    """The app in-process with the virtual LiDAR and a stand-in estimator (tests.server_doubles)."""

    def __init__(self, data_dir: Path, port: int = 0) -> None:
        from server.app import create_app
        from server.main import ServerThread
        from server.settings import Settings
        from server.sources import make_source
        from tests.server_doubles import fake_factory

        settings = Settings(data_dir=data_dir, port=port)
        source = make_source(f"sim:{DEMO_CLIP}", "demo", auto_calibrate="always")
        app = create_app(settings, estimator_factory=fake_factory(), sources=[source])
        self.srv = ServerThread(app, settings, port=port).start()
        self.url = self.srv.url
        self.port = self.srv.port

    def stop(self) -> None:
        self.srv.stop()


@pytest.mark.browser
@pytest.mark.slow
def test_viewer_page_reconnects_and_reports(browser, tmp_path):
    """The page against an in-process server: live figures, drawing, estimate ground, recording,
    and the words it shows when the server goes away, then its reconnection."""
    server = LocalServer(tmp_path)
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        deadline = time.monotonic() + 30
        while not httpx.get(f"{server.url}/api/sensors/demo").json().get("calibrated"):
            assert time.monotonic() < deadline, "the in-process demo did not calibrate"
            time.sleep(0.3)
        check_live_page(page, server.url)
        # recording from the panel, then the BVH link
        page.click("#btnRecord")
        _wait(page, "document.getElementById('recLabel').textContent === 'Stop recording'", 5,
              "recording did not start")
        time.sleep(1.5)
        page.click("#btnRecord")
        _wait(page, "!document.getElementById('bvhLink').classList.contains('hidden')", 10, "no BVH link")
        href = page.get_attribute("#bvhLink", "href")
        r = httpx.get(server.url + href)
        assert r.status_code == 200 and r.text.startswith("HIERARCHY")
        # the server goes away: the page says so, in words
        port = server.port
        server.stop()
        _wait(page, "!window.movinViewer.stats.connected", 10, "the page still claims a connection")
        _wait(page, "/cannot be reached|Lost the connection/.test(document.getElementById('banner').textContent)",
              10, "no words about the lost server")
        # ... and comes back by itself
        server = LocalServer(Path(tempfile.mkdtemp(dir=tmp_path)), port=port)
        _wait(page, "window.movinViewer.stats.connected", 20, "the page did not reconnect")
        f0 = _stats(page)["frames"]
        time.sleep(1.0)
        assert _stats(page)["frames"] > f0 + 10
        _wait(page, "document.getElementById('banner').classList.contains('hidden')", 10, "the banner stayed")
    finally:
        page.close()
        server.stop()


@pytest.mark.browser
@pytest.mark.slow
def test_viewer_draws_the_display_rate_stream_and_reports_pose_to_apply(browser, tmp_path):
    """The page asks for ``?rate=60``, draws the skeleton from its joints (every display frame while
    it streams) and tells the server its pose-to-apply, which /api/metrics then shows."""
    server = LocalServer(tmp_path)
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        deadline = time.monotonic() + 30
        while not httpx.get(f"{server.url}/api/sensors/demo").json().get("calibrated"):
            assert time.monotonic() < deadline, "the in-process demo did not calibrate"
            time.sleep(0.3)
        page.goto(f"{server.url}/")
        _wait(page, "window.movinViewer && window.movinViewer.stats.displayRate", 30, "no display-rate stream")
        assert _stats(page)["streamRate"] == 60
        _wait(page, "window.movinViewer.stats.poseToApplyMs !== null", 10, "no pose-to-apply measured")
        _wait(page, "document.getElementById('figApply').textContent !== '—'", 5, "the panel shows no pose-to-apply")

        def reports() -> float:
            text = httpx.get(f"{server.url}/api/metrics").text
            line = next((x for x in text.splitlines()
                         if x.startswith('movin_stage_latency_seconds_count{sensor="demo",stage="apply"}')), None)
            return 0.0 if line is None else float(line.split()[-1])

        deadline = time.monotonic() + 10
        while reports() < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert reports() >= 2, "the server counted no apply report from the page"
        assert not errors, errors
    finally:
        page.close()
        server.stop()
