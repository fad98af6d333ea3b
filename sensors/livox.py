"""Livox LiDARs on the SDK 2 protocol (Mid-360, HAP): live UDP point data and ``.lvx2`` recordings.

For docs/sensors.md: ``movin serve --source livox:udp`` listens on UDP port 56301, where a Mid-360
sends its point data (Livox's defaults: sensor 192.168.1.1xx, host 192.168.1.50; set the host's
address to 192.168.1.50, or the sensor's "host IP" in Livox Viewer 2, and its work mode to normal).
``livox:udp:192.168.1.12`` takes only that sensor's packets when several share the port;
``livox:udp:57000`` (or ``livox:udp:IP:57000``) listens on another port, the HAP's default.
``livox:take.lvx2`` plays a Livox Viewer 2 recording (``#N`` picks the file's N-th device, default 0);
``livox:take.pcap`` a Wireshark/tcpdump capture of the point stream (``#PORT`` if not 56301).
A non-repetitive scan has no revolutions, so packets are gathered into frames by their timestamps at
a chosen rate: 20 Hz unless the SOURCE ends in ``@HZ`` (``livox:udp@10``). No extra is needed: the
decoder is numpy.

The point-data packet (Livox SDK 2 ``LivoxLidarEthernetPacket``, little-endian, 36-byte header):
version u8, length u16 (the whole packet), time_interval u16 (0.1 us), dot_num u16, udp_cnt u16,
frame_cnt u8, data_type u8, time_type u8, pack_info u8, 11 reserved bytes, crc32 u32 (CRC-32 of the
timestamp and the data), timestamp u64 (ns), then ``dot_num`` points of ``data_type``: 1 Cartesian
high (int32 x, y, z in mm, reflectivity u8, tag u8: 14 bytes), 2 Cartesian low (int16 x, y, z in
10 mm: 8 bytes), 3 spherical (u32 depth mm, u16 theta (zenith) and u16 phi (azimuth) in 0.01 degree:
10 bytes), 0x11 dual echo (two Cartesian-high returns: 28 bytes). Type 0 (IMU) is not point data and
is passed over. A point at the origin is "no return" and dropped.

The ``.lvx2`` file (Livox "LVX2 Specifications"): a 24-byte public header (signature ``livox_tech``
in 16 bytes, version 2.0.0.0, magic 0xAC0EA767), a 5-byte private header (frame duration u32 ms,
device count u8), 63 bytes a device (lidar SN [16], hub SN [16], lidar id u32, lidar type u8,
device type u8, extrinsic enabled u8, roll, pitch, yaw (deg), x, y, z (m) float32), then frames: a
24-byte header (this frame's offset, the next frame's offset, frame index: u64 each) and packages, a
27-byte header each (version u8, lidar id u32, lidar type u8, timestamp type u8, timestamp u64 ns,
udp counter u16, data type u8, data length u32, frame counter u8, 4 reserved) and the points, laid
out as in the UDP packet. Points are left in the sensor frame (the recorded extrinsic is not applied).

Livox's frame is already REP 103: x forward, y left, z up. Timestamps: the sensor's clock in seconds
(time since power-on, or PTP/GPS time when synchronised).
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats
from sensors.pcap import UdpPacket, UdpReceiver, read_udp

POINT_PORT = 56301  # Mid-360 host point-data port
HEADER_BYTES = 36
LVX2_MAGIC = 0xAC0EA767
LVX2_SIGNATURE = b"livox_tech"
DEFAULT_RATE_HZ = 20.0

DATA_IMU, DATA_HIGH, DATA_LOW, DATA_SPHERICAL, DATA_DUAL = 0x00, 0x01, 0x02, 0x03, 0x11
_HIGH = np.dtype([("x", "<i4"), ("y", "<i4"), ("z", "<i4"), ("reflectivity", "u1"), ("tag", "u1")])
_LOW = np.dtype([("x", "<i2"), ("y", "<i2"), ("z", "<i2"), ("reflectivity", "u1"), ("tag", "u1")])
_SPHER = np.dtype([("depth", "<u4"), ("theta", "<u2"), ("phi", "<u2"), ("reflectivity", "u1"), ("tag", "u1")])
_DUAL = np.dtype([("a", _HIGH), ("b", _HIGH)])
POINT_DTYPES = {DATA_HIGH: _HIGH, DATA_LOW: _LOW, DATA_SPHERICAL: _SPHER, DATA_DUAL: _DUAL}

_HEADER = struct.Struct("<BHHHHBBBB11sIQ")
assert _HEADER.size == HEADER_BYTES
_PUBLIC = struct.Struct("<16s4BI")
_PRIVATE = struct.Struct("<IB")
_DEVICE = struct.Struct("<16s16sIBBB6f")
_FRAME = struct.Struct("<QQQ")
_PACKAGE = struct.Struct("<BIBBQHBIB4s")
assert (_PUBLIC.size, _PRIVATE.size, _DEVICE.size, _FRAME.size, _PACKAGE.size) == (24, 5, 63, 24, 27)


class MalformedPacket(ValueError):
    """Bytes that are not a Livox point packet or package; the message says what was wrong."""


def points_from_data(data_type: int, data: bytes | memoryview, count: int | None = None) -> np.ndarray:
    """(N, 3) float32 metres from a run of Livox points of ``data_type`` (origin points dropped)."""
    dtype = POINT_DTYPES.get(data_type)
    if dtype is None:
        raise MalformedPacket(f"data type 0x{data_type:02x} is not point data "
                              f"(1 high, 2 low, 3 spherical, 0x11 dual echo)")
    n = len(data) // dtype.itemsize if count is None else count
    if n * dtype.itemsize != len(data):
        raise MalformedPacket(f"{len(data)} bytes of data type 0x{data_type:02x} is not {n} points of "
                              f"{dtype.itemsize} bytes")
    raw = np.frombuffer(data, dtype=dtype, count=n)
    if data_type == DATA_HIGH:
        xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=-1) * 1e-3  # (N, 3)
    elif data_type == DATA_LOW:
        xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=-1) * 1e-2
    elif data_type == DATA_DUAL:
        xyz = np.concatenate([np.stack([raw[e]["x"], raw[e]["y"], raw[e]["z"]], axis=-1) for e in ("a", "b")]) * 1e-3
    else:
        r = raw["depth"] * 1e-3
        theta = np.radians(raw["theta"] * 0.01)  # from +z
        phi = np.radians(raw["phi"] * 0.01)  # from +x towards +y
        xyz = np.stack([r * np.sin(theta) * np.cos(phi), r * np.sin(theta) * np.sin(phi), r * np.cos(theta)], -1)
    xyz = xyz.reshape(-1, 3)
    return xyz[np.any(xyz != 0, axis=1)].astype(np.float32)


@dataclass(frozen=True)
class PointPacket:
    points: np.ndarray  # (N, 3) float32 metres, sensor frame
    timestamp_ns: int  # the packet's first point
    data_type: int
    udp_cnt: int
    frame_cnt: int
    time_type: int
    crc_ok: bool


def decode_packet(payload: bytes) -> PointPacket | None:
    """One SDK 2 point-data UDP packet -> its points; None for an IMU packet (not point data)."""
    if len(payload) < HEADER_BYTES:
        raise MalformedPacket(f"{len(payload)} bytes, shorter than the {HEADER_BYTES}-byte header")
    (version, length, _interval, dots, udp_cnt, frame_cnt, data_type, time_type, _pack_info, _rsvd, crc,
     stamp) = _HEADER.unpack_from(payload, 0)
    if length != len(payload):
        raise MalformedPacket(f"header length {length} but {len(payload)} bytes received")
    if data_type == DATA_IMU:
        return None
    dtype = POINT_DTYPES.get(data_type)
    if dtype is None:
        raise MalformedPacket(f"data type 0x{data_type:02x} is not point data")
    if HEADER_BYTES + dots * dtype.itemsize != length:
        raise MalformedPacket(f"{dots} points of {dtype.itemsize} bytes do not fill a {length}-byte packet")
    crc_ok = zlib.crc32(memoryview(payload)[28:]) == crc
    pts = points_from_data(data_type, memoryview(payload)[HEADER_BYTES:], dots)
    return PointPacket(pts, stamp, data_type, udp_cnt, frame_cnt, time_type, crc_ok)


def encode_points(points_m: np.ndarray, data_type: int, *, reflectivity: int = 100, tag: int = 0) -> bytes:
    """The writer twin of ``points_from_data``: (N, 3) metres as Livox points (dual echo: both returns alike)."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    dtype = POINT_DTYPES[data_type]
    out = np.zeros(len(p), dtype=dtype)
    if data_type in (DATA_HIGH, DATA_LOW, DATA_DUAL):
        scale = 100.0 if data_type == DATA_LOW else 1000.0
        fields = [out["a"], out["b"]] if data_type == DATA_DUAL else [out]
        for f in fields:
            for i, k in enumerate("xyz"):
                f[k] = np.round(p[:, i] * scale)
            f["reflectivity"], f["tag"] = reflectivity, tag
    else:
        r = np.linalg.norm(p, axis=1)
        theta = np.degrees(np.arccos(np.divide(p[:, 2], r, out=np.ones_like(r), where=r > 0)))
        phi = np.degrees(np.arctan2(p[:, 1], p[:, 0])) % 360.0
        out["depth"] = np.round(r * 1000.0)
        out["theta"] = np.round(theta * 100.0)
        out["phi"] = np.round(phi * 100.0) % 36000
        out["reflectivity"], out["tag"] = reflectivity, tag
    return out.tobytes()


