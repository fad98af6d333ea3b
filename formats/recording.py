"""Recordings: raw LiDAR frames and poses, written live to MCAP; read back for replay and BVH export.

File layout (MCAP, JSON-schema encoding, zstd chunks; opens directly in Foxglove):

- ``/movin/{sensor}/points``, ``foxglove.PointCloud``, one per processed frame: the raw returns
  in the sensor frame, packed little-endian float32 ``x y z`` (+ ``uint8 foreground`` when
  segmented, stride 13), ``frame_id`` = the sensor's name;
- ``/movin/{sensor}/pose``, ``movin.Pose``, one per frame with a pose: seq, the ingest timestamp,
  root position, local rotations (xyzw), offsets, contacts, world joint positions, latency, state;
- ``/tf``, ``foxglove.FrameTransform``, when the sensor's pose changes: ``world`` -> sensor, the
  calibration's ``T_world_sensor``;
- ``/movin/{sensor}/calibration``, ``movin.Calibration``, at the start and whenever the calibration
  changes: the whole document, background included, so a take can be re-solved offline. Each frame
  is stamped with the calibration it was processed with (``FrameResult.calibration``, set by the
  tracker), never with the one in force when the writer gets to it;

plus a ``movin.recording`` metadata record (format version, sensor, start time, the skeleton
message of the pose stream). Message log times are the ingest timestamps in nanoseconds (the
pose keeps the float seconds too, as ``sensor_timestamp``).

Crash safety: ``Recorder.offer`` only queues (pipeline thread, ``formats.queues.DropQueue``); a
writer thread encodes and writes,
and closes the current chunk and flushes the file at least every ``flush_interval`` seconds (0.5 s).
A process killed mid-recording leaves a file whose complete chunks hold every frame up to the last
flush; ``read_recording`` reads such a file (it stops at the torn tail and says so), and
``repair_recording`` rewrites it with a proper summary so any MCAP tool opens it.

A write that fails (disk full, I/O error) is a state, not a crash: the writer stops at once, the
recorder's ``state`` becomes ``failed`` with the ``error``, the file is cut back to its last good
flush (or removed when no frame reached the disk, so no empty file is left) and ``on_failure`` is
called. A recorder that cannot even write its header raises the ``OSError`` and leaves no file.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from formats.queues import DropQueue
from model.pose import PoseFrame
from model.rotations import quat_from_matrix

log = logging.getLogger(__name__)

FORMAT = "movin.recording"
FORMAT_VERSION = 1
POINTS_TOPIC = "/movin/{sensor}/points"
POSE_TOPIC = "/movin/{sensor}/pose"
CALIBRATION_TOPIC = "/movin/{sensor}/calibration"
TF_TOPIC = "/tf"
_FLOAT32, _UINT8 = 7, 1  # foxglove.NumericType
_MAGIC = b"\x89MCAP0\r\n"

# Foxglove's published JSON schemas (github.com/foxglove/schemas), trimmed to the fields we write.
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
POINT_CLOUD_SCHEMA = {
    "title": "foxglove.PointCloud",
    "description": "A collection of N-dimensional points, which may contain additional fields with information "
                   "like normals, intensity, etc.",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC3, "orientation": _QUAT}},
        "point_stride": {"type": "integer", "minimum": 0},
        "fields": {"type": "array", "items": {"type": "object", "properties": {
            "name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0},
            "type": {"type": "integer", "description": "foxglove.NumericType: 1 UINT8 ... 7 FLOAT32 8 FLOAT64"}}}},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}
FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                   "child_frame_id": {"type": "string"}, "translation": _VEC3, "rotation": _QUAT},
}
CALIBRATION_SCHEMA = {
    "title": "movin.Calibration",
    "description": "The sensor's calibration document (calibration.store), background arrays inline",
    "type": "object",
}
_NUMS = {"type": "array", "items": {"type": "number"}}
POSE_SCHEMA = {
    "title": "movin.Pose",
    "description": "One MOVIN pose (see docs/protocol.md, pose message), world frame, metres, quaternions xyzw",
    "type": "object",
    "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "seq": {"type": "integer"}, "sensor_timestamp": {"type": "number"}, "state": {"type": "string"},
        "root_position": _NUMS, "rotations": {"type": "array", "items": _NUMS},
        "offsets": {"type": "array", "items": _NUMS}, "contacts": _NUMS,
        "positions": {"type": "array", "items": _NUMS},
        "latency_ms": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}


_UNSET = object()


class FrameToRecord(Protocol):
    """What the recorder writes of a frame: the fields of ``tracker.FrameResult`` it reads."""

    sensor: str
    seq: int
    timestamp: float
    s_points: np.ndarray  # (N, 3) sensor frame
    foreground: np.ndarray | None  # (N,) bool, when segmented
    pose: PoseFrame | None
    state: str
    latency_ms: dict[str, float]
    calibration: Any  # the frame's calibration.store.Calibration (to_dict, T_world_sensor), or None


class RecordingError(ValueError):
    """A recording file that cannot be read; the message names the file and what is wrong."""


def _stamp(t: float) -> dict[str, int]:
    ns = max(0, int(round(t * 1e9)))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


def _f(a: np.ndarray) -> list:
    """float64 -> nested lists of floats; JSON keeps a double's value exactly."""
    return np.asarray(a, dtype=np.float64).tolist()


