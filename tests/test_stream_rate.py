"""The ?rate= pose streams: the stamped messages (binary type 3 and JSON), their committed sample,
the plain stream unchanged for old clients, clients' ``applied`` reports, and the 60 Hz stream's
step times through a dropped sensor frame (``server.display``).

Regenerate the stamped sample only for a deliberate protocol change:
``python tests/test_stream_rate.py --write``.
"""

from __future__ import annotations

import asyncio
import json
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from server_doubles import FakeEstimator, wait_until  # noqa: E402

from formats.protocol import (  # noqa: E402
    MSG_POSE,
    MSG_POSE_STAMPED,
    ProtocolError,
    decode_binary,
    decode_binary_stream,
    decode_json,
    encode_binary,
    encode_json,
    pose_message,
    skeleton_message,
    stamped_pose_message,
)
from server.display import DisplayStream, DisplayStreams  # noqa: E402
from server.hub import FrameResult, Hub  # noqa: E402
from server.metrics import Metrics  # noqa: E402
from server.stream import EncodeCache, parse_rate, parse_report, run_pose_stream  # noqa: E402
from tracker.upsample import make_upsampler  # noqa: E402

FIXTURES = ROOT / "tests" / "fixtures"
SAMPLE_BIN = FIXTURES / "pose_stamped_sample.bin"
SAMPLE_JSON = FIXTURES / "pose_stamped_sample.json"


def build_stamped_sample() -> list[dict]:
    """Two stamped poses from the committed plain sample's poses: a corrected 20 Hz one and a
    predicted 60 Hz one (exact binary fractions, so every machine builds the same bytes)."""
    poses = [m for m in json.loads((FIXTURES / "pose_sample.json").read_text()) if m["type"] == "pose"]
    a = stamped_pose_message(poses[0], rate=20, predicted=False, corrected=True, source_seq=0,
                             source_timestamp=poses[0]["timestamp"], horizon_ms=0.0,
                             server_time={"received": 1700000000.0625, "pose": 1700000000.0703125,
                                          "out": 1700000000.0712890625})
    b = stamped_pose_message(poses[1], rate=60, predicted=True, corrected=False, source_seq=4294967295,
                             source_timestamp=poses[1]["timestamp"] - 0.03125, horizon_ms=33.25,
                             server_time={"received": 1700000000.25, "pose": 1700000000.2578125,
                                          "out": 1700000000.28125})
    return [a, b]


def test_stamped_sample_is_committed_and_round_trips():
    messages = build_stamped_sample()
    assert json.loads(SAMPLE_JSON.read_text()) == messages
    data = b"".join(encode_binary(m) for m in messages)
    assert SAMPLE_BIN.read_bytes() == data
    assert decode_binary_stream(data) == messages
    for m in messages:
        assert decode_json(encode_json(m)) == m
        raw = encode_binary(m)
        assert raw[6] == MSG_POSE_STAMPED


def test_stamped_messages_name_what_is_wrong():
    pose = json.loads((FIXTURES / "pose_sample.json").read_text())[1]
    good = {"received": 1.0, "pose": 2.0, "out": 3.0}
    with pytest.raises(ProtocolError, match="rate must be"):
        stamped_pose_message(pose, rate=0, predicted=True, corrected=False, source_seq=0, source_timestamp=0.0,
                             horizon_ms=0.0, server_time=good)
    with pytest.raises(ProtocolError, match=r"server_time\['pose'\] must be a finite number, got nan"):
        stamped_pose_message(pose, rate=60, predicted=True, corrected=False, source_seq=0, source_timestamp=0.0,
                             horizon_ms=0.0, server_time={"received": 1.0, "pose": float("nan"), "out": 3.0})
    with pytest.raises(ProtocolError, match=r"server_time\['out'\] must be a finite number, got None"):
        stamped_pose_message(pose, rate=60, predicted=True, corrected=False, source_seq=0, source_timestamp=0.0,
                             horizon_ms=0.0, server_time={"received": 1.0, "pose": 2.0})
    raw = bytearray(encode_binary(build_stamped_sample()[1]))
    raw[12 + 4] = 0x80  # an unknown stamp flag
    with pytest.raises(ProtocolError, match="unknown stamp flags 0x80"):
        decode_binary(bytes(raw))


