"""Protocol version 2 on ``/ws/pose/{sensor}?v=2``: every person's poses, enter/leave events.

Two simulated people (the synthetic room of ``tests/test_people.py``, the real segmenter and
people rule, the fake estimator) go through a real server (``ServerThread``): their frames are
published on the server's hub, and version-1 and version-2 clients read the same frames.

``python tests/test_stream_people.py --write`` rewrites ``tests/fixtures/people_stream_v2.bin``
(the version-2 binary stream of a short two-person take, messages back to back) and
``people_stream_v2.json`` (its message dicts), which the C# client is tested against.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from server_doubles import FakeEstimator, wait_until  # noqa: E402
from test_people import SPEC, frames_of  # noqa: E402

from formats.protocol import (  # noqa: E402
    ProtocolError,
    decode_binary,
    decode_binary_stream,
    decode_message,
    encode_binary,
    encode_json,
    event_message,
    person_pose_message,
    pose_message,
)
from server.stream import people_messages, result_message  # noqa: E402
from tracker import LiveTracker  # noqa: E402

FIXTURES = Path(__file__).resolve().parent / "fixtures"
SAMPLE_BIN = FIXTURES / "people_stream_v2.bin"
SAMPLE_JSON = FIXTURES / "people_stream_v2.json"


def _calibration():
    from test_people import ROOM, T

    from calibration import synthetic as sy
    from calibration.background import BeamBackground
    from calibration.ground import estimate_ground
    from calibration.store import Calibration

    rng = np.random.default_rng(0)
    empty = [sy.render(SPEC, T, ROOM, rng=rng)[0] for _ in range(8)]
    return Calibration(sensor=SPEC).with_ground(estimate_ground(empty)).with_background(BeamBackground(SPEC).fit(empty))


def two_people_results(n_people_frames: int = 6, sensor: str = "x"):
    """A is in view from frame 0, B enters at frame 2; then the room is empty and both leave.
    The results are the tracker's, with fixed latencies (so their encoding is reproducible)."""
    n = n_people_frames
    frames = frames_of([lambda k: (-1.0 + 0.05 * k, 3.0) if k < n else None,
                        lambda k: (1.0, 3.5) if 2 <= k < n else None], n + 3)
    tracker = LiveTracker(FakeEstimator(), calibration=_calibration(), max_people=2, lost_after=2)
    out = []
    for k, (points, _) in enumerate(frames):
        r = tracker.step(points, 100.0 + k / 20)
        out.append(dataclasses.replace(r, sensor=sensor, seq=k, latency_ms={"total": 1.5},
                                       received=time.perf_counter()))
    return out


@pytest.fixture(scope="module")
def results():
    return two_people_results()


def test_people_messages_enter_pose_leave(results):
    known: set[int] = set()
    kinds = [[(m["type"], m["person"]) for m in people_messages(r, known, np.zeros((22, 3)))] for r in results]
    assert kinds[0] == [("enter", 1), ("pose", 1)]
    assert kinds[2] == [("enter", 2), ("pose", 1), ("pose", 2)]
    assert all(k == [("pose", 1), ("pose", 2)] for k in kinds[3:6])
    flat = [k for frame in kinds for k in frame]
    assert flat.count(("leave", 1)) == 1 and flat.count(("leave", 2)) == 1 and known == set()
    # a client that connects while both are in view is told of both first
    late: set[int] = set()
    assert [(m["type"], m["person"]) for m in people_messages(results[4], late, None)][:2] == [("enter", 1),
                                                                                               ("enter", 2)]


def test_version_2_messages_round_trip_in_both_encodings(results):
    person = results[3].people[1]
    p = person.pose
    msg = person_pose_message(pose_message(3, 1.5, p.wire_root, p.rotations, p.offsets, p.contacts,
                                           {"total": 1.5}), person.person, person.state)
    enter = event_message("enter", 3, 1.5, 2, p.offsets)
    leave = event_message("leave", 9, 2.0, 2)
    for m in (msg, enter, leave):
        data = encode_binary(m)
        assert data[4:6] == b"\x02\x00", "version-2 messages carry version 2"
        assert decode_binary(data) == m == decode_message(encode_json(m))
    # a version-1 pose is what it always was
    v1 = pose_message(3, 1.5, p.wire_root, p.rotations, p.offsets, p.contacts, {"total": 1.5})
    assert encode_binary(v1)[4:6] == b"\x01\x00" and len(encode_binary(msg)) == len(encode_binary(v1)) + 5


def test_version_2_bad_input_is_named():
    with pytest.raises(ProtocolError, match="person id"):
        event_message("leave", 0, 0.0, 0)
    with pytest.raises(ProtocolError, match="person state"):
        person_pose_message({"type": "pose"}, 1, "sleeping")
    leave = encode_binary(event_message("leave", 0, 0.0, 1))
    v1_leave = leave[:4] + b"\x01\x00" + leave[6:]
    with pytest.raises(ProtocolError, match="needs version 2"):
        decode_binary(v1_leave)
    with pytest.raises(ProtocolError, match="unexpected bytes"):
        decode_binary(leave[:8] + (len(leave) - 11).to_bytes(4, "little") + leave[12:] + b"\0")
    with pytest.raises(ProtocolError, match=r"unsupported version 3 \(this decoder speaks 1, 2\)"):
        decode_binary(leave[:4] + b"\x03\x00" + leave[6:])


