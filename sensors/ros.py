"""``ros:BAG[#TOPIC]``: ``sensor_msgs/PointCloud2`` messages of a ROS bag, via ``rosbags`` (pure Python).

``BAG`` is a ROS 1 ``.bag`` file, or a ROS 2 bag: its folder (the one holding ``metadata.yaml``)
or a ``.db3`` / ``.mcap`` file inside it, or an MCAP file on its own (as Foxglove and other tools
write them: ROS 2 messages, ``ros2msg`` schemas, CDR), read with the ``mcap`` package.

``TOPIC`` picks the topic; without it the bag's only PointCloud2 topic is used (several: the error
lists them). Any field layout decodes: ``x``, ``y``,
``z`` of any numeric type (float32 and float64 in practice) at any offset, padding and extra
fields (intensity, ring, time) skipped, row padding (``row_step`` > ``width * point_step``),
organized clouds (``height`` > 1), either byte order. Points that are NaN (no return in an
organized cloud) are dropped. A cloud in a camera optical frame (``frame_id`` ending in
``optical_frame``: z forward, x right, y down) is turned to x forward, y left, z up.

A frame's timestamp is its ``header.stamp``, or the time the bag recorded it when the stamp is
zero. A message that does not deserialize or whose layout is inconsistent is counted in
``stats.malformed`` and skipped. ``write_bag`` writes frames into a bag (``movin`` sessions to ROS,
and the tests' bags), next to the reader as the style asks.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats, skip_malformed
from sensors.registry import require

EXTRA = "ros"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POINTCLOUD2_ROS1 = "sensor_msgs/PointCloud2"
# sensor_msgs/PointField datatypes -> numpy types
FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
# camera optical frame (z forward, x right, y down) -> x forward, y left, z up: rows of R, p' = R p
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=np.float32)


def bag_path(path: str | Path) -> Path:
    """The path to open: a ROS 1 file, a ROS 2 bag's folder (from a file in it), or a lone MCAP."""
    path = Path(path)
    if path.is_file() and path.suffix == ".db3":
        if not (path.parent / "metadata.yaml").exists():
            raise SourceError(f"{path}: a ROS 2 .db3 file without its metadata.yaml next to it; "
                              "open the bag's folder as recorded by `ros2 bag record`")
        return path.parent
    if path.is_file() and path.suffix == ".mcap" and (path.parent / "metadata.yaml").exists():
        return path.parent
    return path


def decode_pointcloud2(msg) -> tuple[np.ndarray, float]:
    """A deserialized PointCloud2 -> ((N, 3) float32 x forward y left z up, header stamp in s).

    Raises ValueError naming what is inconsistent (a missing coordinate, a field past the point,
    data shorter than the layout says).
    """
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    fields = {f.name: f for f in msg.fields}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise ValueError(f"PointCloud2 has no field {missing[0]!r} (fields: {sorted(fields)})")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for c in "xyz":
        f = fields[c]
        kind = FIELD_TYPES.get(int(f.datatype))
        if kind is None:
            raise ValueError(f"PointCloud2 field {c!r} has unknown datatype {f.datatype}")
        size = np.dtype(kind).itemsize
        if int(f.offset) < 0 or int(f.offset) + size > point_step:
            raise ValueError(f"PointCloud2 field {c!r} at offset {f.offset} ({size} bytes) does not fit "
                             f"in point_step {point_step}")
        names.append(c)
        formats.append(order + kind)
        offsets.append(int(f.offset))
    if height * width == 0:
        return np.zeros((0, 3), np.float32), stamp_seconds(msg.header.stamp)
    if row_step < width * point_step:
        raise ValueError(f"PointCloud2 row_step {row_step} < width {width} x point_step {point_step}")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < height * row_step:
        raise ValueError(f"PointCloud2 data holds {data.size} bytes, height {height} x row_step {row_step} "
                         f"needs {height * row_step}")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    rows = data[: height * row_step].reshape(height, row_step)[:, : width * point_step]
    cloud = np.ascontiguousarray(rows).view(dtype).reshape(-1)  # (H * W,) structured
    points = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float32)  # (N, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if str(msg.header.frame_id).endswith("optical_frame"):
        points = points @ R_BODY_OPTICAL.T
    return points, stamp_seconds(msg.header.stamp)