def test_rate_and_report_parsing():
    assert parse_rate(None) is None and parse_rate("60") == 60 and parse_rate("20") == 20
    for bad in ("30", "sixty", "-1", "60.5"):
        with pytest.raises(ValueError, match="query parameter 'rate'"):
            parse_rate(bad)
    assert parse_report('{"type":"applied","seq":3,"pose_to_apply_ms":12.5}') == 12.5
    for bad in ('{"type":"applied","pose_to_apply_ms":-1}', '{"type":"applied","pose_to_apply_ms":1e9}',
                '{"type":"applied","pose_to_apply_ms":true}', '{"type":"other","pose_to_apply_ms":1}',
                "[1]", "not json", '{"type":"applied","pose_to_apply_ms":NaN}', "x" * 600):
        assert parse_report(bad) is None


# ---------------------------------------------------------------------------------------------
# The streams


def _pose(est: FakeEstimator, x: float):
    return est.step(np.full((256, 3), x), np.ones(256, bool))


def _result(seq: int, t: float, est: FakeEstimator, x: float | None = None) -> FrameResult:
    pose = _pose(est, seq * 0.01 if x is None else x)
    return FrameResult("s", seq, t, np.zeros((0, 3), np.float32), None, None, pose,
                       {"segment": 1.0, "total": 2.0}, "tracking", received=time.perf_counter())


class Collect:
    def __init__(self) -> None:
        self.items: list = []
        self.cond = threading.Condition()

    def offer(self, item) -> None:
        with self.cond:
            self.items.append(item)
            self.cond.notify_all()


def _feed(stream: DisplayStream, results: list[FrameResult], sink: Collect, tail_steps: int) -> None:
    """Each frame once the thread took the one before (no frame replaced in the inbox)."""
    for r in results:
        stream.offer(r)
        wait_until(lambda: stream._inbox is None, step=0.001)
    deadline = time.monotonic() + 10
    with sink.cond:
        while len(sink.items) < tail_steps and time.monotonic() < deadline:
            sink.cond.wait(0.05)


def test_60hz_step_times_are_even_and_increasing_through_a_dropped_frame():
    est = FakeEstimator()
    up = make_upsampler("constant-velocity", est.skeleton.parents)
    stream = DisplayStream("s", up)
    sink = Collect()
    stream.add(1, sink)
    t0 = 1000.0
    results = [_result(k, t0 + k / 20.0, est) for k in range(12) if k != 6]  # frame 6 never came
    try:
        # 11 frames over 0.55 s: the grid steps up to frame 11's, then the forecast runs out
        _feed(stream, results, sink, tail_steps=34)
    finally:
        stream.close()
    times = np.array([i.step.time for i in sink.items])
    steps = np.array([i.seq for i in sink.items])
    assert len(times) >= 34
    assert np.all(np.diff(steps) == 1), steps
    np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-9)
    assert times[0] == t0
    assert stream.replaced == 0
    # across the dropped frame the forecast carried on from frame 5: six steps, then frame 7's
    from_5 = [i for i in sink.items if i.source.seq == 5]
    assert [round((i.step.time - t0) * 60) for i in from_5] == [15, 16, 17, 18, 19, 20]
    assert all(i.step.predicted for i in from_5[1:])
    first_7 = next(i for i in sink.items if i.source.seq == 7)
    assert first_7.step.corrected and round((first_7.step.time - t0) * 60) == 21


def test_display_streams_start_on_demand_and_stop_with_the_last_subscriber():
    hub = Hub()
    est = FakeEstimator()
    streams = DisplayStreams(hub, factory=lambda: make_upsampler("constant-velocity", est.skeleton.parents))
    sink = Collect()
    key = streams.subscribe("s", sink)
    assert streams.stream("s") is not None and hub.subscribers("s") == 1
    hub.publish(_result(0, 5.0, est))
    wait_until(lambda: sink.items, 5)
    assert sink.items and sink.items[0].step.time == 5.0 and sink.items[0].sensor == "s"
    streams.unsubscribe(key)
    assert streams.stream("s") is None and hub.subscribers() == 0
    streams.close()


