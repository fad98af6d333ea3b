"""Tests of formats.protocol: ingest frames, stream messages, and the committed sample file.

The sample (``tests/fixtures/pose_sample.bin`` + ``pose_sample.json`` + ``skeleton_sample.json``) is
regenerated with ``python tests/test_protocol.py --write``; only do that for a deliberate protocol
change (bump ``PROTOCOL_VERSION``), since the C# client is tested against the same files.
"""

from __future__ import annotations

import json
import math
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formats.protocol import (  # noqa: E402
    DEFAULT_MAX_POINTS,
    LIDAR_HEADER,
    MESSAGE_HEADER,
    POSE_MAGIC,
    PROTOCOL_VERSION,
    ProtocolError,
    decode_binary,
    decode_binary_stream,
    decode_json,
    decode_lidar_frame,
    decode_lidar_json,
    decode_message,
    encode_binary,
    encode_json,
    encode_lidar_frame,
    f32_values,
    max_lidar_frame_bytes,
    pose_message,
    skeleton_message,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures"

# The Bandai Namco skeleton as its BVH files declare it (order, parents, rest offsets in cm).
SAMPLE_JOINTS = (
    "joint_Root", "Hips", "Spine", "Chest", "Neck", "Head",
    "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L",
    "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R",
    "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L",
    "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
)  # fmt: skip
SAMPLE_PARENTS = (-1, 0, 1, 2, 3, 4, 3, 6, 7, 8, 3, 10, 11, 12, 1, 14, 15, 16, 1, 18, 19, 20)
SAMPLE_OFFSETS_CM = (
    (0, 0, 0), (0, 93.9241, -3), (15.7357, 0, 0), (8.98455, -0.406207, 0), (16.3773, 0, 0),
    (6.45672, 0, 0), (12.9942, -0.242716, 4.98039), (5.34809, 0, 0), (24.3286, 1.87007e-05, 0),
    (22.2916, 0, 0), (12.9945, -0.242716, -4.98039), (-5.34813, 0, 0), (-24.3289, 0.000322201, 0),
    (-22.2915, -0.000108084, 0), (-2.19248, -6.46944, 0), (39.0811, 0, -1.23785e-05),
    (40.9854, 0, -1.26872e-05), (11.7543, 0, 0), (-2.19251, 6.46944, 0),
    (-39.0811, -0.00228153, -0.0401928), (-40.9854, 0, 0), (-11.7543, 0, 0),
)  # fmt: skip


def _sample_quat(j: int, k: int) -> list[float]:
    """A unit quaternion from small integers; only +, *, / and sqrt, so bit-exact on any machine."""
    q = [((j * 7 + k * 3) % 11) - 5, ((j * 5 + k * 2) % 9) - 4, ((j * 3 + k) % 7) - 3, 10 + (j + k) % 5]
    norm = math.sqrt(sum(v * v for v in q))
    return [v / norm for v in q]


def build_sample() -> list[dict]:
    """The sample stream: one skeleton message, then four pose messages with edge cases."""
    offsets = np.array(SAMPLE_OFFSETS_CM, dtype=np.float64) / 100.0  # (J, 3) metres
    n_joints = len(SAMPLE_JOINTS)
    skeleton = skeleton_message(
        SAMPLE_JOINTS, SAMPLE_PARENTS, offsets, [_sample_quat(j, 0) for j in range(n_joints)], fps=20
    )
    latencies = [
        {"ingest": 0.12, "segment": 1.5, "model": 4.75, "ik": 0.3, "total": 6.67},
        {},
        {"modèle": 3.25},
        {"total": 1e-3},
    ]
    roots = [[0.1, 0.95, 2.5], [0.125, 0.9375, 2.4], [-0.0, 1e-8, 12345.678], [-1.5, 0.0, -3.0]]
    contacts = [[1.0, 0.0], [0.25, 0.75], [0.0, 1.0], [0.5, 0.5]]
    poses = []
    for k in range(4):
        poses.append(
            pose_message(
                seq=k if k < 3 else 2**32 - 1,
                timestamp=1700000000.0 + 0.05 * (k + 1),
                root_position=roots[k],
                rotations=[_sample_quat(j, k + 1) for j in range(n_joints)],
                offsets=offsets * (1.0 + 0.01 * k),
                contacts=contacts[k],
                latency_ms=latencies[k],
            )
        )
    return [skeleton, *poses]


def write_sample() -> None:
    messages = build_sample()
    FIXTURES.mkdir(parents=True, exist_ok=True)
    (FIXTURES / "pose_sample.bin").write_bytes(b"".join(encode_binary(m) for m in messages))
    (FIXTURES / "pose_sample.json").write_text(json.dumps(messages, indent=1, ensure_ascii=False) + "\n")
    (FIXTURES / "skeleton_sample.json").write_text(encode_json(messages[0]) + "\n")


# ---------------------------------------------------------------------------------------------
# Ingest


def _raw_lidar(count: int, payload_floats: int, *, magic=b"MOVL", version=1, flags=0, t=1.0) -> bytes:
    header = LIDAR_HEADER.pack(magic, version, flags, t, count)
    return header + np.zeros(payload_floats, dtype="<f4").tobytes()


def test_lidar_binary_round_trip():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(300, 3)).astype(np.float32)
    data = encode_lidar_frame(1234.5, points)
    assert len(data) == 20 + 300 * 12
    assert data[:4] == b"MOVL" and struct.unpack_from("<HHdI", data, 4) == (1, 0, 1234.5, 300)
    frame = decode_lidar_frame(data)
    assert frame.timestamp == 1234.5
    assert frame.points.dtype == np.float32 and frame.points.shape == (300, 3)
    np.testing.assert_array_equal(frame.points, points)
    frame.points[0, 0] = 7.0  # the decoded array is the caller's to modify


