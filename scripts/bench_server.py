#!/usr/bin/env python
"""End-to-end server benchmark: a real ``movin serve`` process, real WebSocket clients on loopback.

For each sensor: an ingest client sends the virtual LiDAR's frames (the bundled demo clip, an
empty-room prefix first) at 20 Hz to ``/ws/lidar/<sensor>``; the ground and the background are
calibrated over REST; pose clients read ``/ws/pose/<sensor>``. Ingest-to-pose latency is the time
from just before a frame is sent (its timestamp) to the arrival of its pose at a client: the whole
path (client encode, loopback, decode, queue, segmentation, model, IK, fan-out, encode, loopback).

    python scripts/bench_server.py --checkpoint model/weights/movin.pt --clients 8 --seconds 20
    python scripts/bench_server.py --untrained --sensors 1 2 4 6      # random weights: timing only

Prints a table and writes ``--out`` (JSON). The server runs in its own process, so the clients do
not share its interpreter; both share this machine's cores, as they would on a user's laptop.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formats.protocol import decode_message, encode_lidar_frame  # noqa: E402

RATE_HZ = 20.0
EMPTY = 20


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def untrained_checkpoint(folder: Path) -> Path:
    """A checkpoint with the real architecture and random weights: the same compute, for timing."""
    import torch

    from model.config import G_DIM, LOCAL_JOINTS, X_DIM, MovinConfig
    from model.cvae import MovinCVAE
    from model.features import Normaliser
    from model.train import save_checkpoint

    torch.manual_seed(0)
    model = MovinCVAE(MovinConfig())
    J = len(LOCAL_JOINTS)
    norm = Normaliser(np.zeros(G_DIM), np.ones(G_DIM), np.zeros((J, X_DIM)), np.ones((J, X_DIM)))
    path = folder / "untrained.pt"
    save_checkpoint(path, model, norm, {"note": "untrained, for timing only"})
    return path


def sim_frames(n_clip: int = 150, people: int = 1) -> tuple[list[np.ndarray], list[np.ndarray]]:
    if people > 1:  # several performers crossing (sim.people): the bundled walk, dance and wave
        from formats.session_file import SessionFile
        from sim.assets import demo_clip_path
        from sim.people import PeopleRig, people_session_arrays

        clips = [demo_clip_path(n) for n in ("walk", "dance", "wave")[:people]]
        frames = SessionFile(people_session_arrays(PeopleRig(clips, empty_frames=EMPTY, seed=7))).frames()
        return [f.copy() for f in frames[:EMPTY]], [f.copy() for f in frames[EMPTY:EMPTY + n_clip]]
    from sim.live import VirtualLidar

    lidar = VirtualLidar(None, empty_frames=EMPTY, loop=True)
    frames = [p for _, (_, p) in zip(range(EMPTY + n_clip), lidar.frames(), strict=False)]
    return frames[:EMPTY], frames[EMPTY:]


class Server:
    def __init__(self, checkpoint: str | None, data_dir: str, port: int, log: Path,
                 env: dict[str, str] | None = None) -> None:
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--data-dir", data_dir,
               "--log-level", "warning"]
        if checkpoint:
            cmd += ["--checkpoint", checkpoint]
        self.log = open(log, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, **(env or {})})
        self.port = port
        self.url = f"http://127.0.0.1:{port}"
        self.ws = f"ws://127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(self.url + "/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server did not start; see {log}")
            time.sleep(0.2)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


async def pace(ws, frames, stop: asyncio.Event, sent: list[float] | None = None) -> None:
    """Send ``frames`` (looped) at 20 Hz on an absolute schedule until ``stop``."""
    loop = asyncio.get_running_loop()
    due = loop.time()
    i = 0
    while not stop.is_set():
        now = time.time()
        await ws.send(encode_lidar_frame(now, frames[i % len(frames)]))
        if sent is not None:
            sent.append(now)
        i += 1
        due += 1.0 / RATE_HZ
        await asyncio.sleep(max(0.0, due - loop.time()))


async def calibrate(srv: Server, sensor: str, ws, empty: list[np.ndarray]) -> None:
    stop = asyncio.Event()
    feeder = asyncio.ensure_future(pace(ws, empty, stop))
    async with httpx.AsyncClient(base_url=srv.url, timeout=60) as http:
        # The session exists once its first frame is in and its model is loaded (and traced): wait
        # for it, then for a few frames more, before asking for a calibration.
        deadline = time.time() + 60
        while (await http.get(f"/api/sensors/{sensor}")).status_code == 404:
            if time.time() > deadline:
                raise RuntimeError(f"sensor {sensor} never appeared on the server")
            await asyncio.sleep(0.1)
        await asyncio.sleep(0.6)
        r = await http.post(f"/api/sensors/{sensor}/calibration/ground", json={"frames": 10})
        r.raise_for_status()
        r = await http.post(f"/api/sensors/{sensor}/calibration/background", json={"frames": 20, "timeout_s": 30})
        r.raise_for_status()
        assert r.json()["status"] == "done", r.json()
    stop.set()
    await feeder


async def pose_reader(srv: Server, sensor: str, latencies: list[float], seqs: list[int], ready: asyncio.Event,
                      stop: asyncio.Event, fmt: str, window: dict) -> None:
    """Read poses until ``stop``; keep those that arrive after ``window["start"]``.

    Each message is stamped the moment this client has it and decoded only after the run, so that
    the clients sharing this event loop do not add their JSON parsing (or a timeout wrapper per
    message) to each other's latency."""
    arrivals: list[tuple[float, str | bytes]] = []
    async with connect(f"{srv.ws}/ws/pose/{sensor}?format={fmt}", max_size=None) as ws:
        skeleton = decode_message(await ws.recv())
        assert skeleton["type"] == "skeleton"
        ready.set()
        closer = asyncio.ensure_future(_close_on(stop, ws))
        async for raw in ws:  # ends when `stop` closes the connection
            arrivals.append((time.time(), raw))
        await closer
    for arrived, raw in arrivals:
        if arrived < window["start"]:
            continue
        if isinstance(raw, bytes):  # binary: timestamp at a fixed offset (docs/protocol.md)
            seq, ts = struct.unpack_from("<Id", raw, 12)
        else:
            msg = json.loads(raw)
            seq, ts = msg["seq"], msg["timestamp"]
        latencies.append((arrived - ts) * 1e3)
        seqs.append(seq)


