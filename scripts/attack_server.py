#!/usr/bin/env python
"""Attack a real ``movin serve`` on loopback the way a hostile or broken client would.

The server runs in its own process with ``MOVIN_TOKEN`` set (the shipped weights); a reference
sensor streams the virtual LiDAR (the bundled walk clip) at 20 Hz, calibrated over REST, and a pose
client counts its poses. Each attack runs in a child process of its own (so that its work does not
starve this process's clients), while the reference is measured:

1. two unauthenticated 50 MB ``PUT .../calibration`` bodies (one with Content-Length, one chunked):
   their statuses, the server's memory growth (RSS), the reference's poses/s meanwhile;
2. one connection sending 95,000-point JSON frames as fast as it is let, then one sending the
   largest JSON frames the server parses (just under ``max_json_bytes``): the reference's poses/s;
3. NaN / Infinity in the bounded fields and hostile calibration documents: the statuses;
   the three hostile JSON ingest frames: the error messages, and whether the connection is open;
4. a request whose headers never end: how long until the server closes it;
5. ``max_connections`` idle connections: what a new HTTP and a new WebSocket client get, and the
   reference's poses/s meanwhile;
6. the server log: tracebacks and errors;

and the faults users meet (``--phases new`` runs only these):

7. a page on another origin against every WebSocket route and a REST write (and the server's own
   origin); with ``--browser``, the same from a real Chromium page served from another port, and
   the viewer on the server's own origin;
8. ``HEAD`` on read routes, a chunked over-limit body sent whole before reading, 8 MiB in fragments;
9. negative, 1e300 and backwards timestamps and a 3e38 coordinate;
10. five new sensor names that stream and leave: the server's RSS after each, and after eviction;
11. ``movin send`` against a server that accepts then closes (20 s), and one restarted after 5 s;
12. with ``--data-dir`` on a small filesystem and ``--fill-disk``: recording the reference until the
    disk is full (the state, a new start, the files, a calibration, the reference meanwhile);
13. SIGTERM at the end, connections open: the exit status.

    python scripts/attack_server.py                      # prints a report, writes --out (JSON)
    python scripts/attack_server.py --json-limits off    # the same with JSON limits as before (comparison)
    mount -t tmpfs -o size=20m tmpfs /tmp/small && \
    python scripts/attack_server.py --data-dir /tmp/small --fill-disk --browser
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import bench_server  # noqa: E402
from bench_server import free_port, pace, sim_frames  # noqa: E402

from formats.protocol import encode_lidar_frame  # noqa: E402

TOKEN = "attack-s3cret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
REF = "ref"


class Server(bench_server.Server):
    """`movin serve` with the attack's token, and its memory."""

    def __init__(self, data_dir: str, port: int, log: Path, env: dict[str, str]) -> None:
        super().__init__(None, data_dir, port, log, env={"MOVIN_TOKEN": TOKEN, **env})
        self.log_path = log
        self.ps = psutil.Process(self.proc.pid)

    def rss_mb(self) -> float:
        return self.ps.memory_info().rss / 2**20


# --- attacks: each runs in a child process (python scripts/attack_server.py --attack NAME PORT) -------


def attack_bodies(port: int) -> dict:
    """Two unauthenticated 50 MB PUT bodies at once (Content-Length and chunked), then the same two
    with the token (which the route's body limit, not the token, must stop)."""
    size = 50 * 2**20
    out = {}

    def one(kind: str) -> None:
        sock = socket.create_connection(("127.0.0.1", port))
        head = b"PUT /api/sensors/ref/calibration HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        if kind.startswith("authenticated"):
            head += f"Authorization: Bearer {TOKEN}\r\n".encode()
        head += (f"Content-Length: {size}\r\n\r\n".encode() if kind.endswith("content-length")
                 else b"Transfer-Encoding: chunked\r\n\r\n")
        sock.sendall(head)
        chunk = b"[" * 65536
        sent, reply = 0, b""
        sock.settimeout(0.0)
        t0 = time.monotonic()
        while sent < size:
            try:
                reply += sock.recv(4096)
                if reply:
                    break
            except BlockingIOError:
                pass
            except OSError:
                break
            try:
                payload = chunk if kind.endswith("content-length") else b"10000\r\n" + chunk + b"\r\n"
                sock.setblocking(True)
                sock.settimeout(1.0)
                sock.sendall(payload)
                sent += len(chunk)
                sock.settimeout(0.0)
            except OSError:
                break
        sock.settimeout(5)
        try:
            while b"\r\n\r\n" not in reply:
                data = sock.recv(4096)
                if not data:
                    break
                reply += data
        except OSError:
            pass
        status = int(reply.split(b" ", 2)[1]) if reply.startswith(b"HTTP/") else None
        out[kind] = {"status": status, "body_bytes_sent": sent, "seconds": round(time.monotonic() - t0, 3)}
        sock.close()

    for pair in (("content-length", "chunked"), ("authenticated content-length", "authenticated chunked")):
        threads = [threading.Thread(target=one, args=(k,)) for k in pair]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    return out