def stamp_seconds(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


class BagSource:
    """The PointCloud2 messages of one topic of a bag, in bag order."""

    live = False

    def __init__(self, path: str | Path, topic: str | None = None, name: str | None = None) -> None:
        self.name = name or f"ros:{path}" + (f"#{topic}" if topic else "")
        highlevel = require("rosbags.highlevel", self.name, EXTRA)
        self._AnyReader = highlevel.AnyReader
        self.path = bag_path(path)
        if not self.path.exists():
            raise SourceError(f"{self.name}: no such bag {str(path)!r}")
        self.stats = SourceStats()
        try:
            with self._open() as reader:
                clouds = {c.topic: c for c in reader.connections if c.msgtype in (POINTCLOUD2, POINTCLOUD2_ROS1)}
                if topic is None:
                    if len(clouds) != 1:
                        listed = sorted(f"{c.topic} ({c.msgtype})" for c in reader.connections)
                        what = "no" if not clouds else f"{len(clouds)}"
                        raise SourceError(f"{self.name}: {what} sensor_msgs/PointCloud2 topics in the bag"
                                          + ("; pick one with ros:BAG#TOPIC" if clouds else "")
                                          + f" (topics: {', '.join(listed) or 'none'})")
                    topic = next(iter(clouds))
                elif topic not in clouds:
                    raise SourceError(f"{self.name}: topic {topic!r} is not a PointCloud2 topic of the bag "
                                      f"(PointCloud2 topics: {sorted(clouds) or 'none'})")
                count = sum(c.msgcount for c in reader.connections if c.topic == topic)
                duration = reader.duration * 1e-9
        except SourceError:
            raise
        except Exception as e:  # noqa: BLE001 - rosbags raises many kinds; the bag is unreadable
            raise SourceError(f"{self.name}: cannot read the bag ({type(e).__name__}: {e})") from None
        self.topic = topic
        self.n_messages = int(count)
        self.rate_hz = round((count - 1) / duration, 3) if count > 1 and duration > 0 else 20.0

    def _open(self):
        if self.path.is_file() and self.path.suffix == ".mcap":
            return LoneMcapReader(self.path)
        return self._AnyReader([self.path])

    def frames(self) -> Iterator[SensorFrame]:
        with self._open() as reader:
            connections = [c for c in reader.connections if c.topic == self.topic]
            for connection, t_ns, raw in reader.messages(connections=connections):
                self.stats.packets += 1
                try:
                    msg = reader.deserialize(raw, connection.msgtype)
                    points, stamp = decode_pointcloud2(msg)
                except Exception as e:  # noqa: BLE001 - one bad message is skipped, never the bag
                    skip_malformed(self.stats, f"message at {t_ns} ns: {type(e).__name__}: {e}")
                    continue
                self.stats.frames += 1
                yield SensorFrame(points, stamp if stamp > 0 else t_ns * 1e-9)

    def close(self) -> None:
        pass


def open(arg: str, name: str) -> BagSource:  # noqa: A001 - the registry's entry point
    path, _, topic = arg.partition("#")
    if not path:
        raise SourceError(f"{name!r}: expected ros:BAG[#TOPIC]")
    return BagSource(path, topic or None, name)


class LoneMcapReader:
    """The few calls of ``rosbags.highlevel.AnyReader`` that ``BagSource`` makes, for an MCAP file
    without a rosbag2 ``metadata.yaml``: channels are connections, ``ros2msg`` schemas are parsed
    into a ``rosbags`` typestore, messages deserialize from CDR."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.connections: list = []
        self.duration = 0

    def __enter__(self) -> LoneMcapReader:
        from mcap.reader import make_reader
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self._file = self.path.open("rb")
        self._reader = make_reader(self._file)
        summary = self._reader.get_summary()
        if summary is None:
            raise ValueError("no summary section (an MCAP file that was not closed properly)")
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        types: dict = {}
        self.connections = []
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            if schema is None or schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
                continue
            types.update(get_types_from_msg(schema.data.decode(), schema.name))
            self.connections.append(_Channel(channel.topic, schema.name, int(counts.get(channel.id, 0))))
        self.typestore = get_typestore(Stores.EMPTY)
        self.typestore.register(types)
        if summary.statistics and summary.statistics.message_count:
            self.duration = summary.statistics.message_end_time - summary.statistics.message_start_time
        return self

    def __exit__(self, *exc) -> None:
        self._file.close()

    def messages(self, connections):
        by_topic = {c.topic: c for c in connections}
        for _, channel, message in self._reader.iter_messages(topics=list(by_topic)):
            yield by_topic[channel.topic], message.log_time, message.data

    def deserialize(self, raw: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(raw, msgtype)


@dataclass(frozen=True)
class _Channel:
    topic: str
    msgtype: str
    msgcount: int


# ---- writing -----------------------------------------------------------------------------------


def pointcloud2(typestore, points: np.ndarray, timestamp: float, frame_id: str = "lidar"):
    """A PointCloud2 message of ``points`` ((N, 3) float32): x, y, z float32, point_step 12."""
    points = np.ascontiguousarray(points, dtype="<f4")
    types = typestore.types
    Time, Header = types["builtin_interfaces/msg/Time"], types["std_msgs/msg/Header"]
    Field, Cloud = types["sensor_msgs/msg/PointField"], types["sensor_msgs/msg/PointCloud2"]
    sec = int(np.floor(timestamp))
    stamp = Time(sec=sec, nanosec=int(round((timestamp - sec) * 1e9)) % 1_000_000_000)
    header = Header(seq=0, stamp=stamp, frame_id=frame_id) if "seq" in Header.__dataclass_fields__ \
        else Header(stamp=stamp, frame_id=frame_id)
    fields = [Field(name=c, offset=4 * i, datatype=7, count=1) for i, c in enumerate("xyz")]
    return Cloud(header=header, height=1, width=len(points), fields=fields, is_bigendian=False, point_step=12,
                 row_step=12 * len(points), data=points.view(np.uint8).reshape(-1), is_dense=True)


def write_bag(path: str | Path, frames: Sequence[np.ndarray], timestamps: Sequence[float], *,
              topic: str = "/points", frame_id: str = "lidar", storage: str | None = None) -> Path:
    """Write ``frames`` ((N, 3) float32 each) as PointCloud2 on ``topic``; returns the bag's path.

    storage: ``ros1`` (a ``.bag`` file), ``sqlite3`` or ``mcap`` (a ROS 2 bag folder); None picks
    ros1 for a path ending in ``.bag``, else sqlite3.
    """
    path = Path(path)
    storage = storage or ("ros1" if path.suffix == ".bag" else "sqlite3")
    typesys = require("rosbags.typesys", f"ros:{path}", EXTRA)
    if len(frames) != len(timestamps):
        raise ValueError(f"write_bag: {len(frames)} frames but {len(timestamps)} timestamps")
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        typestore = typesys.get_typestore(typesys.Stores.ROS1_NOETIC)
        writer, serialize = Writer(path), typestore.serialize_ros1
    elif storage in ("sqlite3", "mcap"):
        from rosbags.rosbag2 import StoragePlugin, Writer

        typestore = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer, serialize = Writer(path, version=9, storage_plugin=plugin), typestore.serialize_cdr
    else:
        raise ValueError(f"write_bag: storage must be ros1, sqlite3 or mcap, got {storage!r}")
    with writer:
        connection = writer.add_connection(topic, POINTCLOUD2, typestore=typestore)
        for points, timestamp in zip(frames, timestamps):
            msg = pointcloud2(typestore, points, float(timestamp), frame_id)
            writer.write(connection, int(round(float(timestamp) * 1e9)), serialize(msg, POINTCLOUD2))
    return path