def encode_point_cloud(sensor: str, timestamp: float, s_points: np.ndarray,
                       foreground: np.ndarray | None) -> dict[str, Any]:
    """A foxglove.PointCloud message (JSON) of (N, 3) sensor-frame points, packed float32."""
    pts = np.ascontiguousarray(s_points, dtype="<f4").reshape(-1, 3)
    fields = [{"name": a, "offset": 4 * i, "type": _FLOAT32} for i, a in enumerate("xyz")]
    if foreground is not None:
        rec = np.empty(len(pts), dtype=np.dtype([("xyz", "<f4", 3), ("fg", "u1")]))  # stride 13
        rec["xyz"] = pts
        rec["fg"] = np.asarray(foreground, dtype=bool)
        fields.append({"name": "foreground", "offset": 12, "type": _UINT8})
        data, stride = rec.tobytes(), 13
    else:
        data, stride = pts.tobytes(), 12
    return {
        "timestamp": _stamp(timestamp), "frame_id": sensor,
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "point_stride": stride, "fields": fields, "data": base64.b64encode(data).decode("ascii"),
    }


def decode_point_cloud(msg: dict[str, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """foxglove.PointCloud (as ``encode_point_cloud`` writes it) -> (N, 3) float32, (N,) bool | None."""
    try:
        data = base64.b64decode(msg["data"], validate=True)
        stride = int(msg["point_stride"])
        fields = {f["name"]: (int(f["offset"]), int(f["type"])) for f in msg["fields"]}
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"point cloud message is malformed: {e!r}") from None
    if fields.get("x") != (0, _FLOAT32) or fields.get("y") != (4, _FLOAT32) or fields.get("z") != (8, _FLOAT32):
        raise RecordingError(f"point cloud fields {fields} are not packed float32 x, y, z at offsets 0, 4, 8")
    if stride < 12 or len(data) % stride:
        raise RecordingError(f"point cloud data of {len(data)} bytes is not a whole number of {stride}-byte points")
    raw = np.frombuffer(data, dtype=np.uint8).reshape(-1, stride)
    points = raw[:, :12].copy().view("<f4").reshape(-1, 3)
    foreground = None
    if "foreground" in fields:
        off, typ = fields["foreground"]
        if typ != _UINT8 or off >= stride:
            raise RecordingError(f"point cloud field foreground {fields['foreground']} is not a uint8 in the point")
        foreground = raw[:, off].astype(bool)
    return points.astype(np.float32, copy=False), foreground


# --- writing -------------------------------------------------------------------------------------


@dataclass
class RecorderStats:
    frames: int = 0  # point clouds written
    poses: int = 0  # poses written
    dropped: int = 0  # frames the writer could not keep up with (queue full)
    flushes: int = 0
    bytes: int = 0
    first_timestamp: float | None = None
    last_timestamp: float | None = None


def _sensor_profile(calibration: Any) -> str | None:
    """The sensor profile name a calibration was made for (``parameters.sensor_profile.name``)."""
    params = getattr(calibration, "parameters", None) or {}
    name = params.get("sensor_profile", {}).get("name") if isinstance(params, dict) else None
    return str(name) if name else None


class RecordingState(str, Enum):
    RECORDING = "recording"
    COMPLETE = "complete"  # stopped, the file finished
    FAILED = "failed"  # a write failed: the file keeps what was flushed before it


def _open_exclusive(path: Path) -> IO[bytes]:
    return open(path, "xb")  # never overwrite an existing recording


class Recorder:
    """A hub subscriber that writes one sensor's frames and poses to an MCAP file as they come.

    ``offer`` (pipeline thread) appends to a bounded queue; the writer thread does the rest.
    ``stop()`` drains the queue, finishes the file (summary, indexes) and returns the stats.
    """

    def __init__(self, path: str | os.PathLike[str], sensor: str, *, skeleton: dict[str, Any] | None = None,
                 calibration: Any = None, flush_interval: float = 0.5, max_queue: int = 200,
                 extra: dict[str, str] | None = None,
                 on_failure: Callable[[Recorder], None] | None = None,
                 open_file: Callable[[Path], IO[bytes]] = _open_exclusive) -> None:
        """``calibration``: the one in force when the take starts, for the metadata only (its sensor
        profile); each frame's own comes with the frame (``FrameResult.calibration``).
        ``on_failure(recorder)`` runs on the writer thread when a write fails; ``open_file`` creates
        the file (tests give one that fails like a full disk)."""
        if not flush_interval > 0:
            raise ValueError(f"Recorder: flush_interval must be > 0 s, got {flush_interval!r}")
        self.path = Path(path)
        self.sensor = sensor
        self.flush_interval = float(flush_interval)
        self.stats = RecorderStats()
        self.started = time.time()
        self.state = RecordingState.RECORDING
        self.failed_at: float | None = None  # time.time() of the failed write
        self.removed = False  # True: the failure left no frame on disk and the file was removed
        self._on_failure = on_failure
        self._queue: DropQueue[FrameToRecord] = DropQueue(max_queue, on_drop=self._dropped)
        self._error: BaseException | None = None
        self._last_T: np.ndarray | None = None
        self._last_calibration: Any = _UNSET
        self._good_size = 0  # bytes of the file up to its last successful flush
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open_file(self.path)
        try:
            self._start_file(skeleton, calibration, extra)
        except BaseException:
            self._close_quietly()
            self.path.unlink(missing_ok=True)  # no header on disk: nothing worth keeping
            raise
        self._thread = threading.Thread(target=self._run, name=f"recorder-{sensor}", daemon=True)
        self._thread.start()

    def _start_file(self, skeleton: dict[str, Any] | None, calibration: Any, extra: dict[str, str] | None) -> None:
        sensor = self.sensor
        self._writer = Writer(self._file, chunk_size=4 * 1024 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="movin")
        meta = {
            "format": FORMAT, "format_version": str(FORMAT_VERSION), "sensor": sensor,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started)),
            "started_unix": repr(self.started),
        }
        if skeleton is not None:
            meta["skeleton"] = json.dumps(skeleton, separators=(",", ":"))
        profile = _sensor_profile(calibration)
        if profile:  # the scan pattern (a formats.profiles name), from the calibration
            meta["sensor_profile"] = profile
        meta.update(extra or {})
        self._writer.add_metadata(FORMAT, meta)
        self._channels = {
            "points": self._channel(POINTS_TOPIC.format(sensor=sensor), POINT_CLOUD_SCHEMA),
            "pose": self._channel(POSE_TOPIC.format(sensor=sensor), POSE_SCHEMA),
            "tf": self._channel(TF_TOPIC, FRAME_TRANSFORM_SCHEMA),
            "calibration": self._channel(CALIBRATION_TOPIC.format(sensor=sensor), CALIBRATION_SCHEMA),
        }
        self._writer.flush()
        self._good_size = self._file.tell()

    def _channel(self, topic: str, schema: dict[str, Any]) -> int:
        sid = self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
        return self._writer.register_channel(topic, "json", sid)

    # pipeline thread
    def offer(self, result: FrameToRecord) -> None:
        if result.sensor == self.sensor:
            self._queue.put(result)

    def _dropped(self) -> None:
        self.stats.dropped += 1

    @property
    def error(self) -> BaseException | None:
        return self._error

    def stop(self, timeout: float = 10.0) -> RecorderStats:
        """Drain, finish the file and return the stats (after a failure: at once, nothing more is written)."""
        self._queue.close()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise RuntimeError(f"recorder {self.path}: writer thread did not finish within {timeout} s")
        return self.stats

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval
        dirty = False  # written since the last flush
        try:
            while True:
                stopping = self._queue.closed  # read before the drain: what was queued before it is taken
                batch = self._queue.drain(timeout=max(0.0, next_flush - time.monotonic()))
                for result in batch:
                    self._write(result)
                dirty = dirty or bool(batch)
                if time.monotonic() >= next_flush:
                    if dirty:
                        self._writer.flush()
                        self._good_size = self._file.tell()
                        self.stats.flushes += 1
                        dirty = False
                    next_flush = time.monotonic() + self.flush_interval
                if stopping:
                    break
            self._writer.finish()
            self._file.close()
        except BaseException as e:  # noqa: BLE001 - disk full, etc.: keep what is on disk, say why
            self._fail(e)
            return
        self.state = RecordingState.COMPLETE
        self.stats.bytes = self.path.stat().st_size

    def _fail(self, error: BaseException) -> None:
        self._error = error
        self.failed_at = time.time()
        self.state = RecordingState.FAILED  # first, so that readers see it before the clean-up
        self._queue.close()
        self._close_quietly()
        kept = self.stats.flushes > 0  # a frame reached the disk: the file is worth keeping
        try:
            if kept:
                os.truncate(self.path, self._good_size)  # drop the torn chunk; shrinking needs no space
            else:
                self.path.unlink(missing_ok=True)
                self.removed = True
        except OSError:
            pass
        self.stats.bytes = self._good_size if kept else 0
        log.error("recording %s failed while writing: %s; %s", self.path.name, describe_error(error),
                  f"the file keeps the {self.stats.flushes} flushes before it" if kept else
                  "no frame had reached the disk, the file is removed")
        if self._on_failure is not None:
            try:
                self._on_failure(self)
            except Exception:  # noqa: BLE001 - the failure is recorded; a broken callback must not hide it
                log.exception("recorder %s: on_failure callback failed", self.path)

    def _close_quietly(self) -> None:
        try:
            self._file.close()
        except (OSError, ValueError):  # the buffered tail could not be written either (the disk is still full)
            pass

    def _write(self, r: FrameToRecord) -> None:
        t = float(r.timestamp)
        ns = _ns(t)
        s = self.stats
        s.first_timestamp = t if s.first_timestamp is None else s.first_timestamp
        s.last_timestamp = t
        cal = r.calibration
        if cal is not self._last_calibration:
            self._last_calibration = cal
            doc = None if cal is None else cal.to_dict(inline_background=True)
            self._add("calibration", ns, {"timestamp": _stamp(t), "calibration": doc}, r.seq)
        T = None if cal is None else np.asarray(cal.T_world_sensor, dtype=np.float64)
        if T is not None and (self._last_T is None or not np.allclose(T, self._last_T, atol=1e-9)):
            self._last_T = T
            q = quat_from_matrix(T[:3, :3])
            tf = {"timestamp": _stamp(t), "parent_frame_id": "world", "child_frame_id": self.sensor,
                  "translation": dict(zip("xyz", _f(T[:3, 3]), strict=True)),
                  "rotation": dict(zip("xyzw", _f(q), strict=True))}
            self._add("tf", ns, tf, r.seq)
        cloud = encode_point_cloud(self.sensor, t, r.s_points, r.foreground)
        self._add("points", ns, cloud, r.seq)
        s.frames += 1
        if r.pose is not None:
            p = r.pose
            pose = {
                "timestamp": _stamp(t), "frame_id": "world", "seq": int(r.seq), "sensor_timestamp": t,
                "state": r.state, "root_position": _f(p.root_position), "rotations": _f(p.rotations),
                "offsets": _f(p.offsets), "contacts": _f(p.contacts), "positions": _f(p.positions),
                "latency_ms": {k: float(v) for k, v in r.latency_ms.items() if math.isfinite(v)},
            }
            self._add("pose", ns, pose, r.seq)
            s.poses += 1

    def _add(self, channel: str, ns: int, message: dict[str, Any], seq: int) -> None:
        data = json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
        self._writer.add_message(self._channels[channel], log_time=ns, data=data, publish_time=ns,
                                 sequence=int(seq) & 0xFFFFFFFF)