def test_lidar_binary_empty_frame_and_memoryview():
    data = encode_lidar_frame(0.0, np.zeros((0, 3)))
    frame = decode_lidar_frame(memoryview(bytearray(data)))
    assert frame.points.shape == (0, 3)


def test_lidar_json_round_trip():
    frame = decode_lidar_json('{"timestamp": 2.5, "points": [[1, 2, 3], [0.5, -1.0, 4e-3]], "extra": 1}')
    assert frame.timestamp == 2.5
    np.testing.assert_array_equal(frame.points, np.array([[1, 2, 3], [0.5, -1.0, 4e-3]], np.float32))
    assert decode_lidar_json(b'{"timestamp": 0, "points": []}').points.shape == (0, 3)


@pytest.mark.parametrize(
    "data, message",
    [
        (b"GARBAGE!" * 4, r"bad magic b'GARB' \(expected b'MOVL'\)"),
        (b"MOVL\x01\x00", "truncated header: 6 bytes, a MOVL header needs 20"),
        (b"", "truncated header: 0 bytes"),
        (_raw_lidar(0, 0, version=2), "unsupported version 2"),
        (_raw_lidar(0, 0, flags=3), "nonzero flags 0x0003"),
        (_raw_lidar(10, 29), r"point count says 10 \(120 bytes\) but payload holds 116 bytes"),
        (_raw_lidar(1, 6), r"point count says 1 \(12 bytes\) but payload holds 24 bytes"),
        (_raw_lidar(DEFAULT_MAX_POINTS + 1, 0), f"too many points: {DEFAULT_MAX_POINTS + 1}"),
        (_raw_lidar(0, 0, t=float("nan")), "timestamp must be finite"),
    ],
)
def test_lidar_binary_errors(data, message):
    with pytest.raises(ProtocolError, match=message):
        decode_lidar_frame(data)