def attack_json(port: int, n_points: int, seconds: float) -> dict:
    """One connection sending JSON frames of ``n_points`` as fast as the socket takes them."""
    from websockets.sync.client import connect as sync_connect

    rng = np.random.default_rng(0)
    points = (rng.uniform(-1, 1, (n_points, 3)) * [4, 4, 1] + [5, 0, 0]).round(4)
    text = json.dumps({"timestamp": 1.0, "points": points.tolist()})
    sent = errors = 0
    messages: set[str] = set()
    with sync_connect(f"ws://127.0.0.1:{port}/ws/lidar/flood", max_size=None,
                      additional_headers=AUTH) as ws:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            ws.send(text)
            sent += 1
            try:
                while True:
                    error = json.loads(ws.recv(timeout=0))
                    errors += 1
                    messages.add(error["message"].split(";")[0][:90])
            except TimeoutError:
                pass
    return {"n_points": n_points, "chars": len(text), "frames_sent": sent, "errors": errors,
            "messages": sorted(messages)}


def attack_connections(port: int, n: int, hold_s: float) -> dict:
    """Open ``n`` idle connections, then try a new HTTP and a new WebSocket client."""
    from websockets.sync.client import connect as sync_connect

    idle = []
    for _ in range(n):
        try:
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        except OSError:
            break
    time.sleep(0.5)
    out: dict = {"idle_opened": len(idle)}
    try:
        r = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=5)
        out["http"] = {"status": r.status_code, "body": r.text.strip()[:80]}
    except httpx.HTTPError as e:
        out["http"] = {"error": type(e).__name__}
    try:
        with sync_connect(f"ws://127.0.0.1:{port}/ws/pose/{REF}", open_timeout=5):
            out["websocket"] = "accepted"
    except Exception as e:  # noqa: BLE001 - what the client saw is the result
        out["websocket"] = f"{type(e).__name__}: {e}"[:120]
    time.sleep(hold_s)
    for s in idle:
        s.close()
    return out


def run_attack(name: str, port: int, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, __file__, "--attack", name, str(port), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, text=True)


def attack_result(proc: subprocess.Popen, timeout: float = 120) -> dict:
    out, _ = proc.communicate(timeout=timeout)
    return json.loads(out.strip().splitlines()[-1])


# --- the reference sensor ------------------------------------------------------------------------------


class Reference:
    """The reference sensor at 20 Hz and a pose client stamping each pose's arrival."""

    def __init__(self, srv: Server, empty, people) -> None:
        self.srv, self.empty, self.people = srv, empty, people
        self.arrivals: list[float] = []
        self.stop = asyncio.Event()

    async def start(self) -> None:
        self.ingest = await connect(f"{self.srv.ws}/ws/lidar/{REF}", max_size=None, additional_headers=AUTH)
        feeder_stop = asyncio.Event()
        feeder = asyncio.ensure_future(pace(self.ingest, self.empty, feeder_stop))
        async with httpx.AsyncClient(base_url=self.srv.url, timeout=60, headers=AUTH) as http:
            while (await http.get(f"/api/sensors/{REF}")).status_code == 404:
                await asyncio.sleep(0.1)
            await asyncio.sleep(0.6)
            (await http.post(f"/api/sensors/{REF}/calibration/ground", json={"frames": 10})).raise_for_status()
            r = await http.post(f"/api/sensors/{REF}/calibration/background", json={"frames": 20, "timeout_s": 30})
            r.raise_for_status()
        feeder_stop.set()
        await feeder
        self.poses = await connect(f"{self.srv.ws}/ws/pose/{REF}?format=binary", max_size=None)
        await self.poses.recv()  # the skeleton
        self.reader = asyncio.ensure_future(self._read())
        self.sender = asyncio.ensure_future(pace(self.ingest, self.people, self.stop))

    async def _read(self) -> None:
        async for _ in self.poses:
            self.arrivals.append(time.monotonic())

    def rate(self, t0: float, t1: float) -> float:
        return sum(1 for t in self.arrivals if t0 <= t < t1) / (t1 - t0)

    async def close(self) -> None:
        self.stop.set()
        await self.sender
        await self.poses.close()
        await self.ingest.close()


async def measure(ref: Reference, srv: Server, seconds: float, proc: subprocess.Popen | None = None) -> dict:
    """The reference's poses/s and the server's RSS over ``seconds`` (or until ``proc`` exits)."""
    t0 = time.monotonic()
    rss = [srv.rss_mb()]
    while time.monotonic() - t0 < seconds or (proc is not None and proc.poll() is None):
        await asyncio.sleep(0.1)
        rss.append(srv.rss_mb())
        if time.monotonic() - t0 > 120:
            break
    t1 = time.monotonic()
    return {"seconds": round(t1 - t0, 2), "ref_poses_per_s": round(ref.rate(t0, t1), 2),
            "rss_mb_before": round(rss[0], 1), "rss_mb_max": round(max(rss), 1),
            "rss_growth_mb": round(max(rss) - rss[0], 1)}


# --- 3. bad numbers --------------------------------------------------------------------------------------


