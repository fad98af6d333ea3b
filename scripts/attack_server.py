#!/usr/bin/env python
"""Attack a real ``movin serve`` on loopback the way a hostile or broken client would (issue 17).

The server runs in its own process with ``MOVIN_TOKEN`` set (the shipped weights); a reference
sensor streams the virtual LiDAR (the bundled walk clip) at 20 Hz, calibrated over REST, and a pose
client counts its poses. Each attack runs in a child process of its own (so that its work does not
starve this process's clients), while the reference is measured:

1. two unauthenticated 50 MB ``PUT .../calibration`` bodies (one with Content-Length, one chunked):
   their statuses, the server's memory growth (RSS), the reference's poses/s meanwhile;
2. one connection sending 95,000-point JSON frames as fast as it is let, then one sending the
   largest JSON frames the server parses (just under ``max_json_bytes``): the reference's poses/s;
3. NaN / Infinity in the bounded fields and the calibration documents of the issue: the statuses;
   the three hostile JSON ingest frames: the error messages, and whether the connection is open;
4. a request whose headers never end: how long until the server closes it;
5. ``max_connections`` idle connections: what a new HTTP and a new WebSocket client get, and the
   reference's poses/s meanwhile;
6. the server log: tracebacks and errors.

    python scripts/attack_server.py                      # prints a report, writes --out (JSON)
    python scripts/attack_server.py --json-limits off    # the same with JSON limits as before (comparison)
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

from server.protocol import encode_lidar_frame  # noqa: E402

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
    report["after"] = await measure(ref, srv, 5.0)
    print("after", report["after"], flush=True)
    await ref.close()
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--attack", nargs="+", help=argparse.SUPPRESS)
    p.add_argument("--seconds", type=float, default=10.0, help="length of the baseline and the JSON floods")
    p.add_argument("--json-limits", choices=["on", "off"], default="on",
                   help="off: max_json_bytes 4 MiB and no JSON budget (the server before issue 17)")
    p.add_argument("--max-json-bytes", type=int, help="the server's max_json_bytes (default: its own)")
    p.add_argument("--json-bytes-per-s", type=int, help="the server's json_bytes_per_s (default: its own)")
    p.add_argument("--json-points", type=int, default=None,
                   help="points of the second JSON flood (default: the most that fit max_json_bytes)")
    p.add_argument("--max-connections", type=int, default=1024)
    p.add_argument("--out", default=str(ROOT / "runs" / "attack_server.json"))
    args = p.parse_args(argv)
    if args.attack:
        name, port, *rest = args.attack
        fn = {"bodies": attack_bodies, "json": attack_json, "connections": attack_connections}[name]
        conv = [int(rest[0]), float(rest[1])] if rest else []
        print(json.dumps(fn(int(port), *conv)), flush=True)
        return 0

    env = {"MOVIN_MAX_CONNECTIONS": str(args.max_connections)}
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
    srv = Server(str(work / "data"), free_port(), work / "server.log", env)
    load_before = os.getloadavg()
    try:
        report = asyncio.run(run(srv, args))
    finally:
        srv.stop()
    log = srv.log_path.read_text()
    report["server_log"] = {"tracebacks": log.count("Traceback"), "error_lines": log.count(" ERROR "),
                            "lines": len(log.splitlines()), "path": str(srv.log_path)}
    report["loadavg_before"], report["loadavg_after"] = load_before, os.getloadavg()
    report["json_limits"] = {"mode": args.json_limits, **{k: v for k, v in env.items() if "JSON" in k}}
    print("server log", report["server_log"])
    print(f"load average before {load_before[0]:.2f}, after {report['loadavg_after'][0]:.2f} ({os.cpu_count()} cores)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
