"""Velodyne spinning LiDARs (VLP-16, VLP-32C, HDL-32E): live UDP and pcap recordings, one frame a turn.

For docs/sensors.md: ``movin serve --source velodyne:udp`` listens for the sensor's data packets on
UDP port 2368 (the factory default; ``velodyne:udp:PORT`` or ``velodyne:udp:HOST:PORT`` for another),
on every interface, so set the host's address to the sensor's subnet (factory: sensor 192.168.1.201,
host 192.168.1.x). ``velodyne:take.pcap`` plays a Wireshark/tcpdump capture (libpcap or pcapng) of
the same stream (``velodyne:take.pcap#PORT`` when it was not sent to 2368). The model is read from each
packet's factory byte; one frame is one revolution (10 Hz at the factory 600 rpm), cut where the
azimuth wraps. No extra is needed: the decoder is numpy.

The 1206-byte data packet, as the VLP-16 / VLP-32C / HDL-32E user manuals lay it out (little-endian):
12 data blocks of 100 bytes (flag ``0xFFEE``, azimuth u16 in 0.01 degree, then 32 channel returns of
distance u16 (2 mm units; 4 mm on the VLP-32C) and reflectivity u8), then a u32 timestamp in
microseconds past the top of the hour, a return-mode byte (0x37 strongest, 0x38 last, 0x39 dual) and
a product-id byte (0x21 HDL-32E, 0x22 VLP-16, 0x28 VLP-32C). A VLP-16 block holds two firing sequences
of 16 lasers; the other two fire 32 channels a block. Each channel's azimuth is interpolated along
its firing time, as the manuals do. A distance of 0 is "no return" and gives no point.

Frames: the sensor frame of REP 103 (x forward, y left, z up, metres). Velodyne's own frame has y
forward and x right, azimuth clockwise from y: x = R cos(w) cos(a), y = -R cos(w) sin(a),
z = R sin(w) + h, where h is the laser's vertical offset: the VLP-16 manual tabulates it (11.2 mm for
the -15 degree laser ...); for the others it follows from the beams crossing at a focal point
f in front of the axis (Velodyne's envelope drawings: 28.83 mm HDL-32E, 42.4 mm VLP-32C), h = -f tan(w).
Timestamps: the packet clock (seconds past the hour, unwrapped across hours), the firing time of the
frame's first point.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.sources import SourceError
from sensors.base import SensorFrame, SourceStats
from sensors.pcap import PcapStats, UdpPacket, UdpReceiver, read_udp

DATA_PORT = 2368
PACKET_BYTES = 1206
BLOCKS = 12
CHANNELS = 32
BLOCK_FLAG = 0xEEFF  # bytes FF EE read as a little-endian u16
RETURN_MODES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}

_BLOCK = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("ret", [("distance", "<u2"), ("reflectivity", "u1")],
                                                               (CHANNELS,))])
assert _BLOCK.itemsize == 100


@dataclass(frozen=True)
class VelodyneModel:
    name: str
    product_id: int
    vertical_deg: tuple[float, ...]  # (L,) elevation of each laser id
    distance_unit_m: float
    block_period_us: float  # time from one block's first firing to the next block's
    azimuth_offset_deg: tuple[float, ...] = ()  # (L,) added to the azimuth, the VLP-32C's staggered lasers
    vertical_offset_m: tuple[float, ...] = ()  # (L,) added to z; () derives it from focal_distance_m
    focal_distance_m: float = 0.0  # the axis to the point in front of it where all beams cross

    def z_offsets(self) -> np.ndarray:
        """(L,) metres added to z: a beam leaves the axis ``focal_distance_m`` out, so it starts -f tan(w) high."""
        if self.vertical_offset_m:
            return np.asarray(self.vertical_offset_m, dtype=np.float64)
        return -self.focal_distance_m * np.tan(np.radians(np.asarray(self.vertical_deg, dtype=np.float64)))

    def channel_layout(self) -> tuple[np.ndarray, np.ndarray]:
        """(laser id, firing time within the block in us) of each of the 32 channels of a block."""
        c = np.arange(CHANNELS)
        if self.product_id == 0x22:  # VLP-16: two sequences of 16 firings, 2.304 us apart, 55.296 us a sequence
            return c % 16, (c // 16) * 55.296 + (c % 16) * 2.304
        if self.product_id == 0x28:  # VLP-32C: lasers fire in pairs, 2.304 us apart
            return c, (c // 2) * 2.304
        return c, c * 1.152  # HDL-32E: one laser every 1.152 us


VLP16 = VelodyneModel(
    "VLP-16", 0x22,
    (-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15),
    0.002, 110.592, focal_distance_m=0.04191,
    vertical_offset_m=tuple(v / 1000 for v in (11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1,
                                                5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2)))
HDL32E = VelodyneModel(
    "HDL-32E", 0x21,
    (-30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33, -25.33, -4.00, -24.00, -2.67, -22.67, -1.33,
     -21.33, 0.00, -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33, -14.67, 6.67, -13.33, 8.00, -12.00,
     9.33, -10.67, 10.67),
    0.002, 46.08, focal_distance_m=0.02883)
VLP32C = VelodyneModel(
    "VLP-32C", 0x28,
    (-25, -1, -1.667, -15.639, -11.31, 0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333, 1.333, 0.667,
     -4, -4.667, 1.667, 1, -3.667, -3.333, 3.333, 2.333, -2.667, -3, 7, 4.667, -2.333, -2, 15, 10.333, -1.333),
    0.004, 55.296, focal_distance_m=0.0424,
    azimuth_offset_deg=(1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4,
                        1.4, -4.2, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4))
MODELS = {m.product_id: m for m in (VLP16, HDL32E, VLP32C)}


class MalformedPacket(ValueError):
    """A packet that is not a Velodyne data packet; the message says what was wrong."""


@dataclass(frozen=True)
class DecodedPacket:
    points: np.ndarray  # (M, 3) float32, REP 103 sensor frame, metres, in firing order
    azimuth_deg: np.ndarray  # (M,) float32 in [0, 360), the rotor's interpolated azimuth at each point's firing
    timestamp_us: int  # microseconds past the hour, the first firing of the first block
    offset_us: np.ndarray  # (M,) float32, each point's firing time after ``timestamp_us``
    model: VelodyneModel
    return_mode: str


def decode_packet(payload: bytes) -> DecodedPacket:
    """One 1206-byte data packet -> its points (returns of distance 0 dropped)."""
    if len(payload) != PACKET_BYTES:
        raise MalformedPacket(f"{len(payload)} bytes, a data packet has {PACKET_BYTES}")
    blocks = np.frombuffer(payload, dtype=_BLOCK, count=BLOCKS)
    if np.any(blocks["flag"] != BLOCK_FLAG):
        bad = int(np.argmax(blocks["flag"] != BLOCK_FLAG))
        raise MalformedPacket(f"block {bad} flag 0x{int(blocks['flag'][bad]):04x}, expected bytes ff ee")
    az = blocks["azimuth"].astype(np.float64) / 100.0  # (12,) degrees
    if np.any(az >= 360.0):
        raise MalformedPacket(f"azimuth {az.max():.2f} degrees is out of [0, 360)")
    mode, product = payload[1204], payload[1205]
    model = MODELS.get(product)
    if model is None:
        raise MalformedPacket(f"product id 0x{product:02x} is not a supported model "
                              f"({', '.join(f'0x{k:02x} {m.name}' for k, m in MODELS.items())})")
    if mode not in RETURN_MODES:
        raise MalformedPacket(f"return mode 0x{mode:02x} is not one of {sorted(RETURN_MODES)}")
    timestamp_us = int.from_bytes(payload[1200:1204], "little")

    # the rotation between consecutive blocks; dual-return packets repeat each azimuth twice
    steps = (az[1:] - az[:-1]) % 360.0  # (11,)
    moving = steps[(steps > 0) & (steps < 5.0)]
    gap = float(np.median(moving)) if len(moving) else 0.0
    laser, t_us = model.channel_layout()  # (32,), (32,)
    fire_az = (az[:, None] + gap * t_us[None, :] / model.block_period_us) % 360.0  # (12, 32) rotor at each firing
    c_az = fire_az
    if model.azimuth_offset_deg:
        c_az = c_az + np.asarray(model.azimuth_offset_deg)[laser][None, :]
    r = blocks["ret"]["distance"].astype(np.float64) * model.distance_unit_m  # (12, 32)
    w = np.radians(np.asarray(model.vertical_deg, dtype=np.float64))[laser]  # (32,)
    a = np.radians(c_az)
    xy = r * np.cos(w)[None, :]
    z = r * np.sin(w)[None, :]
    z = z + model.z_offsets()[laser][None, :]
    pts = np.stack([xy * np.cos(a), -xy * np.sin(a), z], axis=-1)  # (12, 32, 3)
    keep = r > 0
    firing = np.arange(BLOCKS) // (2 if mode == 0x39 else 1)  # (12,) dual return: two blocks a firing
    offset = firing[:, None] * model.block_period_us + t_us[None, :]  # (12, 32)
    return DecodedPacket(pts[keep].astype(np.float32), fire_az[keep].astype(np.float32), timestamp_us,
                         offset[keep].astype(np.float32), model, RETURN_MODES[mode])


def encode_packet(model: VelodyneModel, azimuth_deg: np.ndarray, distance_m: np.ndarray, *,
                  reflectivity: np.ndarray | None = None, timestamp_us: int = 0, return_mode: int = 0x37) -> bytes:
    """The writer twin of ``decode_packet``: block azimuths (12,) degrees and channel distances (12, 32) m."""
    azimuth_deg = np.asarray(azimuth_deg, dtype=np.float64)
    distance_m = np.asarray(distance_m, dtype=np.float64)
    if azimuth_deg.shape != (BLOCKS,) or distance_m.shape != (BLOCKS, CHANNELS):
        raise ValueError(f"azimuth_deg {azimuth_deg.shape} must be ({BLOCKS},), distance_m {distance_m.shape} "
                         f"({BLOCKS}, {CHANNELS})")
    blocks = np.zeros(BLOCKS, dtype=_BLOCK)
    blocks["flag"] = BLOCK_FLAG
    blocks["azimuth"] = np.round(azimuth_deg % 360.0 * 100.0).astype(np.uint16) % 36000
    blocks["ret"]["distance"] = np.clip(np.round(distance_m / model.distance_unit_m), 0, 65535).astype(np.uint16)
    if reflectivity is not None:
        blocks["ret"]["reflectivity"] = np.asarray(reflectivity, dtype=np.uint8)
    tail = (timestamp_us % (1 << 32)).to_bytes(4, "little") + bytes([return_mode, model.product_id])
    return blocks.tobytes() + tail


class _HourClock:
    """The packet clock counts microseconds past the hour: unwrap it into seconds that keep rising."""

    def __init__(self) -> None:
        self._last: int | None = None
        self._hours = 0

    def __call__(self, us: int) -> float:
        if self._last is not None and us < self._last - 1_800_000_000:
            self._hours += 1
        self._last = us
        return self._hours * 3600.0 + us * 1e-6


class VelodyneSource:
    """Frames of one revolution each from a stream of Velodyne data packets (a capture or a socket)."""

    min_partial_deg = 350.0  # a first or last part-turn (the take began or ended mid-revolution) is kept past this

    def __init__(self, name: str, packets: Iterable[UdpPacket], *, live: bool, receiver: UdpReceiver | None = None,
                 pcap_stats: PcapStats | None = None) -> None:
        self.name = name
        self.live = live
        self.rate_hz = 10.0
        self.stats = SourceStats()
        self.model: VelodyneModel | None = None
        self._packets = packets
        self._receiver = receiver
        self._pcap_stats = pcap_stats

    @property
    def address(self) -> tuple[str, int] | None:
        """Where a live source listens (host, port)."""
        return self._receiver.address if self._receiver else None

    def _malformed(self, why: str) -> None:
        self.stats.malformed += 1
        if len(self.stats.notes) < 8:
            self.stats.notes.append(why)

    def frames(self) -> Iterator[SensorFrame]:
        clock = _HourClock()
        parts: list[np.ndarray] = []
        first_az = last_az = None
        began_at_wrap = False
        t0 = None

        def finish(complete: bool) -> SensorFrame | None:
            span = (last_az - first_az) if first_az is not None else 0.0
            if not parts or not (complete or span >= self.min_partial_deg):
                if parts:
                    self.stats.dropped += 1
                return None
            self.stats.frames += 1
            return SensorFrame(np.concatenate(parts).astype(np.float32, copy=False), t0)

        try:
            for pkt in self._packets:
                self.stats.packets += 1
                try:
                    dec = decode_packet(pkt.payload)
                except MalformedPacket as e:
                    self._malformed(f"packet {self.stats.packets}: {e}")
                    continue
                self.model = dec.model
                t = clock(dec.timestamp_us)
                az = dec.azimuth_deg
                # a wrap is a drop of more than half a turn between consecutive points (this packet's or the last)
                prev = np.concatenate([[last_az if last_az is not None else az[0] if len(az) else 0.0], az[:-1]])
                cuts = np.flatnonzero(az < prev - 180.0)
                start = 0
                for cut in [*cuts.tolist(), None]:
                    piece, paz = dec.points[start:cut], az[start:cut]
                    if len(piece):
                        if first_az is None:
                            first_az, t0 = float(paz[0]), t + float(dec.offset_us[start]) * 1e-6
                        parts.append(piece)
                        last_az = float(paz[-1])
                    if cut is not None:
                        frame = finish(began_at_wrap)
                        if frame is not None:
                            yield frame
                        parts, first_az, began_at_wrap, t0 = [], None, True, None
                        start = cut
            frame = finish(False)
            if frame is not None:
                yield frame
        finally:
            if self._pcap_stats is not None:
                self.stats.malformed += self._pcap_stats.malformed
                self.stats.notes.extend((self._pcap_stats.notes or [])[:4])

    def close(self) -> None:
        if self._receiver is not None:
            self._receiver.close()


def _parse_port(text: str, what: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise SourceError(f"{what}: port {text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise SourceError(f"{what}: port {port} is out of 0..65535")
    return port


def open(arg: str, name: str) -> VelodyneSource:  # noqa: A001 - the scheme registry calls each module's open
    """``udp``, ``udp:PORT``, ``udp:HOST:PORT`` (live) or ``FILE.pcap[#PORT]`` (a capture)."""
    if arg == "udp" or arg.startswith("udp:"):
        rest = arg[4:]
        host, _, port_text = rest.rpartition(":") if ":" in rest else ("", "", rest)
        port = _parse_port(port_text, name) if port_text else DATA_PORT
        receiver = UdpReceiver(host, port, what=name)
        return VelodyneSource(name, receiver, live=True, receiver=receiver)
    path, _, port_text = arg.partition("#")
    port = _parse_port(port_text, name) if port_text else DATA_PORT
    if not path:
        raise SourceError(f"{name}: give a capture file (velodyne:FILE.pcap) or velodyne:udp[:PORT]")
    if not Path(path).is_file():
        raise SourceError(f"{name}: no such capture file {path!r}")
    stats = PcapStats()
    return VelodyneSource(name, read_udp(path, port=port, stats=stats), live=False, pcap_stats=stats)