def bad_numbers(srv: Server) -> dict:
    out = {}
    with httpx.Client(base_url=srv.url, headers={**AUTH, "content-type": "application/json"}, timeout=30) as http:
        for route, body in (("ground", '{"distance_threshold": NaN}'), ("ground", '{"distance_threshold": Infinity}'),
                            ("ground", '{"ransac_n": NaN}'), ("background", '{"timeout_s": NaN}'),
                            ("background", '{"timeout_s": Infinity}'), ("background", '{"frames": -Infinity}')):
            r = http.post(f"/api/sensors/{REF}/calibration/{route}", content=body)
            out[f"POST {route} {body}"] = r.status_code
        doc = http.get(f"/api/sensors/{REF}/calibration").json()
        changes = {
            "background params[0] NaN": lambda d: d["background"]["arrays"]["params"]["data"].__setitem__(0, math.nan),
            "T_world_sensor translation 1e308": lambda d: d["T_world_sensor"][0].__setitem__(3, 1e308),
            "ground.height NaN": lambda d: d["ground"].__setitem__("height", math.nan),
            "sensor.h_fov_deg NaN": lambda d: d["sensor"].__setitem__("h_fov_deg", math.nan),
        }
        for name, change in changes.items():
            bad = json.loads(json.dumps(doc))
            change(bad)
            r = http.put("/api/sensors/attacked/calibration", content=json.dumps(bad))
            out[f"PUT calibration, {name}"] = f"{r.status_code} {r.json().get('detail', '')[:90]}"
    return out


async def hostile_json(srv: Server) -> dict:
    frames = {
        "401-digit timestamp": '{"timestamp": 1' + "0" * 400 + ', "points": []}',
        "401-digit coordinate": '{"timestamp": 1.0, "points": [[1' + "0" * 400 + ", 0, 0]]}",
        "5,000-digit integer": '{"timestamp": 1.0, "points": [[' + "9" * 5000 + ", 0, 0]]}",
        "nesting 100,000 deep": '{"timestamp": 1.0, "points": ' + "[" * 100_000 + "]" * 100_000 + "}",
    }
    out = {}
    async with connect(f"{srv.ws}/ws/lidar/hostile", max_size=None, additional_headers=AUTH) as ws:
        for name, text in frames.items():
            await ws.send(text)
            reply = json.loads(await asyncio.wait_for(ws.recv(), 10))
            out[name] = reply["message"][:90]
        await ws.send(encode_lidar_frame(1.0, np.zeros((1, 3), np.float32)))
        pong = await ws.ping()
        await asyncio.wait_for(pong, 5)
        out["connection after them"] = "open (ping answered)"
    return out


def headers_never_end(port: int, result: dict) -> None:
    sock = socket.create_connection(("127.0.0.1", port))
    sock.sendall(b"GET /api/health HTTP/1.1\r\nHost: x\r\nX-Never-Ends: ")
    t0 = time.monotonic()
    sock.settimeout(150)
    data = b""
    try:
        while chunk := sock.recv(4096):
            data += chunk
    except OSError as e:
        result["error"] = type(e).__name__
    result["closed_after_s"] = round(time.monotonic() - t0, 2)
    result["reply"] = data.split(b"\r\n", 1)[0].decode(errors="replace")
    sock.close()


# --- faults users meet ------------------------------------------------------------------------------