def encode_packet(points_m: np.ndarray, *, data_type: int = DATA_HIGH, timestamp_ns: int = 0, udp_cnt: int = 0,
                  frame_cnt: int = 0, time_interval: int = 0, time_type: int = 0, version: int = 0) -> bytes:
    """An SDK 2 point-data packet of ``points_m`` (N, 3), with its CRC-32, as a sensor sends it."""
    data = encode_points(points_m, data_type)
    dots = len(np.asarray(points_m).reshape(-1, 3))
    tail = struct.pack("<Q", timestamp_ns) + data
    head = _HEADER.pack(version, HEADER_BYTES + len(data), time_interval, dots, udp_cnt & 0xFFFF, frame_cnt & 0xFF,
                        data_type, time_type, 0, bytes(11), zlib.crc32(tail), timestamp_ns)
    return head[:28] + tail


# --- frames at a fixed rate --------------------------------------------------------------------------


class RateAssembler:
    """Points gathered into windows of ``1/rate_hz`` s of their timestamps; a later window closes a frame.

    A packet a little late for its window (less than ``late_s``) joins the open frame; a timestamp that
    leaps back further, or forward by more than ``jump_s``, is a clock jump: the open frame is closed and
    the windows start again from the new time.
    """

    def __init__(self, rate_hz: float, stats: SourceStats, *, late_s: float = 0.5, jump_s: float = 2.0) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise SourceError(f"frame rate {rate_hz!r} Hz must be a positive number")
        self.period = 1.0 / rate_hz
        self.stats = stats
        self._late, self._jump = late_s, jump_s
        self._origin: float | None = None
        self._k = 0
        self._parts: list[np.ndarray] = []

    def add(self, t: float, points: np.ndarray) -> SensorFrame | None:
        frame = None
        if self._origin is None:
            self._origin, self._k = t, 0
        start = self._origin + self._k * self.period
        if t < start - self._late or t > start + self.period + self._jump:
            frame = self.flush()
            self.stats.clock_jumps += 1
            self._origin, self._k = t, 0
        else:
            k = math.floor((t - self._origin) / self.period + 1e-9)
            if k > self._k:
                frame = self.flush()
                self._k = k
        self._parts.append(points)
        return frame

    def flush(self) -> SensorFrame | None:
        if self._origin is None or not self._parts:
            return None
        pts = np.concatenate(self._parts)
        self._parts = []
        self.stats.frames += 1
        return SensorFrame(pts.astype(np.float32, copy=False), self._origin + self._k * self.period)


