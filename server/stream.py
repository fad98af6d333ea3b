"""``WS /ws/pose/{sensor}?format=json|binary``: the skeleton message, then one pose per frame.

Each client has its own bounded drop-oldest queue (``server.hub.AsyncQueueSubscriber``): a client
that reads slowly (or never) loses its oldest poses, counted in
``movin_client_frames_dropped_total``, and neither the pipeline nor the other clients wait for it;
one that does not read at all is closed (``server.limits.send_within`` and the WebSocket pings).
A pose is encoded once per format however many clients receive it (``EncodeCache``).

Frames without a pose (no person in view, sensor not calibrated) send nothing; ``seq`` gaps tell a
client how many frames it did not get.
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict
from typing import Any

from starlette.websockets import WebSocket, WebSocketDisconnect

from server.hub import AsyncQueueSubscriber, FrameResult
from server.limits import ClientStalled, close_stalled, send_within
from server.metrics import labels
from server.protocol import encode_binary, encode_json, pose_message

FORMATS = ("json", "binary")
CLOSE_UNSUPPORTED = 1003


def result_message(result: FrameResult) -> dict:
    pose = result.pose
    if pose is None:
        raise ValueError(f"result_message: frame {result.seq} of {result.sensor!r} has no pose")
    return pose_message(result.seq, result.timestamp, pose.wire_root, pose.rotations, pose.offsets,
                        pose.contacts, result.latency_ms)


def encode(message: dict, fmt: str) -> str | bytes:
    return encode_binary(message) if fmt == "binary" else encode_json(message)


class EncodeCache:
    """The encoded pose of the last few results, per format; used on the event loop thread only."""

    def __init__(self, size: int = 16) -> None:
        self._size = size
        self._items: OrderedDict[tuple[str, int, str], str | bytes] = OrderedDict()
        self._messages: OrderedDict[tuple[str, int], dict] = OrderedDict()

    def get(self, result: FrameResult, fmt: str) -> str | bytes:
        key = (result.sensor, result.seq, fmt)
        payload = self._items.get(key)
        if payload is None:
            mkey = (result.sensor, result.seq)
            message = self._messages.get(mkey)
            if message is None:
                message = self._messages[mkey] = result_message(result)
                while len(self._messages) > self._size:
                    self._messages.popitem(last=False)
            payload = self._items[key] = encode(message, fmt)
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return payload


async def run_pose_stream(websocket: WebSocket, server: Any, sensor: str, fmt: str) -> None:
    """Serve one accepted pose client until it disconnects."""
    loop = asyncio.get_running_loop()
    lab = labels(sensor=sensor)
    sent_lab = labels(sensor=sensor, stage="sent")  # ingest receipt to the pose handed to this socket
    sub = AsyncQueueSubscriber(loop, maxsize=server.settings.client_queue, accept=lambda r: r.pose is not None,
                               on_drop=lambda: server.metrics.inc("movin_client_frames_dropped_total", lab))
    await _send(websocket, encode(server.hub.skeleton_message(), fmt))
    handle = server.hub.subscribe(sensor, sub)
    server.client_opened(sensor, "pose")
    reader = asyncio.ensure_future(_drain_incoming(websocket, sub))
    try:
        while True:
            result = await sub.get()
            if result is None:  # the client went away (the reader closed the queue)
                break
            await send_within(websocket, server.encode_cache.get(result, fmt), server.settings.client_timeout_s)
            server.metrics.inc("movin_client_frames_sent_total", lab)
            server.metrics.observe("movin_stage_latency_seconds", sent_lab, time.perf_counter() - result.received)
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass  # the client went away mid-send
    except ClientStalled:  # the one slow-client rule of every stream (server.limits)
        await close_stalled(websocket, server.metrics, sensor, "pose")
    finally:
        sub.close()
        server.hub.unsubscribe(handle)
        reader.cancel()
        server.client_closed(sensor, "pose")


async def _send(websocket: WebSocket, payload: str | bytes) -> None:
    if isinstance(payload, bytes):
        await websocket.send_bytes(payload)
    else:
        await websocket.send_text(payload)


async def _drain_incoming(websocket: WebSocket, sub: AsyncQueueSubscriber) -> None:
    """Read (and ignore) what the client sends; when it goes away, close its queue."""
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        sub.close()