def test_lidar_binary_non_finite_names_the_point():
    points = np.zeros((6, 3), np.float32)
    points[4, 1] = np.inf
    points[5, 0] = np.nan
    with pytest.raises(ProtocolError, match=r"non-finite coordinates at point index 4: \[0.0, inf, 0.0\]"):
        decode_lidar_frame(encode_lidar_frame(0.0, points))


def test_lidar_max_points_and_size_bound():
    data = encode_lidar_frame(0.0, np.zeros((11, 3)))
    with pytest.raises(ProtocolError, match=r"too many points: 11 \(max 10\)"):
        decode_lidar_frame(data, max_points=10)
    assert len(data) == max_lidar_frame_bytes(11)
    with pytest.raises(ProtocolError, match="points must have shape"):
        encode_lidar_frame(0.0, np.zeros((4, 2)))


@pytest.mark.parametrize(
    "text, message",
    [
        ("{not json", "bad JSON: Expecting property name"),
        (b"\xff\xfe", "bad JSON"),
        ("[1, 2]", "JSON frame must be an object, got list"),
        ('{"points": []}', "missing key 'timestamp'"),
        ('{"timestamp": 1}', "missing key 'points'"),
        ('{"timestamp": "now", "points": []}', "timestamp must be a finite number, got 'now'"),
        ('{"timestamp": true, "points": []}', "timestamp must be a finite number, got True"),
        ('{"timestamp": NaN, "points": []}', "timestamp must be a finite number, got nan"),
        ('{"timestamp": 1, "points": {"x": 1}}', "points must be a list of \\[x, y, z\\], got dict"),
        (
            '{"timestamp": 1, "points": [[1, 2, 3], [1, 2]]}',
            r"points\[1\] must be \[x, y, z\] numbers, got \[1",
        ),
        ('{"timestamp": 1, "points": [[1, "a", 3]]}', r"points\[0\] must be \[x, y, z\] numbers"),
        ('{"timestamp": 1, "points": [3]}', r"points\[0\] must be \[x, y, z\] numbers, got 3"),
        (
            '{"timestamp": 1, "points": [[0, 0, 0], [1, Infinity, 0]]}',
            "non-finite coordinates at point index 1",
        ),
        ('{"timestamp": 1, "points": [[0, 0, 1e39]]}', "non-finite coordinates at point index 0"),
    ],
)
def test_lidar_json_errors(text, message):
    with pytest.raises(ProtocolError, match=message):
        decode_lidar_json(text)


def test_lidar_json_too_many_points():
    with pytest.raises(ProtocolError, match=r"too many points: 3 \(max 2\)"):
        decode_lidar_json('{"timestamp": 1, "points": [[0,0,0],[0,0,0],[0,0,0]]}', max_points=2)


def test_protocol_error_is_a_value_error():
    assert issubclass(ProtocolError, ValueError)


# ---------------------------------------------------------------------------------------------
# Stream messages


def test_canonical_floats_are_exact_float32():
    rng = np.random.default_rng(1)
    scales = 10.0 ** rng.integers(-40, 38, 2000)
    values = np.concatenate([rng.normal(size=2000) * scales, [0.1, 1 / 3, 1e-45]])
    f32 = values.astype(np.float32)
    f32 = f32[np.isfinite(f32)]
    canonical = f32_values(f32, f32.shape, "v")
    np.testing.assert_array_equal(np.array(canonical, dtype=np.float32), f32)
    # and the JSON text of each reads back as the same float32
    np.testing.assert_array_equal(np.array(json.loads(json.dumps(canonical)), dtype=np.float32), f32)
    assert f32_values([0.1], (1,), "v") == [0.1]


def test_skeleton_message_fields():
    messages = build_sample()
    skel = messages[0]
    assert skel["type"] == "skeleton" and skel["protocol"] == PROTOCOL_VERSION == 1
    assert skel["axes"] == {"up": "+y", "forward": "+z", "handedness": "right"}
    assert skel["quaternion_order"] == "xyzw" and skel["units"] == "m" and skel["fps"] == 20
    assert skel["joint_names"][0] == "joint_Root" and len(skel["joint_names"]) == 22
    assert skel["offsets"][1] == [0.0, 0.939241, -0.03]