def _note(stats: SourceStats, why: str) -> None:
    stats.malformed += 1
    if len(stats.notes) < 8:
        stats.notes.append(why)


# --- live ------------------------------------------------------------------------------------------


class LivoxStreamSource:
    """A Livox SDK 2 sensor's point-data packets (from a socket, or a capture of one), framed at ``rate_hz``."""

    crc_trial = 16  # packets: if every one of the first this many fails the CRC, the sensor is trusted without it

    def __init__(self, name: str, packets: Iterable[UdpPacket], *, sensor_ip: str | None, rate_hz: float,
                 receiver: UdpReceiver | None = None) -> None:
        self.name = name
        self.live = receiver is not None
        self.rate_hz = rate_hz
        self.stats = SourceStats()
        self._packets = packets
        self._rx = receiver
        self._sensor_ip = sensor_ip
        self._crc_checked = True
        self._crc_fails = self._crc_seen = 0

    @property
    def address(self) -> tuple[str, int] | None:
        """Where a live source listens (host, port)."""
        return self._rx.address if self._rx else None

    def packets(self, stream: Iterable) -> Iterator[PointPacket]:
        for pkt in stream:
            if self._sensor_ip is not None and pkt.src != self._sensor_ip:
                continue
            self.stats.packets += 1
            try:
                dec = decode_packet(pkt.payload)
            except MalformedPacket as e:
                _note(self.stats, f"packet {self.stats.packets} from {pkt.src}: {e}")
                continue
            if dec is None:
                continue
            if self._crc_checked and not dec.crc_ok:
                self._crc_fails += 1
                if self._crc_seen == 0 and self._crc_fails >= self.crc_trial:
                    self._crc_checked = False
                    self.stats.notes.append(f"{self.name}: the first {self.crc_trial} packets all failed the CRC-32 "
                                            f"check; taking packets unchecked")
                else:
                    _note(self.stats, f"packet {self.stats.packets} from {pkt.src}: CRC-32 mismatch")
                    continue
            elif dec.crc_ok:
                self._crc_seen += 1
            yield dec

    def frames(self) -> Iterator[SensorFrame]:
        asm = RateAssembler(self.rate_hz, self.stats)
        for dec in self.packets(self._packets):
            frame = asm.add(dec.timestamp_ns * 1e-9, dec.points)
            if frame is not None:
                yield frame
        frame = asm.flush()
        if frame is not None:
            yield frame

    def close(self) -> None:
        if self._rx is not None:
            self._rx.close()