def describe_error(error: BaseException) -> str:
    """``[Errno 28] No space left on device`` without the path (the caller names the file)."""
    if isinstance(error, OSError) and error.strerror:
        return f"[Errno {error.errno}] {error.strerror}" if error.errno is not None else error.strerror
    return f"{type(error).__name__}: {error}"


# --- reading -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordedFrame:
    seq: int
    timestamp: float
    s_points: np.ndarray  # (N, 3) float32 sensor frame
    foreground: np.ndarray | None  # (N,) bool


@dataclass
class RecordedPose(PoseFrame):
    """A recorded ``PoseFrame`` (world, metres) with its frame's seq, timestamp, state and latency."""

    seq: int = 0
    timestamp: float = 0.0
    state: str = ""
    latency_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Recording:
    path: Path
    meta: dict[str, str]
    frames: list[RecordedFrame] = field(default_factory=list)
    poses: list[RecordedPose] = field(default_factory=list)
    transforms: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (timestamp, T_world_sensor)
    calibrations: list[tuple[float, dict | None]] = field(default_factory=list)  # (timestamp, document)
    complete: bool = True  # False: the file ends in a torn tail (the writer was killed)

    @property
    def sensor(self) -> str:
        return self.meta.get("sensor", "")

    @property
    def calibration(self) -> dict | None:
        """The calibration document in force at the first frame (``movin infer`` re-solves with it);
        ``calibrations`` lists every change during the take."""
        return self.calibrations[0][1] if self.calibrations else None

    @property
    def skeleton(self) -> dict[str, Any] | None:
        text = self.meta.get("skeleton")
        return json.loads(text) if text else None