def test_json_and_binary_round_trips():
    for message in build_sample():
        text = encode_json(message)
        assert decode_json(text) == message
        assert decode_message(text) == message
        data = encode_binary(message)
        assert decode_binary(data) == message
        assert decode_message(data) == message


def test_pose_binary_layout():
    pose = build_sample()[1]
    data = encode_binary(pose)
    magic, version, msg_type, flags, length = MESSAGE_HEADER.unpack_from(data)
    assert (magic, version, msg_type, flags) == (POSE_MAGIC, 1, 2, 0)
    n_latency_bytes = sum(1 + len(k.encode()) + 4 for k in pose["latency_ms"])
    assert length == len(data) - 12 == 16 + 4 * (3 + 7 * 22 + 2) + n_latency_bytes
    seq, t, n_joints, n_latency = struct.unpack_from("<IdHH", data, 12)
    assert (seq, t, n_joints, n_latency) == (0, pose["timestamp"], 22, 5)
    first_rotation = struct.unpack_from("<4f", data, 12 + 16 + 12)
    np.testing.assert_array_equal(np.float32(first_rotation), np.float32(pose["rotations"][0]))


def test_skeleton_binary_carries_json():
    skel = build_sample()[0]
    data = encode_binary(skel)
    assert MESSAGE_HEADER.unpack_from(data)[:4] == (POSE_MAGIC, 1, 1, 0)
    assert data[12:].decode("utf-8") == encode_json(skel)


def _pose_args(**overrides):
    args = dict(
        seq=1, timestamp=1.0, root_position=np.zeros(3), rotations=np.tile([0, 0, 0, 1.0], (22, 1)),
        offsets=np.zeros((22, 3)), contacts=np.zeros(2), latency_ms={"total": 1.0},
    )  # fmt: skip
    args.update(overrides)
    return args


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(seq=-1), "seq must be an integer"),
        (dict(seq=2**32), "seq must be an integer"),
        (dict(seq=1.5), "seq must be an integer"),
        (dict(timestamp=float("inf")), "timestamp must be a finite number"),
        (dict(rotations=np.zeros((22, 3))), r"rotations must have shape \(J, 4\)"),
        (dict(offsets=np.zeros((21, 3))), r"offsets must have shape \(22, 3\), got \(21, 3\)"),
        (dict(root_position=[0, np.nan, 0]), r"root_position has a non-finite value at index \[1\]"),
        (dict(contacts=[0.5]), r"contacts must have shape \(2,\)"),
        (dict(latency_ms={"": 1.0}), "latency stage names must be 1..255 UTF-8 bytes"),
        (dict(latency_ms={"x": float("nan")}), "latency_ms\\['x'\\] has a non-finite value"),
        (
            dict(rotations=np.tile([0, 0, 0, 1e39], (22, 1))),
            r"rotations has a non-finite value at index \[0, 3",
        ),
    ],
)
def test_pose_message_errors(overrides, message):
    with pytest.raises(ProtocolError, match=message):
        pose_message(**_pose_args(**overrides))


@pytest.mark.parametrize(
    "args, message",
    [
        ((["a", "b"], [-1], np.zeros((2, 3)), np.zeros((2, 4))), "1 parents for 2 joints"),
        ((["a", "a"], [-1, 0], np.zeros((2, 3)), np.zeros((2, 4))), "joint names are not unique"),
        ((["a", "b"], [0, 0], np.zeros((2, 3)), np.zeros((2, 4))), r"parents\[0\] must be -1"),
        ((["a", "b"], [-1, 1], np.zeros((2, 3)), np.zeros((2, 4))), r"parents\[1\] = 1"),
        ((["a", "b"], [-1, 0], np.zeros((2, 2)), np.zeros((2, 4))), r"offsets must have shape \(2, 3\)"),
        (([], [], np.zeros((0, 3)), np.zeros((0, 4))), "joint count 0"),
    ],
)
def test_skeleton_message_errors(args, message):
    with pytest.raises(ProtocolError, match=message):
        skeleton_message(*args)
    with pytest.raises(ProtocolError, match="fps must be a positive number"):
        skeleton_message(["a"], [-1], np.zeros((1, 3)), np.zeros((1, 4)), fps=0)