# --- .lvx2 files -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lvx2Device:
    lidar_sn: str
    hub_sn: str
    lidar_id: int
    lidar_type: int
    device_type: int  # 9 Mid-360, 10/15 HAP (see the SDK's LivoxLidarDeviceType)
    extrinsic_enabled: bool
    extrinsic: tuple[float, float, float, float, float, float]  # roll, pitch, yaw (deg), x, y, z (m)


@dataclass(frozen=True)
class Lvx2Package:
    lidar_id: int
    timestamp_ns: int
    data_type: int
    data: bytes
    udp_counter: int = 0
    frame_counter: int = 0
    timestamp_type: int = 0
    version: int = 0
    lidar_type: int = 8


def read_lvx2_header(f, path: str) -> tuple[int, list[Lvx2Device]]:
    head = f.read(_PUBLIC.size + _PRIVATE.size)
    if len(head) < _PUBLIC.size + _PRIVATE.size:
        raise SourceError(f"{path}: {len(head)} bytes, too short for the LVX2 headers")
    sig, va, vb, _vc, _vd, magic = _PUBLIC.unpack_from(head, 0)
    if not sig.startswith(LVX2_SIGNATURE) or magic != LVX2_MAGIC:
        raise SourceError(f"{path}: not a Livox recording (signature {sig.rstrip(bytes(1))!r}, magic 0x{magic:08x})")
    if va != 2:
        raise SourceError(f"{path}: LVX version {va}.{vb}; only LVX2 (version 2, Livox Viewer 2) is read")
    duration_ms, count = _PRIVATE.unpack_from(head, _PUBLIC.size)
    devices = []
    for i in range(count):
        raw = f.read(_DEVICE.size)
        if len(raw) < _DEVICE.size:
            raise SourceError(f"{path}: device block {i} of {count} is cut")
        lsn, hsn, lid, ltype, dtype, ext, *e = _DEVICE.unpack(raw)
        devices.append(Lvx2Device(lsn.rstrip(b"\0").decode(errors="replace"), hsn.rstrip(b"\0").decode(
            errors="replace"), lid, ltype, dtype, bool(ext), tuple(e)))
    return duration_ms, devices


