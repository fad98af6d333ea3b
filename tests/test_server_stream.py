"""server.stream: a client that never reads loses poses (counted) without holding anyone up."""

from __future__ import annotations

import asyncio
import threading
from types import SimpleNamespace

import numpy as np
from server_doubles import FakeEstimator

from formats.protocol import decode_message, skeleton_message
from server.hub import FrameResult, Hub
from server.metrics import Metrics, labels
from server.stream import EncodeCache, run_pose_stream


class StuckWebSocket:
    """Accepts the skeleton message, then every send blocks (the client stopped reading)."""

    def __init__(self) -> None:
        self.sent: list = []
        self.unblock = asyncio.Event()
        self.gone = asyncio.Event()
        self.blocked = 0  # sends waiting for the client

    async def send_text(self, text: str) -> None:
        if self.sent:
            self.blocked += 1
            await self.unblock.wait()
        self.sent.append(text)

    async def send_bytes(self, data: bytes) -> None:
        await self.send_text(data)  # type: ignore[arg-type]

    async def receive(self) -> dict:
        await self.gone.wait()
        return {"type": "websocket.disconnect", "code": 1000}


def _result(seq: int, est: FakeEstimator) -> FrameResult:
    pose = est.step(np.ones((256, 3)), np.ones(256, bool))
    return FrameResult("x", seq, float(seq), np.zeros((0, 3), np.float32), None, None, pose,
                       {"total": 1.0}, "tracking")


def _server(client_queue: int = 2):
    hub = Hub()
    est = FakeEstimator()
    s = est.skeleton
    hub.set_skeleton_message(skeleton_message(s.names, s.parents, s.offsets, np.tile([0, 0, 0, 1.0], (22, 1))))
    opened: list = []
    return SimpleNamespace(
        hub=hub, metrics=Metrics(), encode_cache=EncodeCache(),
        settings=SimpleNamespace(client_queue=client_queue, client_timeout_s=20.0),
        client_opened=lambda sensor, kind: opened.append(1), client_closed=lambda sensor, kind: opened.pop(),
        opened=opened, est=est)


def test_a_stuck_client_drops_and_counts_while_the_publisher_never_waits():
    async def main():
        server = _server(client_queue=2)
        ws = StuckWebSocket()
        task = asyncio.ensure_future(run_pose_stream(ws, server, "x", "json"))
        while server.hub.subscribers("x") == 0:
            await asyncio.sleep(0.001)
        results = [_result(i, server.est) for i in range(20)]
        server.hub.publish(results[0])
        while ws.blocked == 0:  # pose 0 is stuck in send
            await asyncio.sleep(0.001)
        # The publisher (the pipeline thread) runs all 19 while the client is stuck: it never
        # waits for the client (were it to, it would still be blocked when this loop gives up).
        thread = threading.Thread(target=lambda: [server.hub.publish(r) for r in results[1:]])
        thread.start()
        for _ in range(2000):
            if not thread.is_alive():
                break
            await asyncio.sleep(0.005)
        published_while_stuck = not thread.is_alive() and ws.blocked == 1 and len(ws.sent) == 1
        dropped = server.metrics.counter("movin_client_frames_dropped_total", labels(sensor="x"))
        ws.unblock.set()  # the client reads again: it gets the newest poses
        while len(ws.sent) < 4:
            await asyncio.sleep(0.001)
        ws.gone.set()
        await asyncio.wait_for(task, 5)
        return ws, server, dropped, published_while_stuck

    ws, server, dropped, published_while_stuck = asyncio.run(main())
    assert published_while_stuck
    # one pose stuck in send, two queued: the other 17 dropped, counted (on the publishing thread)
    assert dropped == 17
    seqs = [decode_message(m)["seq"] for m in ws.sent[1:]]
    assert seqs == [0, 18, 19]
    assert decode_message(ws.sent[0])["type"] == "skeleton"
    assert server.hub.subscribers("x") == 0 and server.opened == []  # cleaned up on disconnect


def test_encode_cache_encodes_each_pose_once_per_format():
    est = FakeEstimator()
    cache = EncodeCache()
    r = _result(3, est)
    a, b = cache.get(r, "json"), cache.get(r, "json")
    assert a is b and isinstance(a, str)
    binary = cache.get(r, "binary")
    assert isinstance(binary, bytes) and decode_message(binary)["seq"] == 3
    assert decode_message(a)["root_position"] == decode_message(binary)["root_position"]