def _connect(url):
    from websockets.sync.client import connect

    return connect(url, open_timeout=20, max_size=2**22)


def _read(ws, n):
    return [ws.recv(timeout=20) for _ in range(n)]


def test_two_people_through_a_real_server(tmp_path, results):
    from server.app import create_app
    from server.main import ServerThread
    from server.settings import Settings
    from tests.test_recorder import MovingEstimator

    settings = Settings(data_dir=tmp_path, port=0)
    app = create_app(settings, estimator_factory=lambda: (MovingEstimator(), None))
    srv = ServerThread(app, settings).start()
    try:
        stack = contextlib.ExitStack()
        base = f"{srv.ws_url}/ws/pose/x"
        clients = {name: stack.enter_context(_connect(base + q)) for name, q in [
            ("v1-json", ""), ("v1-binary", "?format=binary"),
            ("v2-json", "?v=2"), ("v2-binary", "?format=binary&v=2")]}
        skeletons = {name: decode_message(ws.recv(timeout=20)) for name, ws in clients.items()}
        hub = app.state.hub
        assert wait_until(lambda: hub.subscribers("x") >= 4, 20), "the four clients did not subscribe"
        for r in results:
            hub.publish(r)
        expected_v2 = []
        known: set[int] = set()
        for r in results:
            expected_v2 += people_messages(r, known, skeletons["v2-json"]["offsets"])
        with_pose = [r for r in results if r.pose is not None]
        got = {name: _read(ws, len(with_pose) if name.startswith("v1") else len(expected_v2))
               for name, ws in clients.items()}
        with _connect(base + "?v=3") as bad:
            error = json.loads(bad.recv(timeout=20))
        with _connect(base + "?v=2&rate=60") as bad:
            error_rate = json.loads(bad.recv(timeout=20))
        stack.close()
    finally:
        srv.stop()
    assert skeletons["v1-json"]["protocol"] == 1 and skeletons["v2-json"]["protocol"] == 2
    assert skeletons["v2-binary"] == skeletons["v2-json"]
    # version 1: the first person's poses, byte for byte the version-1 encoding, nothing new
    assert got["v1-json"] == [encode_json(result_message(r)) for r in with_pose]
    assert got["v1-binary"] == [encode_binary(result_message(r)) for r in with_pose]
    assert all("person" not in decode_message(m) for m in got["v1-binary"])
    # version 2: every person, and the events, in both encodings
    assert [decode_message(m) for m in got["v2-json"]] == expected_v2
    assert [decode_message(m) for m in got["v2-binary"]] == expected_v2
    poses = [m for m in expected_v2 if m["type"] == "pose"]
    assert {m["person"] for m in poses} == {1, 2} and sum(m["person"] == 2 for m in poses) >= 4
    assert [(m["type"], m["person"]) for m in expected_v2 if m["type"] != "pose"] == \
        [("enter", 1), ("enter", 2), ("leave", 1), ("leave", 2)]
    # each person's pose is theirs: the fake estimator's root follows their points
    first = next(m for m in poses if m["person"] == 1)
    second = next(m for m in poses if m["person"] == 2)
    assert first["root_position"][0] < -0.5 and second["root_position"][0] > 0.5
    assert error["type"] == "error" and "query parameter 'v'" in error["message"]
    assert error_rate["type"] == "error" and "rate" in error_rate["message"]


def sample_messages():
    """The committed two-person sample: skeleton (version 2), then the events and poses."""
    from server_doubles import FakeEstimator as Est

    s = Est().skeleton
    from formats.protocol import skeleton_message

    skeleton = {**skeleton_message(s.names, s.parents, s.offsets, np.tile([0, 0, 0, 1.0], (22, 1))), "protocol": 2}
    known: set[int] = set()
    out = [skeleton]
    for r in two_people_results(4):
        out += people_messages(r, known, skeleton["offsets"])
    return out


def test_the_committed_two_person_sample_decodes_to_its_json():
    messages = json.loads(SAMPLE_JSON.read_text())
    assert decode_binary_stream(SAMPLE_BIN.read_bytes()) == messages
    assert b"".join(encode_binary(m) for m in messages) == SAMPLE_BIN.read_bytes()
    people = {m["person"] for m in messages if m["type"] == "pose"}
    assert people == {1, 2}


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    msgs = sample_messages()
    SAMPLE_BIN.write_bytes(b"".join(encode_binary(m) for m in msgs))
    SAMPLE_JSON.write_text(json.dumps(msgs, separators=(",", ":"), ensure_ascii=False) + "\n")
    print(f"{SAMPLE_BIN}: {SAMPLE_BIN.stat().st_size} bytes, {len(msgs)} messages")