def read_lvx2_packages(path: str | Path, stats: SourceStats | None = None) -> Iterator[Lvx2Package]:
    """Every package of an LVX2 file in order. A cut or inconsistent frame is counted and the rest read on."""
    stats = stats if stats is not None else SourceStats()
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as f:
        read_lvx2_header(f, str(path))
        pos = f.tell()
        while pos + _FRAME.size <= size:
            cur, nxt, _index = _FRAME.unpack(f.read(_FRAME.size))
            if cur != pos or nxt < cur + _FRAME.size or nxt > size:
                if nxt > size and cur == pos:
                    nxt = size  # the recording was cut in the middle of its last frame: read what is whole
                else:
                    _note(stats, f"frame header at {pos}: offsets {cur} -> {nxt} do not fit a {size}-byte file")
                    return
            body = f.read(nxt - cur - _FRAME.size)
            off = 0
            while off + _PACKAGE.size <= len(body):
                ver, lid, ltype, ttype, stamp, udp, dtype, length, fcnt, _ = _PACKAGE.unpack_from(body, off)
                off += _PACKAGE.size
                if off + length > len(body):
                    _note(stats, f"package at {cur + _FRAME.size + off}: {length} bytes run past its frame")
                    break
                stats.packets += 1
                yield Lvx2Package(lid, stamp, dtype, bytes(body[off:off + length]), udp, fcnt, ttype, ver, ltype)
                off += length
            pos = nxt
            f.seek(pos)


def write_lvx2(path: str | Path, devices: list[Lvx2Device], frames: Iterable[list[Lvx2Package]], *,
               frame_duration_ms: int = 50) -> None:
    """The writer twin of the reader: LVX2 headers, device blocks and frames of packages."""
    with Path(path).open("wb") as f:
        f.write(_PUBLIC.pack(LVX2_SIGNATURE.ljust(16, b"\0"), 2, 0, 0, 0, LVX2_MAGIC))
        f.write(_PRIVATE.pack(frame_duration_ms, len(devices)))
        for d in devices:
            f.write(_DEVICE.pack(d.lidar_sn.encode()[:16], d.hub_sn.encode()[:16], d.lidar_id, d.lidar_type,
                                 d.device_type, int(d.extrinsic_enabled), *d.extrinsic))
        for index, packages in enumerate(frames):
            body = b"".join(_PACKAGE.pack(p.version, p.lidar_id, p.lidar_type, p.timestamp_type, p.timestamp_ns,
                                          p.udp_counter, p.data_type, len(p.data), p.frame_counter, bytes(4)) + p.data
                            for p in packages)
            cur = f.tell()
            f.write(_FRAME.pack(cur, cur + _FRAME.size + len(body), index))
            f.write(body)