def _records(path: Path) -> Iterator[Any]:
    """Every record of an MCAP file in order; a torn tail ends the iteration with a None sentinel."""
    with open(path, "rb") as f:
        magic = f.read(8)
        if magic != _MAGIC:
            what = "is empty" if not magic else f"is not an MCAP file (starts with {magic!r})"
            raise RecordingError(f"recording {str(path)!r} {what}")
        f.seek(0)
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        try:
            yield from reader.records
        except (McapError, EOFError, ValueError, OSError, KeyError) as e:
            # A killed writer leaves a partly written chunk; the complete chunks before it are good.
            log.info("recording %s: stops at a torn tail (%s)", path, e)
            yield None


def _iter(path: str | os.PathLike[str], topics: set[str] | None) -> Iterator[tuple[str, Message | Metadata | None]]:
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"recording {str(path)!r} does not exist")
    channels: dict[int, str] = {}
    for record in _records(path):
        if record is None:
            yield "", None
            return
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Metadata):
            yield "", record
        elif isinstance(record, Message):
            topic = channels.get(record.channel_id, "")
            if topics is None or topic in topics:
                yield topic, record
        elif isinstance(record, Footer):
            return


def read_recording(path: str | os.PathLike[str], *, points: bool = True) -> Recording:
    """Every frame and pose of a recording (complete, or cut short by a crash: ``complete`` False)."""
    rec = Recording(Path(path), {})
    for topic, record in _iter(path, None):
        if record is None:
            rec.complete = False
        elif isinstance(record, Metadata):
            if record.name == FORMAT:
                rec.meta = dict(record.metadata)
        elif topic.endswith("/points"):
            if points:
                msg = json.loads(record.data)
                pts, fg = decode_point_cloud(msg)
                rec.frames.append(RecordedFrame(int(record.sequence), record.log_time / 1e9, pts, fg))
        elif topic.endswith("/pose"):
            m = json.loads(record.data)
            rec.poses.append(RecordedPose(
                np.asarray(m["root_position"]), np.asarray(m["rotations"]), np.asarray(m["offsets"]),
                np.asarray(m["contacts"]), np.asarray(m["positions"]), seq=int(m["seq"]),
                timestamp=float(m["sensor_timestamp"]), state=str(m.get("state", "")),
                latency_ms=dict(m.get("latency_ms", {}))))
        elif topic.endswith("/calibration"):
            rec.calibrations.append((record.log_time / 1e9, json.loads(record.data)["calibration"]))
        elif topic == TF_TOPIC:
            m = json.loads(record.data)
            T = np.eye(4)
            from model.rotations import matrix_from_quat

            T[:3, :3] = matrix_from_quat(np.array([m["rotation"][k] for k in "xyzw"]))
            T[:3, 3] = [m["translation"][k] for k in "xyz"]
            rec.transforms.append((record.log_time / 1e9, T))
    if rec.meta.get("format") != FORMAT:
        raise RecordingError(f"{str(path)!r} is an MCAP file but not a MOVIN recording (no {FORMAT} metadata)")
    return rec