class RecordingSocket:
    """Keeps what the server sends; ``receive`` gives the client's messages, then a disconnect."""

    def __init__(self, incoming: list[str] | None = None) -> None:
        self.sent: list = []
        self.incoming = list(incoming or [])
        self.gone = asyncio.Event()

    async def send_text(self, text: str) -> None:
        self.sent.append(text)

    async def send_bytes(self, data: bytes) -> None:
        self.sent.append(data)

    async def receive(self) -> dict:
        if self.incoming:
            return {"type": "websocket.receive", "text": self.incoming.pop(0)}
        await self.gone.wait()
        return {"type": "websocket.disconnect", "code": 1000}


def _server():
    hub = Hub()
    est = FakeEstimator()
    s = est.skeleton
    hub.set_skeleton_message(skeleton_message(s.names, s.parents, s.offsets, np.tile([0, 0, 0, 1.0], (22, 1))))
    return SimpleNamespace(
        hub=hub, metrics=Metrics(), encode_cache=EncodeCache(),
        settings=SimpleNamespace(client_queue=4, client_timeout_s=20.0),
        display=DisplayStreams(hub, factory=lambda: make_upsampler("constant-velocity", s.parents)),
        client_opened=lambda sensor, kind: None, client_closed=lambda sensor, kind: None, est=est)


async def _serve(srv, fmt: str, rate: int | None, results: list[FrameResult], incoming=None, wait_for: int = 0):
    ws = RecordingSocket(incoming)
    task = asyncio.ensure_future(run_pose_stream(ws, srv, "s", fmt, rate))
    for _ in range(200):
        if srv.hub.subscribers("s"):
            break
        await asyncio.sleep(0.005)
    for r in results:
        srv.hub.publish(r)
        await asyncio.sleep(0.01)
    for _ in range(400):
        if len(ws.sent) >= wait_for + 1:
            break
        await asyncio.sleep(0.005)
    ws.gone.set()
    await asyncio.wait_for(task, 5)
    return ws.sent


@pytest.mark.parametrize("fmt", ["binary", "json"])
def test_an_old_clients_stream_is_unchanged(fmt):
    """Without ``rate`` the skeleton and every pose are the bytes the plain encoder gives, one per
    frame: no stamp, no new key, no new message type."""
    srv = _server()
    results = [_result(k, 10.0 + k / 20, srv.est) for k in range(4)]
    sent = asyncio.run(_serve(srv, fmt, None, results, wait_for=4))
    assert sent[0] == (encode_binary if fmt == "binary" else encode_json)(srv.hub.skeleton_message())
    expected = []
    for r in results:
        p = r.pose
        m = pose_message(r.seq, r.timestamp, p.wire_root, p.rotations, p.offsets, p.contacts, r.latency_ms)
        expected.append(encode_binary(m) if fmt == "binary" else encode_json(m))
    assert sent[1:] == expected
    if fmt == "binary":
        assert all(raw[6] == MSG_POSE for raw in sent[1:])
    srv.display.close()


def test_rate_20_stamps_each_frame_and_reports_count():
    srv = _server()
    results = [_result(k, 10.0 + k / 20, srv.est) for k in range(3)]
    report = json.dumps({"type": "applied", "seq": 0, "pose_to_apply_ms": 7.5})
    sent = asyncio.run(_serve(srv, "json", 20, results, incoming=[report, "ignored"], wait_for=3))
    skeleton = json.loads(sent[0])
    assert skeleton["fps"] == 20
    msgs = [json.loads(t) for t in sent[1:]]
    assert [m["seq"] for m in msgs] == [0, 1, 2] and [m["source_seq"] for m in msgs] == [0, 1, 2]
    for m in msgs:
        assert m["rate"] == 20 and m["predicted"] is False and m["horizon_ms"] == 0.0
        t = m["server_time"]
        assert t["received"] <= t["pose"] <= t["out"]
        assert len(m["joints"]) == 22
    text = srv.metrics.render()
    assert 'movin_stage_latency_seconds_count{sensor="s",stage="apply"} 1' in text
    srv.display.close()