class Lvx2Source:
    """A Livox Viewer 2 recording, one device of it, framed at ``rate_hz``."""

    live = False

    def __init__(self, name: str, path: Path, *, device_index: int, rate_hz: float) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self.stats = SourceStats()
        self.path = path
        with path.open("rb") as f:
            self.frame_duration_ms, self.devices = read_lvx2_header(f, f"{name}")
        if not self.devices:
            raise SourceError(f"{name}: the recording lists no device")
        if not 0 <= device_index < len(self.devices):
            raise SourceError(f"{name}: device #{device_index} asked for, the file has {len(self.devices)} "
                              f"(#0..#{len(self.devices) - 1})")
        self.device = self.devices[device_index]

    def frames(self) -> Iterator[SensorFrame]:
        asm = RateAssembler(self.rate_hz, self.stats)
        for pkg in read_lvx2_packages(self.path, self.stats):
            if pkg.lidar_id != self.device.lidar_id or pkg.data_type == DATA_IMU:
                continue
            try:
                pts = points_from_data(pkg.data_type, pkg.data)
            except MalformedPacket as e:
                _note(self.stats, f"package {self.stats.packets}: {e}")
                continue
            frame = asm.add(pkg.timestamp_ns * 1e-9, pts)
            if frame is not None:
                yield frame
        frame = asm.flush()
        if frame is not None:
            yield frame

    def close(self) -> None:
        pass


def _split_rate(arg: str, name: str) -> tuple[str, float]:
    base, at, hz = arg.rpartition("@")
    if not at:
        return arg, DEFAULT_RATE_HZ
    try:
        rate = float(hz)
    except ValueError:
        raise SourceError(f"{name}: frame rate {hz!r} after '@' is not a number of Hz") from None
    if not (0 < rate <= 1000):
        raise SourceError(f"{name}: frame rate {rate:g} Hz is out of (0, 1000]")
    return base, rate


def open(arg: str, name: str, *, rate_hz: float | None = None):  # noqa: A001 - the registry's per-module name
    """``udp[:SENSOR_IP][:PORT][@HZ]`` (live), ``FILE.lvx2[#DEVICE][@HZ]`` or ``FILE.pcap[#PORT][@HZ]``."""
    arg, rate = _split_rate(arg, name)
    rate = rate_hz if rate_hz is not None else rate
    if arg == "udp" or arg.startswith("udp:"):
        sensor_ip, port = None, POINT_PORT
        for token in (t for t in arg[4:].split(":") if t):
            if token.isdigit():
                port = int(token)
                if port > 65535:
                    raise SourceError(f"{name}: port {port} is out of 0..65535")
            elif token.count(".") == 3 and all(p.isdigit() and int(p) < 256 for p in token.split(".")):
                sensor_ip = token
            else:
                raise SourceError(f"{name}: {token!r} is neither the sensor's IPv4 address nor a port")
        # a sensor on loopback (a test, a replayer) is only reachable there; a real one on any interface
        host = "127.0.0.1" if sensor_ip and sensor_ip.startswith("127.") else ""
        rx = UdpReceiver(host, port, what=name)
        return LivoxStreamSource(name, rx, sensor_ip=sensor_ip, rate_hz=rate, receiver=rx)
    path_text, _, dev = arg.partition("#")
    path = Path(path_text)
    if not path_text or not path.is_file():
        raise SourceError(f"{name}: no such recording {path_text!r} (give livox:FILE.lvx2 or livox:udp[:IP])")
    if path.suffix.lower() in (".pcap", ".pcapng"):
        if dev and not dev.isdigit():
            raise SourceError(f"{name}: port {dev!r} after '#' must be a number")
        return LivoxStreamSource(name, read_udp(path, port=int(dev or POINT_PORT)), sensor_ip=None, rate_hz=rate)
    if path.suffix.lower() == ".lvx":
        raise SourceError(f"{name}: .lvx (Livox Viewer 1) recordings are not read; record .lvx2 with Livox Viewer 2")
    if dev and not dev.isdigit():
        raise SourceError(f"{name}: device {dev!r} after '#' must be an index (0, 1, ...)")
    return Lvx2Source(name, path, device_index=int(dev or 0), rate_hz=rate)
