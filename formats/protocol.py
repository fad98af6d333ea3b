"""The wire protocol: LiDAR ingest frames in, skeleton and pose messages out.

Writer and reader of every layout live side by side in this module; ``docs/protocol.md`` documents
every byte, and ``tests/fixtures/pose_sample.bin`` is the committed sample that this encoder and the
C# decoder in ``unity_client/`` are both tested against.

Conventions on the wire (the same as the kinematics core's):

- little-endian everywhere;
- world frame right-handed, +y up, metres; quaternions (x, y, z, w);
- every float of a skeleton or pose message is a float32. In the message dicts built here each
  float is held as the Python float of the *shortest decimal that reads back as that float32*, so
  the JSON text stays short (``0.1``, not ``0.10000000149011612``) and the JSON and binary
  encodings of one message decode to the same float32 values, in Python and in C#.

Ingest (sensor -> server), ``MOVL``: 20-byte header ``magic, u16 version, u16 flags, f64 timestamp,
u32 count`` then ``count x (x, y, z)`` float32 in the sensor frame. Stream (server -> client),
``MOVP``: 12-byte header ``magic, u16 version, u8 type, u8 flags, u32 payload length`` then the
payload (type 1: the skeleton message as UTF-8 JSON; type 2: a pose, packed).
"""

from __future__ import annotations

import json
import math
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

PROTOCOL_VERSION = 1

# Ingest: sensor -> server.
LIDAR_MAGIC = b"MOVL"
LIDAR_HEADER = struct.Struct("<4sHHdI")  # magic, version, flags, timestamp s, point count
DEFAULT_MAX_POINTS = 100_000  # Settings.max_points; the ML-X grid is 56 x 192 = 10 752

# Stream: server -> client.
POSE_MAGIC = b"MOVP"
MESSAGE_HEADER = struct.Struct("<4sHBBI")  # magic, version, message type, flags, payload bytes
POSE_FIXED = struct.Struct("<IdHH")  # seq, timestamp s, joint count J, latency entry count K
MSG_SKELETON = 1
MSG_POSE = 2
MSG_POSE_STAMPED = 3  # a pose with its rate, forecast flags and server times (``?rate=`` streams)
MSG_ENTER = 4  # version 2: a person entered (their id and bone offsets)
MSG_LEAVE = 5  # version 2: a person left
MESSAGE_TYPES = {MSG_SKELETON: "skeleton", MSG_POSE: "pose", MSG_POSE_STAMPED: "pose (stamped)",
                 MSG_ENTER: "enter", MSG_LEAVE: "leave"}
# Version 2 of the pose stream (``/ws/pose/{sensor}?v=2``): every person's poses. Ingest stays version 1.
PEOPLE_VERSION = 2
POSE_VERSIONS = (PROTOCOL_VERSION, PEOPLE_VERSION)
PERSON = struct.Struct("<IB")  # version 2 pose prefix: person id, state (PERSON_STATES index)
PERSON_STATES = ("tracking", "coasting")
EVENT = struct.Struct("<IdI")  # version 2 enter/leave: seq, timestamp s, person id
MAX_PERSON_ID = 2**32 - 1
# rate, flags (bit 0 predicted, bit 1 corrected), source seq, source timestamp, horizon ms, and the
# server's wall-clock seconds: source frame received, its pose ready, this message made
STAMP = struct.Struct("<fBIdfddd")
STAMP_PREDICTED, STAMP_CORRECTED = 1, 2
SERVER_TIMES = ("received", "pose", "out")
MAX_JOINTS = 1024  # a sanity bound for decoders; the Bandai skeleton has 22

AXES = {"up": "+y", "forward": "+z", "handedness": "right"}

# A sensor's name, as it stands in the ingest and stream paths (/ws/lidar/{sensor}) and in files.
SENSOR_NAME = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$"
_SENSOR_RE = re.compile(SENSOR_NAME)


def valid_sensor_name(name: str) -> bool:
    return isinstance(name, str) and bool(_SENSOR_RE.match(name))


class ProtocolError(ValueError):
    """A frame or message that does not follow the protocol; the message names what was wrong."""


# ---------------------------------------------------------------------------------------------
# Ingest frames


@dataclass(frozen=True)
class LidarFrame:
    """One decoded ingest frame: ``timestamp`` seconds, ``points`` (N, 3) float32 in the sensor frame."""

    timestamp: float
    points: np.ndarray  # (N, 3) float32


