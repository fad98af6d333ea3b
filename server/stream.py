"""``WS /ws/pose/{sensor}?format=json|binary[&rate=20|60]``: the skeleton message, then the poses.

Without ``rate`` a client gets one pose per processed frame, as every client always has. ``rate=60``
gives the display-rate stream (``server.display``: the poses upsampled to 60 Hz, flagged as
predicted); ``rate=20`` the sensor's own poses. Both are *stamped* (``formats.protocol``'s
``stamped_pose_message``: binary type 3, JSON with extra keys): the server's wall-clock times and
the frame each pose was made from.

A client may report when it applied a pose: a text message ``{"type": "applied", "seq": N,
"pose_to_apply_ms": X}`` (X from the message's ``server_time.pose`` to the moment it showed it,
same clock); the server keeps X in ``movin_stage_latency_seconds{stage="apply"}`` (docs/protocol.md,
Latency). Anything else a client sends is read and ignored.

Each client has its own bounded drop-oldest queue (``server.hub.AsyncQueueSubscriber``): a client
that reads slowly (or never) loses its oldest poses, counted in
``movin_client_frames_dropped_total``, and neither the pipeline nor the other clients wait for it;
one that does not read at all is closed (``server.limits.send_within`` and the WebSocket pings).
A pose is encoded once per format however many clients receive it (``EncodeCache``).

Frames without a pose (no person in view, sensor not calibrated) send nothing; ``seq`` gaps tell a
client how many frames it did not get.

``?v=2`` (``parse_version``) asks for version 2 of the stream: every person's poses, each pose
message with its ``person`` id and ``state``, and ``enter`` / ``leave`` events, the enter carrying
the person's bone offsets (``people_messages``). A client that does not ask gets version 1: the
first person's poses, byte for byte as before.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections import OrderedDict
from typing import Any

from starlette.websockets import WebSocket, WebSocketDisconnect

from formats.protocol import (
    PEOPLE_VERSION,
    POSE_VERSIONS,
    encode_binary,
    encode_json,
    encode_stamped_binary,
    event_message,
    person_pose_message,
    pose_message,
    stamped_pose_message,
)
from server.display import RATES, DisplayPose, wall_times
from server.hub import AsyncQueueSubscriber, FrameResult
from server.limits import ClientStalled, close_stalled, send_within
from server.metrics import labels

FORMATS = ("json", "binary")
CLOSE_UNSUPPORTED = 1003
MAX_REPORT_CHARS = 512  # a client's "applied" report; longer ones are ignored unparsed
MAX_APPLY_MS = 10_000.0


def parse_rate(value: str | None) -> int | None:
    """The ``rate`` query parameter: None (the plain stream) or one of ``RATES``."""
    if value is None:
        return None
    try:
        rate = int(value)
    except ValueError:
        rate = -1
    if rate not in RATES:
        raise ValueError(f"query parameter 'rate': {value[:20]!r} is not one of {list(RATES)}")
    return rate


def parse_version(value: str | None, rate: int | None) -> int:
    """The ``v`` query parameter: 1 (absent) or 2; version 2 has no ``rate`` streams yet."""
    if value is None:
        return 1
    if value not in {str(v) for v in POSE_VERSIONS}:
        raise ValueError(f"query parameter 'v': {value[:20]!r} is not one of {list(POSE_VERSIONS)}")
    version = int(value)
    if version == PEOPLE_VERSION and rate is not None:
        raise ValueError("query parameter 'v': version 2 has no 'rate' stream yet (leave out rate)")
    return version


def people_messages(result: FrameResult, known: set[int], rest_offsets: Any) -> list[dict]:
    """A frame's version-2 messages for one client: an ``enter`` for each person the client has not
    been told of (the frame's enter events, and everyone already in view when it connects), each
    person's pose (lowest id first), then the frame's ``leave`` events. ``known`` (the ids the
    client knows) is updated. ``rest_offsets`` stand in for a person who enters without a pose."""
    poses = {p.person: p for p in result.people if p.pose is not None}
    out: list[dict] = []
    entering = [pid for kind, pid in result.events if kind == "enter"]
    entering += [pid for pid in sorted(poses) if pid not in entering]
    for pid in entering:
        if pid in known:
            continue
        person = poses.get(pid)
        offsets = person.pose.offsets if person is not None else rest_offsets
        out.append(event_message("enter", result.seq, result.timestamp, pid, offsets))
        known.add(pid)
    for pid in sorted(poses):
        pose = poses[pid].pose
        base = pose_message(result.seq, result.timestamp, pose.wire_root, pose.rotations, pose.offsets,
                            pose.contacts, result.latency_ms)
        out.append(person_pose_message(base, pid, poses[pid].state))
    for kind, pid in result.events:
        if kind == "leave" and pid in known:
            out.append(event_message("leave", result.seq, result.timestamp, pid))
            known.discard(pid)
    return out


def result_message(result: FrameResult) -> dict:
    pose = result.pose
    if pose is None:
        raise ValueError(f"result_message: frame {result.seq} of {result.sensor!r} has no pose")
    return pose_message(result.seq, result.timestamp, pose.wire_root, pose.rotations, pose.offsets,
                        pose.contacts, result.latency_ms)


def stamped_message(item: FrameResult | DisplayPose, *, joints: bool = True) -> dict:
    """The stamped message of a 20 Hz result or a 60 Hz step (``?rate=`` streams); ``joints``
    (the world positions, for the viewer) only JSON carries, so binary messages skip them."""
    if isinstance(item, DisplayPose):
        step, src = item.step, item.source
        latency = {**src.latency_ms, "upsample": item.upsample_ms}
        base = pose_message(item.seq, step.time, step.pose.wire_root, step.pose.rotations, step.pose.offsets,
                            step.pose.contacts, latency)
        return stamped_pose_message(
            base, rate=item.rate_hz, predicted=step.predicted, corrected=step.corrected, source_seq=src.seq,
            source_timestamp=src.timestamp, horizon_ms=step.horizon_s * 1e3,
            server_time={"received": item.t_received, "pose": item.t_pose, "out": item.t_out},
            joints=step.pose.positions if joints else None)
    t_received, t_pose = wall_times(item)
    assert item.pose is not None
    return stamped_pose_message(
        result_message(item), rate=20, predicted=False, corrected=True, source_seq=item.seq,
        source_timestamp=item.timestamp, horizon_ms=0.0,
        server_time={"received": t_received, "pose": t_pose, "out": time.time()},
        joints=item.pose.positions if joints else None)


def stamped_binary(item: FrameResult | DisplayPose) -> bytes:
    """``encode_binary(stamped_message(item))``, straight from the arrays (``encode_stamped_binary``)."""
    if isinstance(item, DisplayPose):
        step, src = item.step, item.source
        p = step.pose
        return encode_stamped_binary(
            item.seq, step.time, p.wire_root, p.rotations, p.offsets, p.contacts,
            {**src.latency_ms, "upsample": item.upsample_ms}, rate=item.rate_hz, predicted=step.predicted,
            corrected=step.corrected, source_seq=src.seq, source_timestamp=src.timestamp,
            horizon_ms=step.horizon_s * 1e3,
            server_time={"received": item.t_received, "pose": item.t_pose, "out": item.t_out})
    assert item.pose is not None
    t_received, t_pose = wall_times(item)
    p = item.pose
    return encode_stamped_binary(
        item.seq, item.timestamp, p.wire_root, p.rotations, p.offsets, p.contacts, item.latency_ms, rate=20,
        predicted=False, corrected=True, source_seq=item.seq, source_timestamp=item.timestamp, horizon_ms=0.0,
        server_time={"received": t_received, "pose": t_pose, "out": time.time()})


def encode(message: dict, fmt: str) -> str | bytes:
    return encode_binary(message) if fmt == "binary" else encode_json(message)


class EncodeCache:
    """The encoded pose of the last few results, per format; used on the event loop thread only."""

    def __init__(self, size: int = 16) -> None:
        self._size = size
        self._items: OrderedDict[tuple[str, int, str, int | None], str | bytes] = OrderedDict()
        self._messages: OrderedDict[tuple[str, int, int | None, bool], dict] = OrderedDict()

    def get(self, result: FrameResult | DisplayPose, fmt: str, rate: int | None = None) -> str | bytes:
        key = (result.sensor, result.seq, fmt, rate)
        payload = self._items.get(key)
        if payload is None and rate is not None and fmt == "binary":
            payload = self._items[key] = stamped_binary(result)
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        if payload is None:
            with_joints = rate is not None and fmt == "json"
            mkey = (result.sensor, result.seq, rate, with_joints)
            message = self._messages.get(mkey)
            if message is None:
                message = self._messages[mkey] = result_message(result) if rate is None else \
                    stamped_message(result, joints=with_joints)  # type: ignore[arg-type]
                while len(self._messages) > self._size:
                    self._messages.popitem(last=False)
            payload = self._items[key] = encode(message, fmt)
            while len(self._items) > self._size:
                self._items.popitem(last=False)
        return payload


async def run_pose_stream(websocket: WebSocket, server: Any, sensor: str, fmt: str, rate: int | None = None,
                          version: int = 1) -> None:
    """Serve one accepted pose client until it disconnects (``rate``: None, 20 or 60, ``parse_rate``;
    ``version`` 1 or 2, ``parse_version``)."""
    if version == PEOPLE_VERSION:
        await _run_people_stream(websocket, server, sensor, fmt)
        return
    loop = asyncio.get_running_loop()
    lab = labels(sensor=sensor)
    # the 60 Hz stream queues a few more steps: the same seconds of slack as the 20 Hz one
    size = server.settings.client_queue * (3 if rate == 60 else 1)
    sub = AsyncQueueSubscriber(loop, maxsize=size, accept=lambda r: r.pose is not None,
                               on_drop=lambda: server.metrics.inc("movin_client_frames_dropped_total", lab))
    await _send(websocket, encode(_skeleton(server, rate), fmt))
    if rate == 60:
        subscribe, unsubscribe = (lambda q: server.display.subscribe(sensor, q)), server.display.unsubscribe
    else:
        subscribe, unsubscribe = (lambda q: server.hub.subscribe(sensor, q)), server.hub.unsubscribe
    await _serve(websocket, server, sensor, sub, subscribe, unsubscribe,
                 lambda result: (server.encode_cache.get(result, fmt, rate),))


async def _run_people_stream(websocket: WebSocket, server: Any, sensor: str, fmt: str) -> None:
    """Version 2: the skeleton (``"protocol": 2``), then each frame's ``people_messages``."""
    loop = asyncio.get_running_loop()
    lab = labels(sensor=sensor)
    sub = AsyncQueueSubscriber(loop, maxsize=server.settings.client_queue,
                               accept=lambda r: bool(r.people) or bool(r.events),
                               on_drop=lambda: server.metrics.inc("movin_client_frames_dropped_total", lab))
    skeleton = {**server.hub.skeleton_message(), "protocol": PEOPLE_VERSION}
    await _send(websocket, encode(skeleton, fmt))
    rest = skeleton["offsets"]
    known: set[int] = set()
    await _serve(websocket, server, sensor, sub, lambda q: server.hub.subscribe(sensor, q), server.hub.unsubscribe,
                 lambda result: [encode(m, fmt) for m in people_messages(result, known, rest)])


async def _serve(websocket: WebSocket, server: Any, sensor: str, sub: AsyncQueueSubscriber, subscribe, unsubscribe,
                 payloads) -> None:
    """Every pose stream's loop: ``subscribe(sub)`` to its source, send ``payloads(result)`` of each
    result within the client timeout (the one slow-client rule), count and time it, and let go of
    everything when the client leaves."""
    lab = labels(sensor=sensor)
    sent_lab = labels(sensor=sensor, stage="sent")  # ingest receipt to the pose handed to this socket
    handle = subscribe(sub)
    server.client_opened(sensor, "pose")
    reader = asyncio.ensure_future(_drain_incoming(websocket, sub, server, sensor))
    try:
        while True:
            result = await sub.get()
            if result is None:  # the client went away (the reader closed the queue)
                break
            for payload in payloads(result):
                await send_within(websocket, payload, server.settings.client_timeout_s)
            server.metrics.inc("movin_client_frames_sent_total", lab)
            received = result.source.received if isinstance(result, DisplayPose) else result.received
            server.metrics.observe("movin_stage_latency_seconds", sent_lab, time.perf_counter() - received)
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass  # the client went away mid-send
    except ClientStalled:  # the one slow-client rule of every stream (server.limits)
        await close_stalled(websocket, server.metrics, sensor, "pose")
    finally:
        sub.close()
        unsubscribe(handle)
        reader.cancel()
        server.client_closed(sensor, "pose")


async def _send(websocket: WebSocket, payload: str | bytes) -> None:
    if isinstance(payload, bytes):
        await websocket.send_bytes(payload)
    else:
        await websocket.send_text(payload)


def _skeleton(server: Any, rate: int | None) -> dict:
    message = server.hub.skeleton_message()
    return message if rate is None else {**message, "fps": rate}


def parse_report(text: str) -> float | None:
    """The pose-to-apply milliseconds of an ``applied`` report, or None for anything else."""
    if len(text) > MAX_REPORT_CHARS:
        return None
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return None
    if not isinstance(obj, dict) or obj.get("type") != "applied":
        return None
    ms = obj.get("pose_to_apply_ms")
    if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not math.isfinite(ms) or \
            not 0.0 <= ms <= MAX_APPLY_MS:
        return None
    return float(ms)


async def _drain_incoming(websocket: WebSocket, sub: AsyncQueueSubscriber, server: Any, sensor: str) -> None:
    """Read what the client sends (its ``applied`` reports count, the rest is ignored); when it
    goes away, close its queue."""
    apply_lab = labels(sensor=sensor, stage="apply")
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text:
                ms = parse_report(text)
                if ms is not None:
                    server.metrics.observe("movin_stage_latency_seconds", apply_lab, ms / 1e3)
    except (WebSocketDisconnect, RuntimeError):
        return
    finally:
        sub.close()