async def _close_on(stop: asyncio.Event, ws) -> None:
    await stop.wait()
    await ws.close()


async def run_case(srv: Server, n_sensors: int, clients_per_sensor: int, seconds: float, warmup: float,
                   empty, people, fmt: str, tag: str) -> dict:
    sensors = [f"{tag}{i}" for i in range(n_sensors)]
    ingest = [await connect(f"{srv.ws}/ws/lidar/{s}", max_size=None) for s in sensors]
    await asyncio.gather(*(calibrate(srv, s, ws, empty) for s, ws in zip(sensors, ingest, strict=True)))
    async with httpx.AsyncClient(base_url=srv.url) as http:
        before = {s: (await http.get(f"/api/sensors/{s}")).json() for s in sensors}
    stop_read, stop_send = asyncio.Event(), asyncio.Event()
    lat = {s: [[] for _ in range(clients_per_sensor)] for s in sensors}
    seqs = {s: [[] for _ in range(clients_per_sensor)] for s in sensors}
    readies = []
    readers = []
    window = {"start": float("inf")}
    for s in sensors:
        for c in range(clients_per_sensor):
            ready = asyncio.Event()
            readies.append(ready)
            readers.append(asyncio.ensure_future(pose_reader(srv, s, lat[s][c], seqs[s][c], ready, stop_read, fmt,
                                                             window)))
    await asyncio.gather(*(r.wait() for r in readies))
    sent = {s: [] for s in sensors}
    senders = [asyncio.ensure_future(pace(ws, people, stop_send, sent[s]))
               for s, ws in zip(sensors, ingest, strict=True)]
    await asyncio.sleep(warmup)
    async with httpx.AsyncClient(base_url=srv.url) as http:
        metrics_start = (await http.get("/api/metrics")).text
    window["start"] = time.time()  # measure from here on
    for s in sensors:
        sent[s].clear()
    await asyncio.sleep(seconds)
    stop_send.set()
    await asyncio.gather(*senders)
    await asyncio.sleep(0.5)
    stop_read.set()
    await asyncio.gather(*readers)
    async with httpx.AsyncClient(base_url=srv.url) as http:
        after = {s: (await http.get(f"/api/sensors/{s}")).json() for s in sensors}
        metrics = (await http.get("/api/metrics")).text
    for ws in ingest:
        await ws.close()
    all_lat = np.concatenate([np.asarray(x) for s in sensors for x in lat[s]]) if sensors else np.zeros(0)
    per_sensor = []
    for s in sensors:
        n_sent = len(sent[s])
        got = [len(x) for x in seqs[s]]
        per_sensor.append({
            "sensor": s, "frames_sent": n_sent, "poses_per_client_min": min(got), "poses_per_client_max": max(got),
            "queue_dropped": after[s]["frames_dropped"] - before[s]["frames_dropped"],
            "poses": after[s]["poses"] - before[s]["poses"],
        })
    client_dropped = sum(float(line.split()[-1]) for line in metrics.splitlines()
                         if line.startswith("movin_client_frames_dropped_total{"))
    return {
        "sensors": n_sensors, "clients_per_sensor": clients_per_sensor, "format": fmt, "seconds": seconds,
        "latency_ms": {"median": float(np.median(all_lat)), "p90": float(np.percentile(all_lat, 90)),
                       "p99": float(np.percentile(all_lat, 99)), "max": float(all_lat.max()),
                       "n": int(len(all_lat))},
        "per_sensor": per_sensor,
        "queue_dropped": sum(p["queue_dropped"] for p in per_sensor),
        "missing_poses": sum(max(0, p["frames_sent"] - p["poses_per_client_min"]) for p in per_sensor),
        "client_dropped_total": client_dropped,
        "server_stage_ms": stage_means(metrics, metrics_start, sensors),
    }