def max_lidar_frame_bytes(max_points: int = DEFAULT_MAX_POINTS) -> int:
    """The size of the largest valid binary ingest frame: servers may refuse bigger ones unread."""
    return LIDAR_HEADER.size + 12 * max_points


def encode_lidar_frame(timestamp: float, points: np.ndarray) -> bytes:
    """Encode ``points`` (N, 3) in the sensor frame, metres, as a binary ``MOVL`` ingest frame."""
    s_points = np.asarray(points, dtype="<f4")
    if s_points.ndim != 2 or s_points.shape[1] != 3:
        raise ProtocolError(f"points must have shape (N, 3), got {s_points.shape}")
    header = LIDAR_HEADER.pack(LIDAR_MAGIC, PROTOCOL_VERSION, 0, float(timestamp), len(s_points))
    return header + np.ascontiguousarray(s_points).tobytes()


def decode_lidar_frame(data: bytes | bytearray | memoryview, *, max_points: int = DEFAULT_MAX_POINTS) -> LidarFrame:
    """Decode a binary ``MOVL`` ingest frame; raise ``ProtocolError`` naming what was wrong."""
    data = memoryview(data).cast("B")
    n_bytes = len(data)
    if n_bytes >= 4 and bytes(data[:4]) != LIDAR_MAGIC:
        raise ProtocolError(f"bad magic {bytes(data[:4])!r} (expected {LIDAR_MAGIC!r})")
    if n_bytes < LIDAR_HEADER.size:
        raise ProtocolError(f"truncated header: {n_bytes} bytes, a MOVL header needs {LIDAR_HEADER.size}")
    _, version, flags, timestamp, count = LIDAR_HEADER.unpack_from(data)
    if version != PROTOCOL_VERSION:
        raise ProtocolError(f"unsupported version {version} (this decoder speaks {PROTOCOL_VERSION})")
    if flags != 0:
        raise ProtocolError(f"nonzero flags 0x{flags:04x} (version {PROTOCOL_VERSION} defines none)")
    if not math.isfinite(timestamp):
        raise ProtocolError(f"timestamp must be finite, got {timestamp}")
    if count > max_points:
        raise ProtocolError(f"too many points: {count} (max {max_points})")
    payload = n_bytes - LIDAR_HEADER.size
    if payload != 12 * count:
        raise ProtocolError(f"point count says {count} ({12 * count} bytes) but payload holds {payload} bytes")
    s_points = np.frombuffer(data, dtype="<f4", count=3 * count, offset=LIDAR_HEADER.size)
    s_points = s_points.reshape(count, 3).astype(np.float32)  # (N, 3), a writable copy
    _check_finite_points(s_points)
    return LidarFrame(timestamp=float(timestamp), points=s_points)


def decode_lidar_json(text: str | bytes, *, max_points: int = DEFAULT_MAX_POINTS) -> LidarFrame:
    """Decode a JSON ingest frame ``{"timestamp": s, "points": [[x, y, z], ...]}``.

    Whatever the text, the result is a frame or a ``ProtocolError``: an integer past Python's digit
    limit, nesting deeper than the parser's recursion limit, a number too large for a float.
    """
    try:
        return _decode_lidar_json(text, max_points)
    except RecursionError:
        raise ProtocolError("bad JSON: nested too deeply") from None


def _decode_lidar_json(text: str | bytes, max_points: int) -> LidarFrame:
    try:
        obj = json.loads(text)
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError, and the integer digit limit
        raise ProtocolError(f"bad JSON: {e}") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"JSON frame must be an object, got {type(obj).__name__}")
    for key in ("timestamp", "points"):
        if key not in obj:
            raise ProtocolError(f"missing key {key!r} (keys present: {sorted(obj)[:20]})")
    timestamp = obj["timestamp"]
    if not _is_number(timestamp) or not _finite(timestamp):
        raise ProtocolError(f"timestamp must be a finite number, got {_short(timestamp)}")
    points = obj["points"]
    if not isinstance(points, list):
        raise ProtocolError(f"points must be a list of [x, y, z], got {type(points).__name__}")
    if len(points) > max_points:
        raise ProtocolError(f"too many points: {len(points)} (max {max_points})")
    for i, p in enumerate(points):
        if not isinstance(p, list) or len(p) != 3 or not all(_is_number(v) for v in p):
            raise ProtocolError(f"points[{i}] must be [x, y, z] numbers, got {_short(p)}")
    try:
        with np.errstate(over="ignore"):  # beyond float32 range becomes inf, reported below
            s_points = np.array(points, dtype=np.float32).reshape(len(points), 3)  # (N, 3)
    except OverflowError:  # an integer too large for any float
        i = next(i for i, p in enumerate(points) if not all(_finite(v) for v in p))
        raise ProtocolError(f"points[{i}] has a number out of range: {_short(points[i])}") from None
    _check_finite_points(s_points)
    return LidarFrame(timestamp=float(timestamp), points=s_points)