def iter_recording_frames(path: str | os.PathLike[str]) -> Iterator[tuple[float, np.ndarray]]:
    """(timestamp s, s_points (N, 3) float32 sensor frame) of every recorded frame, in order.

    The replay source (``movin serve --source replay:FILE``) and ``movin infer FILE`` read
    recordings through this. Streams the file: memory stays at one frame.
    """
    meta_ok = False
    for topic, record in _iter(path, None):
        if record is None:
            return
        if isinstance(record, Metadata):
            meta_ok = meta_ok or record.name == FORMAT
        elif not meta_ok:
            raise RecordingError(f"{str(path)!r} is an MCAP file but not a MOVIN recording (no {FORMAT} metadata)")
        elif topic.endswith("/points"):
            pts, _ = decode_point_cloud(json.loads(record.data))
            yield record.log_time / 1e9, pts


def is_complete(path: str | os.PathLike[str]) -> bool:
    """True when the file ends with the MCAP footer magic (it was finished, not torn)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            f.seek(-8, io.SEEK_END)
            return f.read(8) == _MAGIC
    except OSError:
        return False


def repair_recording(path: str | os.PathLike[str]) -> int:
    """Rewrite a torn recording as a complete MCAP file (summary and indexes), atomically.

    Returns how many messages it kept. A complete file is left alone (returns -1).
    """
    path = Path(path)
    if is_complete(path):
        return -1
    tmp = path.with_name(f".{path.name}.repair")
    kept = 0
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with open(tmp, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="movin (repaired)")
        for record in _records(path):
            if record is None:
                break
            if isinstance(record, Schema):
                schemas[record.id] = w.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                channels[record.id] = w.register_channel(record.topic, record.message_encoding,
                                                         schemas.get(record.schema_id, 0), record.metadata)
            elif isinstance(record, Metadata):
                w.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channels:
                w.add_message(channels[record.channel_id], log_time=record.log_time, data=record.data,
                              publish_time=record.publish_time, sequence=record.sequence)
                kept += 1
        w.finish()
    os.replace(tmp, path)
    return kept


# --- BVH export ------------------------------------------------------------------------------------
