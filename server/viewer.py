"""The browser viewer: the page at ``/`` and its point feed ``WS /ws/points/{sensor}``.

The page (``server/web/``) draws the raw points, the person, the skeleton (from the lean pose
stream ``/ws/pose/{sensor}``), the floor and the sensor's field of view with three.js, served from
``server/web/vendor/`` (copied from the pinned npm package by ``scripts/setup.sh``; nothing is
fetched from a CDN). See docs/viewer.md.

Point feed: one binary WebSocket message per processed frame, little-endian (``encode_points``):

| offset | size | type | field |
|---|---|---|---|
| 0 | 4 | bytes | magic ``MOVC`` |
| 4 | 2 | u16 | version, 1 |
| 6 | 2 | u16 | flags: bit 0 calibrated (the matrix is the sensor's pose), bit 1 mask, bit 2 pose, bit 3 joints |
| 8 | 4 | u32 | seq |
| 12 | 4 | u32 | N, points in this message |
| 16 | 8 | f64 | the ingest timestamp, seconds |
| 24 | 4 | f32 | ingest-to-pose latency, ms (NaN: unknown) |
| 28 | 4 | u32 | points the frame had before decimation |
| 32 | 64 | 16 x f32 | T_world_sensor, column-major (three.js ``Matrix4.fromArray``) |
| 96 | 12 N | N x 3 f32 | points, sensor frame (x forward, y left, z up), metres |
| 96 + 12 N | N | u8 | person mask, 1 = person (only with flag bit 1) |
| next 4-aligned | 4 + 12 J | u32 J, J x 3 f32 | the pose's world joint positions, the server's FK (flag bit 3) |

An uncalibrated sensor's matrix is ``calibration.store.default_transform()`` (level, at the origin),
so the raw cloud still shows upright. The joints are what the page draws the skeleton from (it
runs no kinematics of its own, docs/viewer.md). Query parameters: ``max_points`` (default 20000; beyond it
the background is thinned evenly, person points are always kept) and ``every`` (send every k-th
frame, default 1). Text messages on the same socket are JSON: ``{"type": "hello", ...}`` first,
``{"type": "error", "message": ...}`` on a bad request. A slow page drops frames (two queued at
most); the pipeline never waits for it, and a page that does not read is closed like every stream
client (``server.limits.send_within``).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocket, WebSocketDisconnect

from formats.protocol import SENSOR_NAME, valid_sensor_name
from server.hub import AsyncQueueSubscriber, FrameResult
from server.limits import ClientStalled, close_stalled, send_within
from server.settings import Settings

log = logging.getLogger(__name__)

WEB = Path(__file__).resolve().parent / "web"
VENDOR = WEB / "vendor" / "three"
VENDOR_FILES = ("three.module.js", "three.core.js", "addons/controls/OrbitControls.js")
POINTS_MAGIC = b"MOVC"
POINTS_VERSION = 1
POINTS_HEADER = struct.Struct("<4sHHIIdfI16f")  # 96 bytes
FLAG_CALIBRATED, FLAG_MASK, FLAG_POSE, FLAG_JOINTS = 1, 2, 4, 8
DEFAULT_MAX_POINTS = 20_000
CLOSE_BAD_REQUEST = 1008


def _default_transform() -> np.ndarray:
    from calibration.store import default_transform

    return default_transform()


def decimate(n: int, foreground: np.ndarray | None, max_points: int) -> np.ndarray | None:
    """Indices to keep of n points (None: all): every person point, the background thinned evenly."""
    if n <= max_points:
        return None
    if foreground is None:
        return np.linspace(0, n - 1, max_points).astype(np.int64)
    fg = np.flatnonzero(foreground)
    bg = np.flatnonzero(~foreground)
    room = max(0, max_points - len(fg))
    keep_bg = bg[np.linspace(0, len(bg) - 1, room).astype(np.int64)] if room and len(bg) else bg[:0]
    return np.sort(np.concatenate([fg[:max_points], keep_bg]))


def encode_points(result: FrameResult, T_world_sensor: np.ndarray | None, *,
                  max_points: int = DEFAULT_MAX_POINTS) -> bytes:
    """One ``MOVC`` message (see the module docstring)."""
    pts = np.asarray(result.s_points, dtype="<f4").reshape(-1, 3)
    fg = None if result.foreground is None else np.asarray(result.foreground, dtype=bool)
    total = len(pts)
    keep = decimate(total, fg, max_points)
    if keep is not None:
        pts = pts[keep]
        fg = None if fg is None else fg[keep]
    flags = 0
    if T_world_sensor is None:
        T = _default_transform()
    else:
        T = T_world_sensor
        flags |= FLAG_CALIBRATED
    if fg is not None:
        flags |= FLAG_MASK
    joints = None
    if result.pose is not None:
        flags |= FLAG_POSE
        positions = getattr(result.pose, "positions", None)
        if positions is not None:
            joints = np.ascontiguousarray(positions, dtype="<f4").reshape(-1, 3)
            flags |= FLAG_JOINTS
    latency = result.latency_ms.get("total", math.nan) if result.latency_ms else math.nan
    header = POINTS_HEADER.pack(POINTS_MAGIC, POINTS_VERSION, flags, result.seq & 0xFFFFFFFF, len(pts),
                                float(result.timestamp), float(latency), total,
                                *np.asarray(T, dtype=np.float64).T.reshape(16))
    parts = [header, np.ascontiguousarray(pts).tobytes()]
    if fg is not None:
        parts.append(fg.astype(np.uint8).tobytes())
    if joints is not None:
        parts.append(b"\0" * (-sum(map(len, parts)) % 4))
        parts.append(struct.pack("<I", len(joints)))
        parts.append(joints.tobytes())
    return b"".join(parts)


def decode_points(data: bytes) -> dict[str, Any]:
    """The inverse of ``encode_points`` (tests, tools)."""
    if len(data) < POINTS_HEADER.size:
        raise ValueError(f"points message of {len(data)} bytes is shorter than its {POINTS_HEADER.size}-byte header")
    magic, version, flags, seq, n, ts, latency, total, *m = POINTS_HEADER.unpack_from(data)
    if magic != POINTS_MAGIC or version != POINTS_VERSION:
        raise ValueError(f"not a MOVC v1 points message (magic {magic!r}, version {version})")
    off = POINTS_HEADER.size
    end = off + 12 * n + (n if flags & FLAG_MASK else 0)
    joints_at = None
    if flags & FLAG_JOINTS:
        joints_at = end + (-end % 4)
        if len(data) < joints_at + 4:
            raise ValueError(f"points message is {len(data)} bytes; {n} points and a joint count need {joints_at + 4}")
        (J,) = struct.unpack_from("<I", data, joints_at)
        end = joints_at + 4 + 12 * J
    if len(data) != end:
        raise ValueError(f"points message is {len(data)} bytes; its {n} points need {end}")
    joints = None if joints_at is None else np.frombuffer(data, "<f4", 3 * J, joints_at + 4).reshape(J, 3)
    pts = np.frombuffer(data, "<f4", 3 * n, off).reshape(n, 3)
    mask = np.frombuffer(data, np.uint8, n, off + 12 * n).astype(bool) if flags & FLAG_MASK else None
    return {"flags": flags, "seq": seq, "timestamp": ts, "latency_ms": latency, "total": total,
            "T_world_sensor": np.array(m, dtype=np.float64).reshape(4, 4).T, "points": pts, "mask": mask,
            "joints": joints}


def _int_param(websocket: WebSocket, name: str, default: int, lo: int, hi: int) -> int:
    raw = websocket.query_params.get(name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"{name} must be an integer, got {raw!r}") from None
    if not lo <= value <= hi:
        raise ValueError(f"{name} must be in {lo}..{hi}, got {value}")
    return value


class _SensorPose:
    """T_world_sensor of each frame: that of the calibration the frame was processed with
    (``FrameResult.calibration``, set by the tracker), converted once per calibration."""

    def __init__(self) -> None:
        self._calibration: Any = None
        self._T: np.ndarray | None = None

    def get(self, result: FrameResult) -> np.ndarray | None:
        calibration = result.calibration
        if result.w_points is None or calibration is None:
            return None
        if calibration is not self._calibration:
            self._calibration = calibration
            self._T = np.asarray(calibration.T_world_sensor, dtype=np.float64)
        return self._T


async def points_feed(websocket: WebSocket, hub: Any, server: Any, sensor: str) -> None:
    await websocket.accept()
    if not valid_sensor_name(sensor):
        await websocket.send_text(json.dumps({"type": "error",
                                              "message": f"sensor name {sensor!r} does not match {SENSOR_NAME}"}))
        await websocket.close(code=CLOSE_BAD_REQUEST)
        return
    try:
        max_points = _int_param(websocket, "max_points", DEFAULT_MAX_POINTS, 1, 1_000_000)
        every = _int_param(websocket, "every", 1, 1, 100)
    except ValueError as e:
        await websocket.send_text(json.dumps({"type": "error", "message": str(e)}))
        await websocket.close(code=CLOSE_BAD_REQUEST)
        return
    queue = AsyncQueueSubscriber(asyncio.get_running_loop(), maxsize=2,
                                 accept=lambda r: every == 1 or r.seq % every == 0)
    handle = hub.subscribe(sensor, queue)
    if server is not None:
        server.client_opened(sensor, "points")
    pose = _SensorPose()
    timeout = (server.settings if server is not None else Settings).client_timeout_s
    await websocket.send_text(json.dumps({"type": "hello", "sensor": sensor, "format": "MOVC", "version": 1,
                                          "max_points": max_points, "every": every}))
    closed = asyncio.Event()

    async def watch_close() -> None:  # a page that goes away is noticed even when no frame comes
        try:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    break
        except (WebSocketDisconnect, RuntimeError):
            pass
        closed.set()

    watcher = asyncio.create_task(watch_close())
    try:
        while not closed.is_set():
            getter = asyncio.ensure_future(queue.get())
            waiter = asyncio.ensure_future(closed.wait())
            done, _ = await asyncio.wait({getter, waiter}, return_when=asyncio.FIRST_COMPLETED)
            if getter not in done:
                getter.cancel()
                break
            waiter.cancel()
            result = getter.result()
            await send_within(websocket, encode_points(result, pose.get(result), max_points=max_points), timeout)
    except (WebSocketDisconnect, RuntimeError, ConnectionError):
        pass
    except ClientStalled:  # the one slow-client rule of every stream (server.limits)
        await close_stalled(websocket, None if server is None else server.metrics, sensor, "points")
    finally:
        queue.close()
        hub.unsubscribe(handle)
        watcher.cancel()
        if server is not None:
            server.client_closed(sensor, "points")
        if queue.dropped:
            log.debug("points feed %s: %d frames dropped for a slow page", sensor, queue.dropped)


_MISSING_VENDOR = """<!doctype html><meta charset="utf-8"><title>MOVIN viewer</title>
<body style="font: 16px system-ui; margin: 3em; color: #ddd; background: #15181d">
<h1>The viewer's three.js files are missing</h1>
<p>They are copied from the pinned npm package by <code>bash scripts/setup.sh</code>
(it runs <code>npm ci</code> and copies them into <code>server/web/vendor/</code>). Run it, then reload.</p>
<p>Missing: {missing}</p></body>"""


def vendor_missing() -> list[str]:
    return [f for f in VENDOR_FILES if not (VENDOR / f).is_file()]


def install(app: FastAPI, hub: Any, settings: Any) -> None:
    """App hook (server.app): ``/`` (the page), ``/web/...`` (its files), ``WS /ws/points/{sensor}``."""
    server = getattr(app.state, "movin", None)

    @app.get("/", include_in_schema=False)
    def index():
        missing = vendor_missing()
        if missing:
            return HTMLResponse(_MISSING_VENDOR.format(missing=", ".join(missing)), status_code=503)
        return FileResponse(WEB / "index.html", media_type="text/html; charset=utf-8",
                            headers={"Cache-Control": "no-cache"})

    @app.get("/index.html", include_in_schema=False)
    def index_html():
        return RedirectResponse("/")

    @app.websocket("/ws/points/{sensor}")
    async def points(websocket: WebSocket, sensor: str) -> None:
        await points_feed(websocket, hub, server, sensor)

    app.mount("/web", StaticFiles(directory=WEB, check_dir=True), name="web")