def _finite(v: int | float) -> bool:
    try:
        return math.isfinite(v)
    except OverflowError:  # an int beyond float range
        return False


def _check_finite_points(points: np.ndarray) -> None:
    bad = ~np.isfinite(points).all(axis=1)  # (N,)
    if bad.any():
        i = int(np.argmax(bad))
        raise ProtocolError(f"non-finite coordinates at point index {i}: {points[i].tolist()}")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _short(v: Any, limit: int = 60) -> str:
    if isinstance(v, int) and v.bit_length() > 200:  # a repr of thousands of digits is no help
        return f"an integer of about {int(v.bit_length() * 0.30103) + 1} digits"
    text = repr(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
# Stream messages


def f32_values(values: Any, shape: tuple[int, ...], name: str) -> list:
    """``values`` as nested lists of canonical float32 Python floats; checks shape and finiteness.

    A canonical float is the shortest decimal that reads back as the float32, held as a Python
    float: JSON writes it short, and binary float32 encodes it exactly.
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != shape:
        raise ProtocolError(f"{name} must have shape {shape}, got {arr.shape}")
    with np.errstate(over="ignore"):  # beyond float32 range becomes inf, reported below
        f32 = arr.astype(np.float32)
    if not np.isfinite(f32).all():
        bad = np.argwhere(~np.isfinite(f32))[0].tolist()
        raise ProtocolError(f"{name} has a non-finite value at index {bad}: {float(f32[tuple(bad)])}")
    return _canonical(f32)


def _canonical(f32: np.ndarray) -> list:
    if f32.ndim == 1:
        return [float(str(v)) for v in f32]
    return [_canonical(row) for row in f32]


def skeleton_message(
    joint_names: Sequence[str],
    parents: Sequence[int] | np.ndarray,
    offsets: np.ndarray,
    tpose_rotations: np.ndarray,
    fps: float = 20,
) -> dict:
    """The stream's first message: the skeleton and its T-pose reference.

    ``offsets`` (J, 3) rest bone offsets in metres (joint 0's is its rest position),
    ``tpose_rotations`` (J, 4) xyzw local rotations that put the rest skeleton in a T-pose (arms
    along +-x, legs down -y, facing +z). ``parents[0]`` is -1 and ``parents[j] < j``.
    """
    names = [str(n) for n in joint_names]
    n_joints = len(names)
    if not 1 <= n_joints <= MAX_JOINTS:
        raise ProtocolError(f"joint count {n_joints} outside 1..{MAX_JOINTS}")
    if len(set(names)) != n_joints:
        raise ProtocolError(f"joint names are not unique: {names}")
    parent_list = [int(p) for p in parents]
    if len(parent_list) != n_joints:
        raise ProtocolError(f"{len(parent_list)} parents for {n_joints} joints")
    if parent_list[0] != -1:
        raise ProtocolError(f"parents[0] must be -1 (the root), got {parent_list[0]}")
    for j, p in enumerate(parent_list[1:], start=1):
        if not 0 <= p < j:
            raise ProtocolError(f"parents[{j}] = {p}: a parent must come before its child")
    if not (_is_number(fps) and math.isfinite(fps) and fps > 0):
        raise ProtocolError(f"fps must be a positive number, got {fps!r}")
    return {
        "type": "skeleton",
        "protocol": PROTOCOL_VERSION,
        "joint_names": names,
        "parents": parent_list,
        "offsets": f32_values(offsets, (n_joints, 3), "offsets"),
        "tpose_rotations": f32_values(tpose_rotations, (n_joints, 4), "tpose_rotations"),
        "axes": dict(AXES),
        "quaternion_order": "xyzw",
        "units": "m",
        "fps": int(fps) if float(fps).is_integer() else float(fps),
    }


def pose_message(
    seq: int,
    timestamp: float,
    root_position: np.ndarray,
    rotations: np.ndarray,
    offsets: np.ndarray,
    contacts: np.ndarray,
    latency_ms: Mapping[str, float],
) -> dict:
    """One pose frame: ``root_position`` (3,) world, ``rotations`` (J, 4) local xyzw, ``offsets``
    (J, 3) the predicted bone offsets in metres, ``contacts`` (2,) (left, right) probabilities,
    ``latency_ms`` per pipeline stage. ``timestamp`` echoes the ingest frame's, seconds."""
    if not (isinstance(seq, (int, np.integer)) and 0 <= int(seq) < 2**32):
        raise ProtocolError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    if not (_is_number(timestamp) or isinstance(timestamp, np.floating)) or not math.isfinite(timestamp):
        raise ProtocolError(f"timestamp must be a finite number, got {timestamp!r}")
    rot = np.asarray(rotations)
    if rot.ndim != 2 or rot.shape[1] != 4 or not 1 <= rot.shape[0] <= MAX_JOINTS:
        raise ProtocolError(f"rotations must have shape (J, 4) with 1 <= J <= {MAX_JOINTS}, got {rot.shape}")
    n_joints = rot.shape[0]
    latency: dict[str, float] = {}
    for stage, ms in latency_ms.items():
        if not isinstance(stage, str) or not 1 <= len(stage.encode("utf-8")) <= 255:
            raise ProtocolError(f"latency stage names must be 1..255 UTF-8 bytes, got {stage!r}")
        latency[stage] = f32_values([ms], (1,), f"latency_ms[{stage!r}]")[0]
    if len(latency) > 65535:
        raise ProtocolError(f"too many latency stages: {len(latency)}")
    return {
        "type": "pose",
        "seq": int(seq),
        "timestamp": float(timestamp),
        "root_position": f32_values(root_position, (3,), "root_position"),
        "rotations": f32_values(rot, (n_joints, 4), "rotations"),
        "offsets": f32_values(offsets, (n_joints, 3), "offsets"),
        "contacts": f32_values(contacts, (2,), "contacts"),
        "latency_ms": latency,
    }


def stamped_pose_message(pose: Mapping[str, Any], *, rate: float, predicted: bool, corrected: bool,
                         source_seq: int, source_timestamp: float, horizon_ms: float,
                         server_time: Mapping[str, float], joints: np.ndarray | None = None) -> dict:
    """A ``pose_message`` with what a ``?rate=`` stream adds: its ``rate`` (Hz), whether the pose
    is ``predicted`` (a forecast or a blend, not a frame's own pose) and the first made from a new
    frame (``corrected``), the frame it was made from (``source_seq``, ``source_timestamp``, s),
    how far past that frame it reaches (``horizon_ms``) and the server's wall-clock times (s) of
    ``SERVER_TIMES``. ``joints`` (J, 3) world positions go to JSON only (the viewer draws them)."""
    if not (_is_number(rate) and math.isfinite(rate) and 0 < rate <= 1000):
        raise ProtocolError(f"rate must be a number in (0, 1000], got {rate!r}")
    if not (isinstance(source_seq, (int, np.integer)) and 0 <= int(source_seq) < 2**32):
        raise ProtocolError(f"source_seq must be an integer in 0..2**32-1, got {source_seq!r}")
    if not math.isfinite(float(source_timestamp)):
        raise ProtocolError(f"source_timestamp must be finite, got {source_timestamp!r}")
    times = {}
    for key in SERVER_TIMES:
        value = server_time.get(key)
        if value is None or not math.isfinite(float(value)):
            raise ProtocolError(f"server_time[{key!r}] must be a finite number, got {value!r}")
        times[key] = float(value)
    out = dict(pose)
    out.update({
        "rate": int(rate) if float(rate).is_integer() else float(str(np.float32(rate))),
        "predicted": bool(predicted), "corrected": bool(corrected), "source_seq": int(source_seq),
        "source_timestamp": float(source_timestamp),
        "horizon_ms": f32_values([horizon_ms], (1,), "horizon_ms")[0], "server_time": times,
    })
    if joints is not None:
        out["joints"] = f32_values(joints, (len(out["rotations"]), 3), "joints")
    return out


def encode_stamped_binary(seq: int, timestamp: float, root_position: np.ndarray, rotations: np.ndarray,
                          offsets: np.ndarray, contacts: np.ndarray, latency_ms: Mapping[str, float], *,
                          rate: float, predicted: bool, corrected: bool, source_seq: int, source_timestamp: float,
                          horizon_ms: float, server_time: Mapping[str, float]) -> bytes:
    """The binary ``MOVP`` type 3 message straight from the arrays: the same bytes as
    ``encode_binary(stamped_pose_message(pose_message(...), ...))`` without building the message
    dict's canonical floats (the 60 Hz stream makes one a step). Checks what they check."""
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.ndim != 2 or rot.shape[1] != 4 or not 1 <= rot.shape[0] <= MAX_JOINTS:
        raise ProtocolError(f"rotations must have shape (J, 4) with 1 <= J <= {MAX_JOINTS}, got {rot.shape}")
    n_joints = rot.shape[0]
    parts = []
    for values, shape, name in ((root_position, (3,), "root_position"), (rot, (n_joints, 4), "rotations"),
                                (offsets, (n_joints, 3), "offsets"), (contacts, (2,), "contacts")):
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape != shape:
            raise ProtocolError(f"{name} must have shape {shape}, got {arr.shape}")
        with np.errstate(over="ignore"):
            f32 = arr.astype("<f4")
        if not np.isfinite(f32).all():
            bad = np.argwhere(~np.isfinite(f32))[0].tolist()
            raise ProtocolError(f"{name} has a non-finite value at index {bad}: {float(f32[tuple(bad)])}")
        parts.append(f32.reshape(-1))
    if not (isinstance(seq, (int, np.integer)) and 0 <= int(seq) < 2**32):
        raise ProtocolError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    if not math.isfinite(timestamp):
        raise ProtocolError(f"timestamp must be a finite number, got {timestamp!r}")
    if not (isinstance(source_seq, (int, np.integer)) and 0 <= int(source_seq) < 2**32):
        raise ProtocolError(f"source_seq must be an integer in 0..2**32-1, got {source_seq!r}")
    if not (_is_number(rate) and math.isfinite(rate) and 0 < rate <= 1000):
        raise ProtocolError(f"rate must be a number in (0, 1000], got {rate!r}")
    times = []
    for key in SERVER_TIMES:
        value = server_time.get(key)
        if value is None or not math.isfinite(float(value)):
            raise ProtocolError(f"server_time[{key!r}] must be a finite number, got {value!r}")
        times.append(float(value))
    entries = []
    for stage, ms in latency_ms.items():
        name = stage.encode("utf-8")
        if not 1 <= len(name) <= 255 or not math.isfinite(ms):
            raise ProtocolError(f"latency stage {stage!r}: 1..255 UTF-8 bytes and a finite value, got {ms!r}")
        entries.append(struct.pack("<B", len(name)) + name + struct.pack("<f", ms))
    flags = (STAMP_PREDICTED if predicted else 0) | (STAMP_CORRECTED if corrected else 0)
    payload = b"".join([
        STAMP.pack(float(rate), flags, int(source_seq), float(source_timestamp), float(horizon_ms), *times),
        POSE_FIXED.pack(int(seq), float(timestamp), n_joints, len(entries)), np.concatenate(parts).tobytes(), *entries])
    return MESSAGE_HEADER.pack(POSE_MAGIC, PROTOCOL_VERSION, MSG_POSE_STAMPED, 0, len(payload)) + payload


def encode_json(message: Mapping[str, Any]) -> str:
    """A skeleton or pose message as compact JSON text (what ``?format=json`` clients receive)."""
    return json.dumps(message, separators=(",", ":"), allow_nan=False, ensure_ascii=False)


def decode_json(text: str | bytes) -> dict:
    """Parse one JSON stream message; checks only that it is an object with a known ``type``."""
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ProtocolError(f"bad JSON: {e}") from None
    if not isinstance(obj, dict) or "type" not in obj:
        raise ProtocolError(f"a stream message must be an object with a 'type', got {_short(obj)}")
    return obj


def encode_binary(message: Mapping[str, Any]) -> bytes:
    """A skeleton or pose message in the binary ``MOVP`` layout (what ``?format=binary`` clients get)."""
    kind = message.get("type")
    if kind == "skeleton":
        payload = encode_json(message).encode("utf-8")
        msg_type = MSG_SKELETON
    elif kind == "pose" and "rate" in message:
        flags = (STAMP_PREDICTED if message["predicted"] else 0) | (STAMP_CORRECTED if message["corrected"] else 0)
        times = message["server_time"]
        payload = STAMP.pack(float(message["rate"]), flags, int(message["source_seq"]),
                             float(message["source_timestamp"]), float(message["horizon_ms"]),
                             *(float(times[k]) for k in SERVER_TIMES)) + _encode_pose_payload(message)
        msg_type = MSG_POSE_STAMPED
    elif kind == "pose" and "person" in message:
        payload = PERSON.pack(int(message["person"]), PERSON_STATES.index(message["state"])) + \
            _encode_pose_payload(message)
        msg_type = MSG_POSE
    elif kind == "pose":
        payload = _encode_pose_payload(message)
        msg_type = MSG_POSE
    elif kind == "enter":
        offsets = np.asarray(message["offsets"], dtype="<f4")
        payload = EVENT.pack(int(message["seq"]), float(message["timestamp"]), int(message["person"])) + \
            struct.pack("<H", offsets.shape[0]) + offsets.reshape(-1).tobytes()
        msg_type = MSG_ENTER
    elif kind == "leave":
        payload = EVENT.pack(int(message["seq"]), float(message["timestamp"]), int(message["person"]))
        msg_type = MSG_LEAVE
    else:
        raise ProtocolError(f"cannot encode message type {kind!r} (expected 'skeleton', 'pose', 'enter' or 'leave')")
    return MESSAGE_HEADER.pack(POSE_MAGIC, message_version(message), msg_type, 0, len(payload)) + payload


def message_version(message: Mapping[str, Any]) -> int:
    """The stream version a message belongs to: 2 for a person's pose, an event, a version-2
    skeleton; 1 for everything a version-1 client receives."""
    kind = message.get("type")
    if kind in ("enter", "leave") or (kind == "pose" and "person" in message) or \
            (kind == "skeleton" and message.get("protocol") == PEOPLE_VERSION):
        return PEOPLE_VERSION
    return PROTOCOL_VERSION


def _encode_pose_payload(message: Mapping[str, Any]) -> bytes:
    rotations = np.asarray(message["rotations"], dtype="<f4")  # (J, 4)
    n_joints = rotations.shape[0]
    latency = message["latency_ms"]
    floats = np.concatenate(
        [
            np.asarray(message["root_position"], dtype="<f4").reshape(3),
            rotations.reshape(n_joints * 4),
            np.asarray(message["offsets"], dtype="<f4").reshape(n_joints * 3),
            np.asarray(message["contacts"], dtype="<f4").reshape(2),
        ]
    )
    parts = [POSE_FIXED.pack(int(message["seq"]), float(message["timestamp"]), n_joints, len(latency))]
    parts.append(floats.tobytes())
    for stage, ms in latency.items():
        name = stage.encode("utf-8")
        parts.append(struct.pack("<B", len(name)) + name + struct.pack("<f", ms))
    return b"".join(parts)


def decode_binary(data: bytes | bytearray | memoryview) -> dict:
    """Decode exactly one binary stream message into its message dict."""
    message, used = _decode_one(memoryview(data).cast("B"), 0)
    if used != len(data):
        raise ProtocolError(f"{len(data) - used} trailing bytes after a {message['type']} message")
    return message


def decode_binary_stream(data: bytes | bytearray | memoryview) -> list[dict]:
    """Decode binary messages laid back to back (the sample file's layout)."""
    view = memoryview(data).cast("B")
    messages, at = [], 0
    while at < len(view):
        message, at = _decode_one(view, at)
        messages.append(message)
    return messages


def decode_message(data: str | bytes | bytearray | memoryview) -> dict:
    """Decode one WebSocket message: text frames are JSON, binary frames are ``MOVP``."""
    if isinstance(data, str):
        return decode_json(data)
    return decode_binary(data)


def _decode_one(view: memoryview, at: int) -> tuple[dict, int]:
    available = len(view) - at
    if available >= 4 and bytes(view[at : at + 4]) != POSE_MAGIC:
        raise ProtocolError(f"bad magic {bytes(view[at : at + 4])!r} at byte {at} (expected {POSE_MAGIC!r})")
    if available < MESSAGE_HEADER.size:
        raise ProtocolError(f"truncated header: {available} bytes, a MOVP header needs {MESSAGE_HEADER.size}")
    _, version, msg_type, flags, length = MESSAGE_HEADER.unpack_from(view, at)
    if version not in POSE_VERSIONS:
        raise ProtocolError(f"unsupported version {version} (this decoder speaks {', '.join(map(str, POSE_VERSIONS))})")
    if flags != 0:
        raise ProtocolError(f"nonzero flags 0x{flags:02x} (version {version} defines none)")
    start = at + MESSAGE_HEADER.size
    if len(view) - start < length:
        raise ProtocolError(f"payload length says {length} bytes but {len(view) - start} remain")
    payload = view[start : start + length]
    if msg_type == MSG_SKELETON:
        try:
            message = json.loads(bytes(payload).decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ProtocolError(f"skeleton payload is not UTF-8 JSON: {e}") from None
    elif msg_type == MSG_POSE and version == PEOPLE_VERSION:
        if len(payload) < PERSON.size:
            raise ProtocolError(f"version 2 pose payload of {len(payload)} bytes is shorter than its "
                                f"{PERSON.size}-byte person prefix")
        person, state = PERSON.unpack_from(payload)
        if state >= len(PERSON_STATES):
            raise ProtocolError(f"unknown person state {state} (known: {list(PERSON_STATES)})")
        message = {**_decode_pose_payload(payload[PERSON.size:]), "person": person, "state": PERSON_STATES[state]}
    elif msg_type == MSG_POSE:
        message = _decode_pose_payload(payload)
    elif msg_type in (MSG_ENTER, MSG_LEAVE):
        if version != PEOPLE_VERSION:
            raise ProtocolError(f"message type {msg_type} ({MESSAGE_TYPES[msg_type]}) needs version 2, got {version}")
        message = _decode_event(payload, msg_type)
    elif msg_type == MSG_POSE_STAMPED and version == PEOPLE_VERSION:
        raise ProtocolError("version 2 has no stamped poses (type 3)")
    elif msg_type == MSG_POSE_STAMPED:
        if len(payload) < STAMP.size:
            raise ProtocolError(f"stamped pose payload of {len(payload)} bytes is shorter than its "
                                f"{STAMP.size}-byte stamp")
        rate, flags, source_seq, source_ts, horizon, *times = STAMP.unpack_from(payload)
        if flags & ~(STAMP_PREDICTED | STAMP_CORRECTED):
            raise ProtocolError(f"unknown stamp flags 0x{flags:02x}")
        pose = _decode_pose_payload(payload[STAMP.size:])
        message = {**pose, "rate": int(rate) if float(rate).is_integer() else float(str(np.float32(rate))),
                   "predicted": bool(flags & STAMP_PREDICTED), "corrected": bool(flags & STAMP_CORRECTED),
                   "source_seq": source_seq, "source_timestamp": source_ts,
                   "horizon_ms": float(str(np.float32(horizon))),
                   "server_time": dict(zip(SERVER_TIMES, times, strict=True))}
    else:
        raise ProtocolError(f"unknown message type {msg_type} (known: {MESSAGE_TYPES})")
    return message, start + length


def _decode_pose_payload(payload: memoryview) -> dict:
    if len(payload) < POSE_FIXED.size:
        raise ProtocolError(f"pose payload of {len(payload)} bytes is shorter than its {POSE_FIXED.size}-byte header")
    seq, timestamp, n_joints, n_latency = POSE_FIXED.unpack_from(payload)
    if not 1 <= n_joints <= MAX_JOINTS:
        raise ProtocolError(f"pose joint count {n_joints} outside 1..{MAX_JOINTS}")
    n_floats = 3 + 7 * n_joints + 2
    at = POSE_FIXED.size + 4 * n_floats
    if len(payload) < at:
        raise ProtocolError(f"pose with {n_joints} joints needs {at} payload bytes, got {len(payload)}")
    floats = np.frombuffer(payload, dtype="<f4", count=n_floats, offset=POSE_FIXED.size)
    rot_end = 3 + 4 * n_joints
    latency: dict[str, float] = {}
    for i in range(n_latency):
        if at >= len(payload):
            raise ProtocolError(f"pose payload ends before latency entry {i} of {n_latency}")
        size = payload[at]
        if at + 1 + size + 4 > len(payload):
            raise ProtocolError(f"latency entry {i} of {n_latency} runs past the payload end")
        try:
            name = bytes(payload[at + 1 : at + 1 + size]).decode("utf-8")
        except UnicodeDecodeError as e:
            raise ProtocolError(f"latency entry {i} name is not UTF-8: {e}") from None
        (ms,) = struct.unpack_from("<f", payload, at + 1 + size)
        latency[name] = float(str(np.float32(ms)))
        at += 1 + size + 4
    if at != len(payload):
        raise ProtocolError(f"{len(payload) - at} unexpected bytes at the end of a pose payload")
    return {
        "type": "pose",
        "seq": seq,
        "timestamp": timestamp,
        "root_position": _canonical(floats[:3]),
        "rotations": _canonical(floats[3:rot_end].reshape(n_joints, 4)),
        "offsets": _canonical(floats[rot_end : rot_end + 3 * n_joints].reshape(n_joints, 3)),
        "contacts": _canonical(floats[rot_end + 3 * n_joints :]),
        "latency_ms": latency,
    }


def _decode_event(payload: memoryview, msg_type: int) -> dict:
    kind = MESSAGE_TYPES[msg_type]
    if len(payload) < EVENT.size:
        raise ProtocolError(f"{kind} payload of {len(payload)} bytes is shorter than {EVENT.size}")
    seq, timestamp, person = EVENT.unpack_from(payload)
    message: dict[str, Any] = {"type": kind, "seq": seq, "timestamp": timestamp, "person": person}
    at = EVENT.size
    if msg_type == MSG_ENTER:
        if len(payload) < at + 2:
            raise ProtocolError(f"enter payload of {len(payload)} bytes has no joint count")
        (n_joints,) = struct.unpack_from("<H", payload, at)
        if not 1 <= n_joints <= MAX_JOINTS:
            raise ProtocolError(f"enter joint count {n_joints} outside 1..{MAX_JOINTS}")
        at += 2
        if len(payload) - at != 12 * n_joints:
            raise ProtocolError(f"enter with {n_joints} joints needs {at + 12 * n_joints} payload bytes, "
                                f"got {len(payload)}")
        floats = np.frombuffer(payload, dtype="<f4", count=3 * n_joints, offset=at)
        message["offsets"] = _canonical(floats.reshape(n_joints, 3))
        at += 12 * n_joints
    if at != len(payload):
        raise ProtocolError(f"{len(payload) - at} unexpected bytes at the end of a {kind} payload")
    return message


def person_pose_message(pose: Mapping[str, Any], person: int, state: str) -> dict:
    """Version 2: ``pose`` (a ``pose_message``) as person ``person``'s, ``state`` tracking or coasting."""
    if isinstance(person, bool) or not isinstance(person, (int, np.integer)) or not 1 <= int(person) <= MAX_PERSON_ID:
        raise ProtocolError(f"person id must be an integer in 1..2**32-1, got {person!r}")
    if state not in PERSON_STATES:
        raise ProtocolError(f"person state must be one of {list(PERSON_STATES)}, got {state!r}")
    return {**pose, "person": int(person), "state": state}


def event_message(kind: str, seq: int, timestamp: float, person: int, offsets: np.ndarray | None = None) -> dict:
    """Version 2: ``enter`` (with the person's bone offsets (J, 3), metres) or ``leave``."""
    if kind not in ("enter", "leave"):
        raise ProtocolError(f"event must be 'enter' or 'leave', got {kind!r}")
    if not (isinstance(seq, (int, np.integer)) and 0 <= int(seq) < 2**32):
        raise ProtocolError(f"seq must be an integer in 0..2**32-1, got {seq!r}")
    if not math.isfinite(float(timestamp)):
        raise ProtocolError(f"timestamp must be a finite number, got {timestamp!r}")
    if isinstance(person, bool) or not isinstance(person, (int, np.integer)) or not 1 <= int(person) <= MAX_PERSON_ID:
        raise ProtocolError(f"person id must be an integer in 1..2**32-1, got {person!r}")
    message: dict[str, Any] = {"type": kind, "seq": int(seq), "timestamp": float(timestamp), "person": int(person)}
    if kind == "enter":
        off = np.asarray(offsets)
        if off.ndim != 2 or off.shape[1] != 3 or not 1 <= off.shape[0] <= MAX_JOINTS:
            raise ProtocolError(f"enter offsets must have shape (J, 3), got {off.shape}")
        message["offsets"] = f32_values(off, off.shape, "offsets")
    return message