def _stage_sums(metrics: str, sensors: list[str]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for line in metrics.splitlines():
        for i, kind in enumerate(("_sum", "_count")):
            if line.startswith(f"movin_stage_latency_seconds{kind}{{"):
                sensor = line.split('sensor="')[1].split('"')[0]
                if sensor in sensors:
                    stage = line.split('stage="')[1].split('"')[0]
                    out.setdefault(stage, [0.0, 0.0])[i] += float(line.split()[-1])
    return out


def stage_means(metrics: str, metrics_start: str, sensors: list[str]) -> dict[str, float]:
    """Mean server-side latency per stage over the measurement window (histogram sums, diffed)."""
    end, start = _stage_sums(metrics, sensors), _stage_sums(metrics_start, sensors)
    means = {}
    for stage, (total, count) in end.items():
        t0, c0 = start.get(stage, [0.0, 0.0])
        if count > c0:
            means[stage] = round(1e3 * (total - t0) / (count - c0), 3)
    return means


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="model checkpoint (default: the shipped weights)")
    p.add_argument("--untrained", action="store_true", help="random weights with the real architecture")
    p.add_argument("--clients", type=int, default=8, help="pose clients in the single-sensor case")
    p.add_argument("--sensors", type=int, nargs="*", default=[2, 4], help="sensor counts for the scaling runs")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--format", choices=["json", "binary"], default="json")
    p.add_argument("--out", default=str(ROOT / "runs" / "bench_server.json"))
    p.add_argument("--people", type=int, default=1, choices=(1, 2, 3),
                   help="performers in the room (sim.people; the server tracks up to max_people, default 4)")
    p.add_argument("--port", type=int, default=0, help="the server's port (default: a free one)")
    args = p.parse_args(argv)

    work = Path(tempfile.mkdtemp(prefix="movin-bench-"))
    checkpoint = str(untrained_checkpoint(work)) if args.untrained else args.checkpoint
    empty, people = sim_frames(people=args.people)
    srv = Server(checkpoint, str(work / "data"), args.port or free_port(), work / "server.log")
    results = []
    load_before = os.getloadavg()
    try:
        cases = [(1, args.clients, "a")] + [(n, 1, f"s{n}_") for n in args.sensors]
        for n, clients, tag in cases:
            r = asyncio.run(run_case(srv, n, clients, args.seconds, args.warmup, empty, people, args.format, tag))
            results.append(r)
            lat = r["latency_ms"]
            print(f"{n} sensor(s) x {clients} pose client(s), {args.format}: latency median {lat['median']:.2f} ms, "
                  f"p99 {lat['p99']:.2f} ms, max {lat['max']:.1f} ms (n={lat['n']}); queue drops "
                  f"{r['queue_dropped']}, missing poses {r['missing_poses']}, client drops "
                  f"{r['client_dropped_total']:.0f}; server stage means {r['server_stage_ms']}", flush=True)
    finally:
        srv.stop()
    out = {"checkpoint": "untrained (random weights)" if args.untrained else (checkpoint or "shipped"),
           "cpu_count": os.cpu_count(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
           "results": results}
    print(f"load average before {load_before[0]:.2f}, after {out['loadavg_after'][0]:.2f} "
          f"({os.cpu_count()} cores)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
