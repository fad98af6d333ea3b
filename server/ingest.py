"""``WS /ws/lidar/{sensor}``: one connection of a sensor driver, from socket to session queue.

Per message: rate limit (a token bucket per connection), decode (``formats.protocol``: binary
``MOVL`` or JSON text; large JSON frames are decoded on a worker thread so the event loop keeps
serving the other sensors), submit to the session. JSON costs some 40 ms of CPU per MB, most of it
holding the interpreter in one C call, which starves the other sessions' threads: a JSON frame over
``max_json_bytes`` is refused unparsed (binary ``MOVL`` is for big frames), and each connection may
have at most ``json_bytes_per_s`` of JSON parsed (a second token bucket, in characters). A
connection over its budget is not read until the budget has refilled: with at most a few messages
queued in the WebSocket layer, TCP then slows its sender down to the budget, so a flood costs the
server no more than the budget (dropping after the read would still pay for every read).

A malformed frame is answered on the same socket with ``{"type": "error", "message": ...}`` naming
what was wrong, counted, and the connection goes on. So is a timestamp outside
``[0, max_timestamp_s]`` (Unix time or a device clock: negative or 1e300 is neither). Frames that
are wrong but usable are repaired and counted (``movin_frames_repaired_total``), with at most one
``{"type": "warning", ...}`` every ``WARN_EVERY_S``: a timestamp not after the sensor's previous
one (a clock stepped back) is moved just after it, by the time that passed at the server, and the
sensor's later timestamps by the same step (``check_frame``); points with a coordinate beyond
``max_coordinate_m`` are dropped (no LiDAR sees that far: a float32 of 3e38 is a glitch, and it
would wreck the segmenter's grid). Messages larger than
``Settings.max_message_bytes`` never reach this code: the WebSocket layer refuses them unread and
closes with 1009 (message too big).

One driver feeds a sensor at a time: a new connection for the same sensor takes over (the old one
is closed with 4409), so a driver that reconnects after a network drop is not locked out by its own
half-dead socket. Sensors fed by an in-process source (``--source``, the demo) refuse drivers.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any

import numpy as np
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from formats.protocol import ProtocolError, decode_lidar_frame, decode_lidar_json
from server.metrics import labels

CLOSE_SUPERSEDED = 4409  # another connection took over this sensor
CLOSE_TRY_AGAIN = 1013
THREAD_DECODE_BYTES = 32 * 1024  # JSON frames above this are decoded off the event loop
MIN_STEP_S = 1e-3  # a repaired timestamp is at least this much after the previous one
WARN_EVERY_S = 5.0  # at most one repair warning per connection this often


def check_frame(timestamp: float, s_points: np.ndarray, *, previous: float | None, elapsed_s: float | None,
                offset: float, max_timestamp_s: float, max_coordinate_m: float,
                ) -> tuple[float, np.ndarray, float, list[str]]:
    """A decoded frame's timestamp and (N, 3) points, checked against the documented bounds.

    ``previous``: the session's last timestamp, ``elapsed_s`` the server's time since it came,
    ``offset`` what the sensor's clock is shifted by since it last stepped back (0.0 at first).
    Returns (timestamp, points, offset, repairs): ``repairs`` names what was changed ("timestamp",
    "points"). A clock that steps back is re-based once: this frame goes just after the previous
    one (by the time that passed at the server) and later frames keep their own spacing, shifted by
    the same step, so one step back is one repair, not one per frame. Raises ``ProtocolError`` for
    a timestamp outside [0, max_timestamp_s].
    """
    if not 0.0 <= timestamp <= max_timestamp_s:
        raise ProtocolError(f"timestamp {timestamp:g} s is outside 0..{max_timestamp_s:g} s (Unix time or a "
                            "device clock in seconds)")
    repairs = []
    shifted = timestamp + offset
    if previous is not None and shifted <= previous:
        offset = previous + max(MIN_STEP_S, elapsed_s or 0.0) - timestamp
        shifted = timestamp + offset
        repairs.append("timestamp")
    inside = (np.abs(s_points) <= max_coordinate_m).all(axis=1)  # (N,)
    if not inside.all():
        s_points = s_points[inside]
        repairs.append("points")
    return shifted, s_points, offset, repairs


class TokenBucket:
    """``rate`` tokens a second, at most ``burst`` saved; ``take()`` is False when empty."""

    def __init__(self, rate: float, burst: int, clock: Any = time.monotonic) -> None:
        self.rate, self.burst, self._clock = float(rate), float(burst), clock
        self._tokens = float(burst)
        self._last = clock()

    def take(self, cost: float = 1.0) -> bool:
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        self._last = now
        if self._tokens >= cost:
            self._tokens -= cost
            return True
        return False

    def delay(self, cost: float) -> float:
        """Seconds until ``take(cost)`` can succeed (0.0: now); ``cost`` at most ``burst``."""
        now = self._clock()
        tokens = min(self.burst, self._tokens + (now - self._last) * self.rate)
        return max(0.0, (cost - tokens) / self.rate)


def error_message(message: str, **extra: Any) -> str:
    return json.dumps({"type": "error", "message": message, **extra})


async def send_error(websocket: WebSocket, message: str, **extra: Any) -> None:
    if websocket.application_state == WebSocketState.CONNECTED:
        await websocket.send_text(error_message(message, **extra))


async def run_ingest(websocket: WebSocket, server: Any, sensor: str, *, profile: str | None = None) -> None:
    """Serve one accepted ingest connection until it closes. ``profile``: the ``formats.profiles`` name
    the driver said its sensor is (validated by the caller), or None; the session keeps it."""
    settings = server.settings
    try:
        session = await server.open_for_ingest(sensor)
    except Exception as e:  # noqa: BLE001 - reported to the driver, the server goes on
        await send_error(websocket, str(e))
        await websocket.close(code=CLOSE_TRY_AGAIN)
        return
    if session.source not in (None, "websocket"):
        await send_error(websocket, f"sensor {sensor!r} is fed by the server's source {session.source!r}; "
                                    "pick another sensor name")
        await websocket.close(code=CLOSE_SUPERSEDED)
        return
    owner = object()
    session.source, session.ingest_owner = "websocket", owner
    session.profile = profile
    server.client_opened(sensor, "ingest")
    bucket = TokenBucket(settings.max_ingest_hz, settings.ingest_burst)
    json_budget = TokenBucket(settings.json_bytes_per_s, max(settings.json_bytes_per_s, settings.max_json_bytes))
    rate_dropped, last_rate_error = 0, 0.0
    repaired, last_warning = 0, -WARN_EVERY_S
    index = -1  # messages on this connection, for error reports
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
            received = time.perf_counter()
            index += 1
            if session.ingest_owner is not owner:
                await send_error(websocket, f"another connection took over sensor {sensor!r}")
                await websocket.close(code=CLOSE_SUPERSEDED)
                break
            if not bucket.take():
                rate_dropped += 1
                session.frames_rejected += 1
                server.metrics.inc("movin_frames_dropped_total", labels(sensor=sensor, reason="rate"))
                if received - last_rate_error >= 1.0:  # one report a second, not one per frame
                    last_rate_error = received
                    await send_error(websocket, f"rate limit: more than {settings.max_ingest_hz:g} frames/s "
                                                f"(burst {settings.ingest_burst}); {rate_dropped} frames dropped "
                                                "on this connection", frame=index)
                continue
            if await _pay_json(message, json_budget, settings.max_json_bytes):
                received = time.perf_counter()  # it waited for the budget, not for the pipeline
            try:
                frame = await _decode(message, settings.max_points, settings.max_json_bytes)
                elapsed = None if session.last_received is None else received - session.last_received
                timestamp, s_points, session.clock_offset, repairs = check_frame(
                    frame.timestamp, frame.points, previous=session.last_timestamp, elapsed_s=elapsed,
                    offset=session.clock_offset, max_timestamp_s=settings.max_timestamp_s,
                    max_coordinate_m=settings.max_coordinate_m)
            except ProtocolError as e:
                session.frames_rejected += 1
                server.metrics.inc("movin_frames_dropped_total", labels(sensor=sensor, reason="invalid"))
                await send_error(websocket, str(e), frame=index)
                continue
            if repairs:
                repaired += 1
                session.frames_repaired += 1
                for reason in repairs:
                    server.metrics.inc("movin_frames_repaired_total", labels(sensor=sensor, reason=reason))
                if received - last_warning >= WARN_EVERY_S:
                    last_warning = received
                    await send_warning(websocket, _repair_message(repairs, frame, timestamp, settings, repaired),
                                       frame=index)
            session.submit(timestamp, s_points, received)
    except WebSocketDisconnect:
        pass
    finally:
        server.client_closed(sensor, "ingest")
        if session.ingest_owner is owner:
            session.ingest_owner = None
            session.source = None
            session.ingest_left_at = time.time()


def _repair_message(repairs: list[str], frame: Any, timestamp: float, settings: Any, total: int) -> str:
    parts = []
    if "timestamp" in repairs:
        parts.append(f"timestamp {frame.timestamp:.6f} s is not after the previous frame's: used {timestamp:.6f}")
    if "points" in repairs:
        parts.append(f"points beyond +-{settings.max_coordinate_m:g} m dropped")
    return "; ".join(parts) + f" ({total} frames repaired on this connection)"


async def send_warning(websocket: WebSocket, message: str, **extra: Any) -> None:
    if websocket.application_state == WebSocketState.CONNECTED:
        await websocket.send_text(json.dumps({"type": "warning", "message": message, **extra}))


async def _pay_json(message: Any, budget: TokenBucket, max_json_bytes: int) -> bool:
    """Charge a JSON frame (within ``max_json_bytes``; larger ones are refused by ``_decode``) to the
    connection's budget, waiting (not reading) until it can pay. True if it had to wait."""
    text = message.get("text")
    if text is None or len(text) > max_json_bytes:
        return False
    waited = False
    while not budget.take(len(text)):
        waited = True
        await asyncio.sleep(budget.delay(len(text)) + 1e-3)
    return waited


async def _decode(message: Any, max_points: int, max_json_bytes: int):
    data = message.get("bytes")
    if data is not None:
        return decode_lidar_frame(data, max_points=max_points)
    text = message.get("text")
    if text is None:
        raise ProtocolError("empty WebSocket message")
    if len(text) > max_json_bytes:
        raise ProtocolError(f"JSON frame of {len(text)} characters is over max_json_bytes ({max_json_bytes}): "
                            "send frames this big as binary MOVL")
    if len(text) > THREAD_DECODE_BYTES:
        return await run_in_threadpool(decode_lidar_json, text, max_points=max_points)
    return decode_lidar_json(text, max_points=max_points)