def _header(msg_type=2, length=0, version=1, flags=0, magic=POSE_MAGIC) -> bytes:
    return MESSAGE_HEADER.pack(magic, version, msg_type, flags, length)


def test_binary_decode_errors():
    good = encode_binary(build_sample()[1])
    cases = [
        (b"XXXXXXXXXXXXXXXX", r"bad magic b'XXXX' at byte 0"),
        (good[:7], "truncated header: 7 bytes, a MOVP header needs 12"),
        (_header(version=9), "unsupported version 9"),
        (_header(flags=1), "nonzero flags 0x01"),
        (_header(msg_type=7), "unknown message type 7"),
        (good[:-1], r"payload length says \d+ bytes but \d+ remain"),
        (good + b"\0", "1 trailing bytes after a pose message"),
        (_header(length=4) + b"\0" * 4, "shorter than its 16-byte header"),
        (_header(length=16) + struct.pack("<IdHH", 0, 0.0, 0, 0), "pose joint count 0"),
        (_header(length=20) + struct.pack("<IdHH", 0, 0.0, 1, 0) + b"\0" * 4, "pose with 1 joints needs 64"),
        (_header(length=64) + struct.pack("<IdHH", 0, 0.0, 1, 1) + b"\0" * 48, "ends before latency entry 0"),
        (_header(length=66) + struct.pack("<IdHH", 0, 0.0, 1, 1) + b"\0" * 48 + b"\x05a", "runs past"),
        (_header(length=65) + struct.pack("<IdHH", 0, 0.0, 1, 0) + b"\0" * 49, "1 unexpected bytes"),
        (_header(msg_type=1, length=3) + b"{x}", "skeleton payload is not UTF-8 JSON"),
    ]
    for data, message in cases:
        with pytest.raises(ProtocolError, match=message):
            decode_binary(data)
    with pytest.raises(ProtocolError, match="cannot encode message type 'hello'"):
        encode_binary({"type": "hello"})
    with pytest.raises(ProtocolError, match="must be an object with a 'type'"):
        decode_json("[1]")


# ---------------------------------------------------------------------------------------------
# The committed sample


def test_sample_bytes_match_the_encoder():
    """An encoder change that breaks compatibility with the committed sample fails here."""
    committed = json.loads((FIXTURES / "pose_sample.json").read_text())
    encoded = b"".join(encode_binary(m) for m in committed)
    assert (FIXTURES / "pose_sample.bin").read_bytes() == encoded


def test_sample_is_what_the_generator_builds():
    messages = build_sample()
    assert json.loads((FIXTURES / "pose_sample.json").read_text()) == messages
    assert (FIXTURES / "pose_sample.bin").read_bytes() == b"".join(encode_binary(m) for m in messages)
    assert (FIXTURES / "skeleton_sample.json").read_text() == encode_json(messages[0]) + "\n"


def test_sample_decodes_to_its_json():
    messages = decode_binary_stream((FIXTURES / "pose_sample.bin").read_bytes())
    assert [m["type"] for m in messages] == ["skeleton", "pose", "pose", "pose", "pose"]
    assert messages == json.loads((FIXTURES / "pose_sample.json").read_text())
    assert messages[4]["seq"] == 2**32 - 1 and messages[3]["latency_ms"] == {"modèle": 3.25}


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        write_sample()
        print(f"wrote the protocol sample to {FIXTURES}")
    else:
        print("usage: python tests/test_protocol.py --write   (regenerates tests/fixtures/pose_sample.*)")
