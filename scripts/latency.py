#!/usr/bin/env python
"""Motion-to-avatar latency on this machine, part by part: a real ``movin serve``, a sensor sending
the virtual LiDAR at 20 Hz, the Unity client's core under mono in a 60 fps render loop
(``unity_client/Samples~/Latency``) and Python clients, 8 pose clients in all.

Motion-to-avatar latency of a LiDAR frame: from the middle of its capture (its timestamp: the
sender stamps each frame with the time half a frame before it sends it, when its capture ends) to
the moment a client applies the first pose made from it: a Python client when it has the message,
the Unity core at the first rendered frame whose playout time reaches that pose's timestamp
(playout delay and the wait for the next render included). The parts:

    integration   middle of the capture -> its end (half a frame, 25 ms at 20 Hz: the sensor's own)
    to server     end of capture (the send) -> the server has the frame  (server_time.received)
    pipeline      -> its pose is ready (queue, segmentation, model, smoothing, IK)  (server_time.pose)
    to client     -> the first message made from it reaches a client (upsampling and fan-out included)
    playout       (Unity) that message's arrival -> the rendered frame that shows it

``total`` is the sum without the integration (the target: the 60 Hz path at p50 with 8
clients <= 40 ms); ``with integration`` adds it. Two cases, each with 8 clients on one sensor:

- ``default``: the plain stream (what every client got before ``?rate=``), the Unity core playing
  it 100 ms late (``MovinPlayout`` Interpolated), 6 plain Python clients, 1 Python client on
  ``?rate=20`` for the server's times;
- ``60hz``: ``?rate=60``, the Unity core one 60 Hz frame late (DisplayRate), 7 Python clients.

    python scripts/latency.py --seconds 20 --out docs/results/latency.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from bench_server import Server, calibrate, sim_frames  # noqa: E402

from formats.protocol import decode_message, encode_lidar_frame  # noqa: E402

RATE_HZ = 20.0
HALF_FRAME = 0.5 / RATE_HZ  # the capture's middle, before its end
SENSOR = "lat"


def build_harness(out: Path) -> Path:
    mcs = shutil.which("mcs")
    if mcs is None or shutil.which("mono") is None:
        raise SystemExit("needs Debian's mono-mcs and mono-runtime (mcs, mono)")
    exe = out / "movin-latency.exe"
    core = sorted(str(p) for p in (ROOT / "unity_client" / "Runtime" / "Core").glob("*.cs"))
    sample = str(ROOT / "unity_client" / "Samples~" / "Latency" / "Program.cs")
    subprocess.run([mcs, "-langversion:7.2", "-warnaserror+", "-nologo", "-target:exe", f"-out:{exe}", *core, sample],
                   check=True, capture_output=True, text=True)
    return exe


async def send_frames(ws, frames, stop: asyncio.Event, sent: dict[int, float]) -> None:
    """20 Hz on an absolute schedule; each frame stamped with the middle of its capture."""
    loop = asyncio.get_running_loop()
    due = loop.time()
    i = 0
    while not stop.is_set():
        end = time.time()
        mid = end - HALF_FRAME
        await ws.send(encode_lidar_frame(mid, frames[i % len(frames)]))
        sent[i] = end
        i += 1
        due += 1.0 / RATE_HZ
        await asyncio.sleep(max(0.0, due - loop.time()))


async def reader(url: str, arrivals: list, ready: asyncio.Event, stop: asyncio.Event) -> None:
    async with connect(url, max_size=None) as ws:
        decode_message(await ws.recv())
        ready.set()

        async def close() -> None:
            await stop.wait()
            await ws.close()

        closer = asyncio.ensure_future(close())
        async for raw in ws:
            arrivals.append((time.time(), raw))
        await closer


def parse_harness(text: str) -> tuple[list[tuple], list[tuple]]:
    msgs, renders = [], []
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "M":
            msgs.append((float(parts[1]), int(parts[2]), float(parts[3]), int(parts[4])))
        elif parts and parts[0] == "R":
            renders.append((float(parts[1]), float(parts[2]), int(parts[3])))
    return msgs, renders


def pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"n": 0}
    return {"p50": float(np.median(a)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "n": int(a.size)}


async def run_case(srv: Server, ingest, people, exe: Path, case: str, seconds: float, warmup: float,
                   clients: int) -> dict:
    rate = 60 if case == "60hz" else None
    stamped_q = "&rate=60" if rate else "&rate=20"
    plain_q = "&rate=60" if rate else ""
    urls = [f"{srv.ws}/ws/pose/{SENSOR}?format=binary{stamped_q}"]  # the stamped Python client
    urls += [f"{srv.ws}/ws/pose/{SENSOR}?format=binary{plain_q}"] * (clients - 2)  # one more: Unity
    arrivals = [[] for _ in urls]
    stop_read, stop_send = asyncio.Event(), asyncio.Event()
    readies = [asyncio.Event() for _ in urls]
    readers = [asyncio.ensure_future(reader(u, a, r, stop_read)) for u, a, r in zip(urls, arrivals, readies,
                                                                                     strict=True)]
    await asyncio.gather(*(r.wait() for r in readies))
    sent: dict[int, float] = {}
    sender = asyncio.ensure_future(send_frames(ingest, people, stop_send, sent))
    await asyncio.sleep(warmup)
    mode = "display" if rate else "interpolated"
    unity_url = f"{srv.ws}/ws/pose/{SENSOR}?format=binary{plain_q}"
    proc = await asyncio.create_subprocess_exec("mono", str(exe), unity_url, str(seconds), mode, "0.1",
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    start = time.time() + 1.0  # the harness connects and syncs its clock first
    out, err = await proc.communicate()
    stop_send.set()
    await sender
    await asyncio.sleep(0.3)
    stop_read.set()
    await asyncio.gather(*readers)
    msgs, renders = parse_harness(out.decode())
    if not renders:
        raise RuntimeError(f"the Unity harness rendered nothing: {err.decode()[-2000:]}")

    # The server's times of each frame (by its seq), from the stamped Python client.
    frames: dict[int, dict] = {}
    for arrived, raw in arrivals[0]:
        m = decode_message(raw)
        f = frames.setdefault(m["source_seq"], {"t": m["source_timestamp"], "received": m["server_time"]["received"],
                                                "pose": m["server_time"]["pose"]})
        if "first" not in f or m["timestamp"] < f["first"]["timestamp"]:
            f["first"] = {"timestamp": m["timestamp"], "arrived": arrived}
    # the first arrival at every Python client of the first message made from each frame
    py_first: dict[int, list[float]] = {}
    for a in arrivals:
        seen: set[int] = set()
        for arrived, raw in a:
            m = decode_message(raw)
            k = m.get("source_seq", m["seq"])
            if k not in seen:
                seen.add(k)
                py_first.setdefault(k, []).append(arrived)
    # Unity: the first message made from each frame, and the render that reaches its timestamp
    u_first: dict[int, tuple[float, float]] = {}
    for wall, seq, ts, source_seq in msgs:
        k = source_seq if source_seq >= 0 else seq
        if k not in u_first or ts < u_first[k][1]:
            u_first.setdefault(k, (wall, ts))
    render_wall = np.array([r[0] for r in renders])
    render_t = np.array([r[1] for r in renders])
    parts: dict[str, list[float]] = {k: [] for k in ("to server", "pipeline", "to client (Python)",
                                                      "total (Python)", "to client (Unity)", "playout (Unity)",
                                                      "total (Unity)")}
    for k, f in frames.items():
        t_end = f["t"] + HALF_FRAME
        if t_end < start or "first" not in f:
            continue
        parts["to server"].append((f["received"] - t_end) * 1e3)
        parts["pipeline"].append((f["pose"] - f["received"]) * 1e3)
        for arrived in py_first.get(k, []):
            parts["to client (Python)"].append((arrived - f["pose"]) * 1e3)
            parts["total (Python)"].append((arrived - t_end) * 1e3)
        if k in u_first:
            got, ts = u_first[k]
            idx = np.flatnonzero((render_t >= ts - 1e-9) & (render_wall >= got))
            if idx.size:
                applied = render_wall[idx[0]]
                parts["to client (Unity)"].append((got - f["pose"]) * 1e3)
                parts["playout (Unity)"].append((applied - got) * 1e3)
                parts["total (Unity)"].append((applied - t_end) * 1e3)
    out_parts = {name: pct(v) for name, v in parts.items()}
    return {"case": case, "clients": clients, "seconds": seconds, "frames": len(frames),
            "unity_renders": len(renders), "integration_ms": HALF_FRAME * 1e3, "parts_ms": out_parts}


def table(results: list[dict]) -> str:
    lines = ["| part | " + " | ".join(f"{r['case']} p50 / p90 ms" for r in results) + " |",
             "|---|" + "---|" * len(results)]
    lines.append("| integration (excluded) | " + " | ".join(f"{r['integration_ms']:.1f}" for r in results) + " |")
    for name in results[0]["parts_ms"]:
        cells = []
        for r in results:
            p = r["parts_ms"][name]
            cells.append("–" if not p.get("n") else f"{p['p50']:.1f} / {p['p90']:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


async def amain(args) -> list[dict]:
    empty, people = sim_frames()
    with tempfile.TemporaryDirectory() as tmp:
        exe = build_harness(Path(tmp))
        srv = Server(args.checkpoint, tmp, args.port, Path(tmp) / "server.log")
        try:
            ingest = await connect(f"{srv.ws}/ws/lidar/{SENSOR}", max_size=None)
            await calibrate(srv, SENSOR, ingest, empty)
            results = []
            for case in args.cases:
                r = await run_case(srv, ingest, people, exe, case, args.seconds, args.warmup, args.clients)
                results.append(r)
                print(f"{case}: {json.dumps(r['parts_ms'])}", file=sys.stderr, flush=True)
            await ingest.close()
        finally:
            srv.stop()
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--clients", type=int, default=8, help="pose clients on the sensor, the Unity core included")
    ap.add_argument("--cases", nargs="*", default=["default", "60hz"], choices=["default", "60hz"])
    ap.add_argument("--port", type=int, default=18210)
    ap.add_argument("--checkpoint", help="the pose model (default: the shipped weights)")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    if args.clients < 2:
        ap.error("--clients must be at least 2 (the Unity core and the stamped Python client)")
    results = asyncio.run(amain(args))
    print(table(results))
    if args.out:
        Path(args.out).write_text(json.dumps({"results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