def _ws_handshake(port: int, path: str, extra: str = "") -> socket.socket:
    import base64

    key = base64.b64encode(os.urandom(16)).decode()
    sock = socket.create_connection(("127.0.0.1", port))
    sock.sendall((f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n").encode())
    return sock


def origins(srv: Server) -> dict:
    """A page on another origin against every WebSocket route and a REST write; the server's own origin."""
    from websockets.sync.client import connect as sync_connect

    out = {}
    for origin in ("http://127.0.0.1:18150", "null", srv.url):
        if origin == srv.url:
            r = httpx.get(f"{srv.url}/api/sensors/intruder")
            out["sensor 'intruder' after the refused ingests"] = r.status_code
        for path in (f"/ws/pose/{REF}", "/ws/lidar/intruder", f"/ws/points/{REF}"):
            try:
                with sync_connect(srv.ws + path, additional_headers={"Origin": origin, **AUTH}, open_timeout=5) as ws:
                    if "/lidar/" in path:  # ingest answers only errors: a frame, then a ping
                        ws.send(encode_lidar_frame(time.time(), np.zeros((1, 3), np.float32)))
                        if ws.ping().wait(5):
                            out[f"WS {path} Origin {origin}"] = "open, a frame taken, ping answered"
                            continue
                    first = ws.recv(timeout=5)
                    out[f"WS {path} Origin {origin}"] = f"open, first message {len(first)} bytes"
            except Exception as e:  # noqa: BLE001 - the close is the result
                rcvd = getattr(e, "rcvd", None)
                out[f"WS {path} Origin {origin}"] = f"closed {rcvd.code} {rcvd.reason!r}" if rcvd else repr(e)[:80]
        r = httpx.post(f"{srv.url}/api/sensors/{REF}/recordings/stop", headers={"Origin": origin, **AUTH})
        out[f"POST .../recordings/stop Origin {origin}"] = f"{r.status_code} {r.json().get('detail', '')[:70]}"
    return out


def edges(srv: Server) -> dict:
    """HEAD, a chunked over-limit body sent whole before reading, 8 MiB in 1 MiB fragments."""
    from websockets.sync.client import connect as sync_connect

    out = {}
    for path in ("/api/health", "/api/sensors", "/api/recordings", "/"):
        r = httpx.head(srv.url + path)
        out[f"HEAD {path}"] = f"{r.status_code}, body {len(r.content)} bytes"
    sock = socket.create_connection(("127.0.0.1", srv.port))
    sock.sendall(f"POST /api/sensors/{REF}/calibration/ground HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {TOKEN}\r\n"
                 "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n".encode())
    try:
        for _ in range(64):  # 4 MiB against a 64 KiB limit, all sent before reading
            sock.sendall(b"10000\r\n" + b" " * 65536 + b"\r\n")
        sock.sendall(b"0\r\n\r\n")
        sock.settimeout(10)
        reply = sock.recv(4096)
        out["chunked 4 MiB body, limit 64 KiB, read after sending"] = reply.split(b"\r\n", 1)[0].decode()
    except OSError as e:
        out["chunked 4 MiB body, limit 64 KiB, read after sending"] = f"{type(e).__name__}: {e}"
    sock.close()
    for size in (1 << 20, 1 << 16):
        try:
            with sync_connect(f"{srv.ws}/ws/lidar/frag", additional_headers=AUTH, max_size=None) as ws:
                ws.send(iter([b"\0" * size] * ((8 << 20) // size)))
                ws.recv(timeout=10)
                out[f"8 MiB in {size} B fragments"] = "no close"
        except Exception as e:  # noqa: BLE001 - the close is the result
            rcvd = getattr(e, "rcvd", None)
            out[f"8 MiB in {size} B fragments"] = f"close {rcvd.code} {rcvd.reason[:60]!r}" if rcvd else repr(e)[:80]
    return out


async def bad_frames(srv: Server) -> dict:
    """Negative, 1e300 and backwards timestamps; a 3e38 coordinate."""
    pts = np.random.default_rng(0).uniform(-3, 3, (500, 3)).astype(np.float32) + [5, 0, 0]
    far = np.concatenate([pts, [[3e38, 0, 0]]]).astype(np.float32)
    out = {}
    async with connect(f"{srv.ws}/ws/lidar/clock", max_size=None, additional_headers=AUTH) as ws:
        await ws.send(encode_lidar_frame(500.0, pts))  # the session first (a model load: seconds under load)
        while httpx.get(f"{srv.url}/api/sensors/clock").json().get("frames_processed", 0) < 1:
            await asyncio.sleep(0.1)
        # (name, timestamp, points, an answer expected)
        for name, t, p, answered in (("timestamp -1", -1.0, pts, True), ("timestamp 1e300", 1e300, pts, True),
                                     ("timestamp 1000", 1000.0, pts, False),
                                     ("timestamp 999 (backwards)", 999.0, pts, True),
                                     ("timestamp 1001, a point at 3e38", 1001.0, far, False)):
            await ws.send(encode_lidar_frame(t, p))
            try:
                reply = json.loads(await asyncio.wait_for(ws.recv(), 10.0 if answered else 1.0))
                out[name] = f"{reply['type']}: {reply['message'][:90]}"
            except asyncio.TimeoutError:
                out[name] = "accepted (no reply)"
        while httpx.get(f"{srv.url}/api/sensors/clock").json().get("frames_processed", 0) < 4:
            await asyncio.sleep(0.1)
    info = httpx.get(f"{srv.url}/api/sensors/clock").json()
    out["sensor counters"] = {k: info[k] for k in ("frames_in", "frames_rejected", "frames_repaired")}
    metrics = httpx.get(f"{srv.url}/api/metrics").text
    out["metrics"] = [line for line in metrics.splitlines() if 'sensor="clock"' in line and
                      ("repaired" in line or "dropped" in line)]
    return out


async def departed(srv: Server, n: int, idle_s: float) -> dict:
    """Sensors that come and go (``session_idle_s`` = ``idle_s``): ``n`` new names at once (the
    memory of ``n`` sessions), all leaving; then ``n`` more one after the other, each evicted before
    the next comes. The server's RSS at each step."""
    empty, _ = sim_frames()
    names = lambda: [s["sensor"] for s in httpx.get(f"{srv.url}/api/sensors").json()]  # noqa: E731

    async def gone(name: str) -> float:
        t0 = time.monotonic()
        while name in names() and time.monotonic() - t0 < idle_s * 3 + 30:
            await asyncio.sleep(0.25)
        return round(time.monotonic() - t0, 1)

    out: dict = {"rss_mb_before": round(srv.rss_mb(), 1)}
    sockets = [await connect(f"{srv.ws}/ws/lidar/together{i}", max_size=None, additional_headers=AUTH)
               for i in range(n)]
    for k in range(20):
        for ws in sockets:
            await ws.send(encode_lidar_frame(time.time(), empty[k % len(empty)]))
        await asyncio.sleep(0.05)
    while sum(s["sensor"].startswith("together") and s["frames_processed"] > 0
              for s in httpx.get(f"{srv.url}/api/sensors").json()) < n:  # every session made, its model loaded
        await asyncio.sleep(0.25)
    together = round(srv.rss_mb(), 1)
    for ws in sockets:
        await ws.close()
    waits = [await gone(f"together{i}") for i in range(n)]
    await asyncio.sleep(1.0)
    out[f"{n} at once"] = {"rss_mb_with_all_connected": together,
                           "mb_per_session": round((together - out["rss_mb_before"]) / n, 1),
                           "evicted_s_after_leaving": max(waits), "rss_mb_after_eviction": round(srv.rss_mb(), 1)}
    rss = []
    for i in range(n):
        async with connect(f"{srv.ws}/ws/lidar/visitor{i}", max_size=None, additional_headers=AUTH) as ws:
            for k in range(20):
                await ws.send(encode_lidar_frame(time.time(), empty[k % len(empty)]))
                await asyncio.sleep(0.05)
        await gone(f"visitor{i}")
        rss.append(round(srv.rss_mb(), 1))
    out[f"{n} one after the other"] = {"rss_mb_after_each_evicted": rss}
    out["sessions_left"] = names()
    out["evicted_total"] = _metric(srv, "movin_sessions_evicted_total")
    return out


def _metric(srv: Server, name: str) -> float:
    text = httpx.get(f"{srv.url}/api/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.split("{")[0].split(" ")[0] == name)


def _panel(srv: Server) -> dict:
    """What the viewer's recording panel shows (Chromium, the server's own origin)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=["--no-sandbox",
                                    "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        page = browser.new_page()
        page.goto(f"{srv.url}/?sensor={REF}&token={TOKEN}")
        page.wait_for_function("!document.getElementById('recError').classList.contains('hidden')", timeout=20000)
        out = {"recError": page.inner_text("#recError"), "diskWarning": page.inner_text("#diskWarning"),
               "button": page.inner_text("#recLabel")}
        browser.close()
    return out


async def fill_disk(ref: Reference, srv: Server, data_dir: Path, browser: bool = False) -> dict:
    """Record the reference until the data disk is full: the state, a new start, the files, a calibration."""
    out: dict = {}
    async with httpx.AsyncClient(base_url=srv.url, headers=AUTH, timeout=30) as http:
        out["health before"] = (await http.get("/api/health")).json()
        r = await http.post(f"/api/sensors/{REF}/recordings")
        out["start"] = r.status_code
        rid = r.json()["id"]
        t0 = time.monotonic()
        polls: list[tuple[float, str, int]] = []
        while time.monotonic() - t0 < 120:
            info = (await http.get(f"/api/recordings/{rid}")).json()
            polls.append((time.monotonic() - t0, info["state"], info["frames"]))
            if info["state"] != "recording":
                break
            await asyncio.sleep(0.05)
        out["recording"] = info
        out["seconds to failed"] = round(polls[-1][0], 2)
        out["state polls (every 50 ms): last two"] = polls[-2:]
        m = await measure(ref, srv, 5.0)
        out["reference after the disk filled"] = m
        r = await http.post(f"/api/sensors/{REF}/recordings")
        out["new start"] = f"{r.status_code} {r.json().get('detail', '')}"
        filler = data_dir / "filler.bin"  # the failed take was cut back to its last flush: fill what that freed
        with open(filler, "wb") as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        out["free after filling"] = (await http.get("/api/health")).json()["free_bytes"]
        r = await http.post(f"/api/sensors/{REF}/calibration/ground", json={"frames": 10})
        out["ground calibration on the full disk"] = f"{r.status_code} {r.json().get('detail', '')}"
        cal = await http.get(f"/api/sensors/{REF}/calibration?background=false")
        out["calibration in force after it"] = cal.json().get("created")
        out["health after"] = (await http.get("/api/health")).json()
        metrics = (await http.get("/api/metrics")).text
        out["movin_recording_failures_total"] = [line for line in metrics.splitlines()
                                                 if line.startswith("movin_recording_failures_total")]
    if browser:
        out["viewer panel"] = await asyncio.to_thread(_panel, srv)
    filler.unlink()
    files = sorted((data_dir / "recordings").glob("*"))
    out["files"] = {p.name: p.stat().st_size for p in files}
    out["zero-byte files"] = [p.name for p in files if p.stat().st_size == 0]
    return out


# --- movin send against broken servers ------------------------------------------------------------------


class FakeServer:
    """A websockets server on loopback (its own event loop on a thread) that logs each connection's
    time; ``close_at_once``: it accepts, then closes with 1011 (a server that accepts and drops at once);
    ``send_bytes``: it sends one message that big while it goes on reading the frames."""

    def __init__(self, port: int, close_at_once: bool, send_bytes: int = 0) -> None:
        from websockets.asyncio.server import serve

        self.connected: list[float] = []
        self._loop = asyncio.new_event_loop()
        ready = threading.Event()

        async def handle(ws):
            self.connected.append(time.monotonic())
            if close_at_once:
                await ws.close(1011, "internal error")
                return
            if send_bytes:
                async def big() -> None:
                    try:
                        await ws.send(b"x" * send_bytes)
                    except Exception:  # noqa: BLE001 - the client closes with 1009 while it is sent
                        pass

                asyncio.ensure_future(big())
            try:
                async for _ in ws:  # take frames until the client or shutdown closes
                    pass
            except Exception:  # noqa: BLE001 - the client went away: what it said is the result
                pass

        async def main():
            self._stop = asyncio.Event()
            async with serve(handle, "127.0.0.1", port, max_size=None):
                ready.set()
                await self._stop.wait()

        self._thread = threading.Thread(target=self._loop.run_until_complete, args=(main(),), daemon=True)
        self._thread.start()
        ready.wait(10)

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


def _movin_send(port: int) -> subprocess.Popen:
    clip = ROOT / "sim" / "assets" / "dataset-1_walk_normal_001.bvh"
    return subprocess.Popen([sys.executable, "-m", "server.cli", "send", f"sim:{clip}", "--to",
                             f"ws://127.0.0.1:{port}", "--sensor", "s", "--report", "60"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(subprocess.signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def send_backoff(port: int, seconds: float = 20.0) -> dict:
    """`movin send` against accept-then-close for ``seconds``, then against a server restarted."""
    out: dict = {}
    fake = FakeServer(port, close_at_once=True)
    proc = _movin_send(port)
    t0 = time.monotonic()
    while not fake.connected and time.monotonic() - t0 < 30:  # from its first connection (start-up: seconds)
        time.sleep(0.01)
    time.sleep(seconds - (time.monotonic() - fake.connected[0]) if fake.connected else 0)
    fake.close()
    lines = _stop(proc).splitlines()
    t = fake.connected
    out["accept-then-close"] = {
        "seconds": seconds, "connections": len(t), "gaps_s": [round(b - a, 2) for a, b in zip(t, t[1:])],
        "lines printed": len(lines), "sample": [line for line in lines if "connection lost" in line][:4]}
    fake = FakeServer(port, close_at_once=False, send_bytes=100 * 2**20)
    proc = _movin_send(port)
    t0 = time.monotonic()
    while len(fake.connected) < 2 and time.monotonic() - t0 < 30:
        time.sleep(0.1)
    fake.close()
    lines = _stop(proc).splitlines()
    out["a 100 MB message from the server"] = [line for line in lines if "lost" in line][:2]
    fake = FakeServer(port, close_at_once=False)
    proc = _movin_send(port)
    t0 = time.monotonic()
    while not fake.connected and time.monotonic() - t0 < 30:  # movin send started and streaming
        time.sleep(0.1)
    time.sleep(2.0)
    fake.close()  # the server goes away ...
    down_at = time.monotonic()
    time.sleep(5.0)
    fake = FakeServer(port, close_at_once=False)  # ... and answers again 5 s later
    up_at = time.monotonic()
    while not fake.connected and time.monotonic() - up_at < 30:
        time.sleep(0.01)
    resumed = fake.connected[0] - up_at if fake.connected else None
    time.sleep(1.0)
    fake.close()
    lines = _stop(proc).splitlines()
    out["restart"] = {"down_s": round(up_at - down_at, 2),
                      "reconnected_s_after_the_server_answered": None if resumed is None else round(resumed, 2),
                      "lines": [line for line in lines if "lost" in line or "reach" in line or "again" in line][:6]}
    return out


# --- a browser page on another origin (Chromium) --------------------------------------------------------

_EVIL_PAGE = """<!doctype html><meta charset="utf-8"><title>another origin</title><script>
window.result = {};
function probe(name, url, send) {
  return new Promise((done) => {
    const ws = new WebSocket(url);
    ws.binaryType = 'arraybuffer';
    const r = window.result[name] = {opened: false, messages: 0};
    ws.onopen = () => { r.opened = true; if (send) ws.send(new Uint8Array(send)); };
    ws.onmessage = () => { r.messages += 1; };
    ws.onclose = (e) => { r.code = e.code; r.reason = e.reason; done(); };
    setTimeout(() => { ws.close(); done(); }, 5000);
  });
}
async function run(port) {
  // A MOVL frame: magic, version 1, flags 0, timestamp, 1 point.
  const f = new DataView(new ArrayBuffer(32));
  [77, 79, 86, 76].forEach((c, i) => f.setUint8(i, c));
  f.setUint16(4, 1, true); f.setFloat64(8, Date.now() / 1000, true); f.setUint32(16, 1, true);
  f.setFloat32(20, 1.0, true);
  await Promise.all([probe('pose', `ws://127.0.0.1:${port}/ws/pose/ref`),
                     probe('lidar', `ws://127.0.0.1:${port}/ws/lidar/browser`, [...new Uint8Array(f.buffer)])]);
  try {
    const r = await fetch(`http://127.0.0.1:${port}/api/sensors/ref/recordings`, {method: 'POST', mode: 'no-cors'});
    window.result.post = r.type;
  } catch (e) { window.result.post = String(e); }
  return window.result;
}
</script>"""


def browser_check(srv: Server, page_port: int) -> dict:
    """Chromium: a page served from ``page_port`` probes the server; then the server's own viewer."""
    import http.server

    chromium = "/usr/bin/chromium"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return {"skipped": "playwright is not installed"}
    if not os.path.exists(chromium):
        return {"skipped": f"no {chromium}"}
    folder = Path(tempfile.mkdtemp(prefix="movin-origin-"))
    (folder / "index.html").write_text(_EVIL_PAGE)

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def __init__(self, *a, **kw):
            super().__init__(*a, directory=str(folder), **kw)

        def log_message(self, *a):
            pass

    page_server = http.server.ThreadingHTTPServer(("127.0.0.1", page_port), Quiet)
    threading.Thread(target=page_server.serve_forever, daemon=True).start()
    out: dict = {}
    frames_before = httpx.get(f"{srv.url}/api/sensors").json()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--use-angle=swiftshader",
                                                                        "--enable-unsafe-swiftshader"])
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{page_port}/index.html")
            out["page on another origin"] = page.evaluate(f"run({srv.port})")
            out["sensor 'browser' exists after"] = httpx.get(f"{srv.url}/api/sensors/browser").status_code
            out["recordings of ref after the POST"] = [r["id"] for r in httpx.get(f"{srv.url}/api/recordings").json()
                                                       if r.get("active")]
            viewer = browser.new_page()
            viewer.goto(f"{srv.url}/?sensor={REF}&token={TOKEN}")
            viewer.wait_for_function("document.getElementById('figPoses').textContent !== '—'", timeout=20000)
            time.sleep(3)
            out["viewer on the server's own origin"] = {
                "poses/s": viewer.inner_text("#figPoses"), "frames/s": viewer.inner_text("#figFps"),
                "connection": viewer.inner_text("#connText")}
            browser.close()
    finally:
        page_server.shutdown()
    out["sensors before"] = [s["sensor"] for s in frames_before]
    return out


# --- main ---------------------------------------------------------------------------------------------------


async def run(srv: Server, args) -> dict:
    empty, people = sim_frames()
    ref = Reference(srv, empty, people)
    await ref.start()
    report: dict = {}
    slow = {}
    slow_thread = threading.Thread(target=headers_never_end, args=(srv.port, slow), daemon=True)
    slow_thread.start()
    report["baseline"] = await measure(ref, srv, args.seconds)
    print("baseline", report["baseline"], flush=True)
    if args.phases == "new":  # only the faults users meet (7-12)
        return await new_phases(ref, srv, args, report)

    proc = run_attack("bodies", srv.port)
    m = await measure(ref, srv, 3.0, proc)
    report["bodies"] = {**m, "attack": attack_result(proc)}
    print("two 50 MB unauthenticated bodies, then two with the token", report["bodies"], flush=True)

    for n_points, label in ((95_000, "json_95000_points"), (args.json_points, f"json_{args.json_points}_points")):
        proc = run_attack("json", srv.port, str(n_points), str(args.seconds))
        m = await measure(ref, srv, args.seconds, proc)
        report[label] = {**m, "attack": attack_result(proc)}
        print(label, report[label], flush=True)

    report["bad_numbers"] = await asyncio.to_thread(bad_numbers, srv)
    print("bad numbers", json.dumps(report["bad_numbers"], indent=1), flush=True)
    report["hostile_json"] = await hostile_json(srv)
    print("hostile JSON frames", json.dumps(report["hostile_json"], indent=1), flush=True)

    proc = run_attack("connections", srv.port, str(args.max_connections + 8), "5")
    m = await measure(ref, srv, 6.0, proc)
    report["connection_cap"] = {**m, "attack": attack_result(proc)}
    print("connection cap", report["connection_cap"], flush=True)

    await asyncio.to_thread(slow_thread.join, 150)
    report["headers_never_end"] = slow
    print("headers never end", slow, flush=True)
    return await new_phases(ref, srv, args, report)


async def new_phases(ref: Reference, srv: Server, args, report: dict) -> dict:
    """The faults users meet (7-12 of the module docstring), the reference measured meanwhile."""
    for name, phase in (("origins", lambda: asyncio.to_thread(origins, srv)),
                        ("edges", lambda: asyncio.to_thread(edges, srv)),
                        ("bad_frames", lambda: bad_frames(srv)),
                        ("departed", lambda: departed(srv, args.departed, args.idle_s))):
        t0 = time.monotonic()
        task = asyncio.ensure_future(phase())
        m = await measure(ref, srv, 1.0, None)
        report[name] = await task
        report[name + "_reference"] = {**m, "ref_poses_per_s_during": round(
            ref.rate(t0, time.monotonic()), 2)}
        print(name, json.dumps(report[name], indent=1), report[name + "_reference"], flush=True)
    if args.send:
        report["send_backoff"] = await asyncio.to_thread(send_backoff, args.send_port)
        print("send back-off", json.dumps(report["send_backoff"], indent=1), flush=True)
    if args.browser:
        t0 = time.monotonic()
        report["browser"] = await asyncio.to_thread(browser_check, srv, args.page_port)
        report["browser_reference"] = round(ref.rate(t0, time.monotonic()), 2)
        print("browser", json.dumps(report["browser"], indent=1), flush=True)
    report["after"] = await measure(ref, srv, 5.0)
    print("after", report["after"], flush=True)
    if args.fill_disk:
        report["fill_disk"] = await fill_disk(ref, srv, Path(args.data_dir), args.browser)
        print("fill disk", json.dumps(report["fill_disk"], indent=1), flush=True)
    await ref.close()
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--attack", nargs="+", help=argparse.SUPPRESS)
    p.add_argument("--seconds", type=float, default=10.0, help="length of the baseline and the JSON floods")
    p.add_argument("--json-limits", choices=["on", "off"], default="on",
                   help="off: max_json_bytes 4 MiB and no JSON budget (the server before its JSON budget)")
    p.add_argument("--max-json-bytes", type=int, help="the server's max_json_bytes (default: its own)")
    p.add_argument("--json-bytes-per-s", type=int, help="the server's json_bytes_per_s (default: its own)")
    p.add_argument("--json-points", type=int, default=None,
                   help="points of the second JSON flood (default: the most that fit max_json_bytes)")
    p.add_argument("--max-connections", type=int, default=1024)
    p.add_argument("--port", type=int, default=None, help="the server's port (default: a free one)")
    p.add_argument("--data-dir", default=None, help="the server's data dir (default: a temporary folder); "
                   "a small filesystem for --fill-disk")
    p.add_argument("--fill-disk", action="store_true", help="record the reference until the data disk is full")
    p.add_argument("--idle-s", type=float, default=4.0, help="the server's session_idle_s")
    p.add_argument("--departed", type=int, default=5, help="sensor names that stream and leave")
    p.add_argument("--send", action=argparse.BooleanOptionalAction, default=True,
                   help="movin send against fake broken servers")
    p.add_argument("--send-port", type=int, default=18110)
    p.add_argument("--browser", action="store_true", help="the origin check from a real Chromium page")
    p.add_argument("--page-port", type=int, default=18150, help="where the other-origin page is served")
    p.add_argument("--phases", choices=["all", "new"], default="all", help="new: only the faults users meet (7-12)")
    p.add_argument("--out", default=str(ROOT / "runs" / "attack_server.json"))
    args = p.parse_args(argv)
    if args.attack:
        name, port, *rest = args.attack
        fn = {"bodies": attack_bodies, "json": attack_json, "connections": attack_connections}[name]
        conv = [int(rest[0]), float(rest[1])] if rest else []
        print(json.dumps(fn(int(port), *conv)), flush=True)
        return 0

    env = {"MOVIN_MAX_CONNECTIONS": str(args.max_connections), "MOVIN_SESSION_IDLE_S": str(args.idle_s),
           "MOVIN_MIN_FREE_BYTES": str(2 * 2**20)}
    if args.json_limits == "off":
        env.update(MOVIN_MAX_JSON_BYTES=str(4 * 2**20), MOVIN_JSON_BYTES_PER_S=str(2**40))
    if args.max_json_bytes:
        env["MOVIN_MAX_JSON_BYTES"] = str(args.max_json_bytes)
    if args.json_bytes_per_s:
        env["MOVIN_JSON_BYTES_PER_S"] = str(args.json_bytes_per_s)
    if args.json_points is None:  # about 26.7 characters a point as attack_json writes them
        from server.settings import Settings

        limit = int(env.get("MOVIN_MAX_JSON_BYTES", Settings().max_json_bytes))
        args.json_points = min(95_000, int(0.97 * limit / 26.7))
    work = Path(tempfile.mkdtemp(prefix="movin-attack-"))
    args.data_dir = args.data_dir or str(work / "data")
    srv = Server(args.data_dir, args.port or free_port(), work / "server.log", env)
    load_before = os.getloadavg()
    try:
        report = asyncio.run(run(srv, args))
    finally:
        from websockets.sync.client import connect as sync_connect

        held = []
        for path in (f"/ws/pose/{REF}", f"/ws/points/{REF}", f"/ws/lidar/{REF}"):
            try:
                held.append(sync_connect(srv.ws + path, additional_headers=AUTH, open_timeout=5))
            except Exception:  # noqa: BLE001 - a server that died already: its status says it
                pass
        srv.stop()  # SIGTERM, with these connections open
        for ws in held:
            ws.close()
    report["sigterm_exit_status"] = srv.proc.returncode
    log = srv.log_path.read_text()
    report["server_log"] = {"tracebacks": log.count("Traceback"), "error_lines": log.count(" ERROR "),
                            "lines": len(log.splitlines()), "path": str(srv.log_path)}
    report["loadavg_before"], report["loadavg_after"] = load_before, os.getloadavg()
    report["json_limits"] = {"mode": args.json_limits, **{k: v for k, v in env.items() if "JSON" in k}}
    print("server log", report["server_log"], "exit status after SIGTERM", report["sigterm_exit_status"])
    print(f"load average before {load_before[0]:.2f}, after {report['loadavg_after'][0]:.2f} ({os.cpu_count()} cores)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