def test_rate_60_streams_the_grid_flagged_as_predicted():
    srv = _server()
    results = [_result(k, 10.0 + k / 20, srv.est) for k in range(4)]
    sent = asyncio.run(_serve(srv, "binary", 60, results, wait_for=10))
    assert decode_binary(sent[0])["fps"] == 60
    msgs = [decode_binary(raw) for raw in sent[1:]]
    assert all(raw[6] == MSG_POSE_STAMPED for raw in sent[1:])
    times = np.array([m["timestamp"] for m in msgs])
    np.testing.assert_allclose(np.diff(times), 1 / 60, atol=1e-9)
    assert msgs[0]["predicted"] is False and msgs[0]["corrected"] is True
    assert any(m["predicted"] for m in msgs)
    assert all(m["rate"] == 60 and "upsample" in m["latency_ms"] for m in msgs)
    srv.display.close()


if __name__ == "__main__":
    if "--write" in sys.argv:
        messages = build_stamped_sample()
        SAMPLE_JSON.write_text(json.dumps(messages, indent=1) + "\n")
        SAMPLE_BIN.write_bytes(b"".join(encode_binary(m) for m in messages))
        print(f"wrote {SAMPLE_JSON} and {SAMPLE_BIN}")


def test_vmc_at_60_follows_the_display_rate_stream():
    import socket

    from server.vmc import VmcSender

    hub = Hub()
    est = FakeEstimator()
    streams = DisplayStreams(hub, factory=lambda: make_upsampler("constant-velocity", est.skeleton.parents))
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5.0)
    sender = VmcSender("127.0.0.1", receiver.getsockname()[1])
    offered: list = []
    take = sender.offer
    sender.offer = lambda item: (offered.append(item), take(item))  # type: ignore[method-assign]
    sender.start(hub, streams)
    try:
        assert hub.subscribers() == 1  # the display streams, not the sender itself
        stream = None
        for k in range(3):
            hub.publish(_result(k, 20.0 + k / 20, est))
            stream = stream or streams.stream("s")
            wait_until(lambda s=stream: s is None or s._inbox is None, 5, step=0.001)
        data, _ = receiver.recvfrom(2048)
        assert data.startswith(b"#bundle")
        wait_until(lambda: len(offered) >= 9, 5)  # frames 0-2's steps and the forecast after
    finally:
        sender.close()
        streams.close()
        receiver.close()
    times = [i.step.time for i in offered]
    assert len(times) >= 9 and all(b > a for a, b in zip(times, times[1:]))
    assert hub.subscribers() == 0


def test_the_binary_fast_path_writes_the_message_dicts_bytes():
    """``encode_stamped_binary`` from the arrays == ``encode_binary`` of the message dict."""
    from formats.protocol import encode_stamped_binary
    from server.display import DisplayPose
    from server.stream import stamped_binary, stamped_message

    for m in build_stamped_sample():
        raw = encode_stamped_binary(
            m["seq"], m["timestamp"], np.array(m["root_position"]), np.array(m["rotations"]), np.array(m["offsets"]),
            np.array(m["contacts"]), m["latency_ms"], rate=m["rate"], predicted=m["predicted"],
            corrected=m["corrected"], source_seq=m["source_seq"], source_timestamp=m["source_timestamp"],
            horizon_ms=m["horizon_ms"], server_time=m["server_time"])
        assert raw == encode_binary(m)
    est = FakeEstimator()
    up = make_upsampler("constant-velocity", est.skeleton.parents)
    r0, r1 = _result(0, 1.0, est), _result(1, 1.05, est)
    up.push(r0.timestamp, r0.pose)
    up.next()
    up.next()
    up.next()
    up.push(r1.timestamp, r1.pose)
    item = DisplayPose("s", 3, up.next(), r1, 100.0, 100.01, 100.02, 0.25)
    assert stamped_binary(item) == encode_binary(stamped_message(item, joints=False))
    bad = DisplayPose("s", 3, item.step, r1, float("nan"), 1.0, 1.0, 0.1)
    with pytest.raises(ProtocolError, match=r"server_time\['received'\]"):
        stamped_binary(bad)
