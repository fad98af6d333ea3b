"""Ouster OS0 / OS1 / OS2 / OSDome: a live sensor or a recording (pcap with its metadata JSON, or OSF).

For docs/sensors.md: ``movin serve --source ouster:os-122201000999.local`` (or the sensor's IP)
connects to the sensor through Ouster's own SDK, which sets it up to stream to this host (lidar
data on UDP 7502, the factory default) and assembles one frame a revolution (10 or 20 Hz, the
sensor's ``lidar_mode``). ``ouster:take.pcap`` plays a recording made by Ouster Studio or
``ouster-cli source HOST save take.pcap``, with its metadata JSON beside it (``take.json``; or name
it: ``ouster:take.pcap#meta.json``); ``ouster:take.osf`` plays an OSF file. The live sensor and OSF
need the ``ouster`` extra (``pip install -e ".[ouster]"``: the ``ouster-sdk`` package); a pcap
recorded in the LEGACY lidar profile (the factory default before firmware 3.0) is also read without
it, by the numpy decoder below. Points come out in Ouster's sensor frame, which is REP 103 (x
forward, away from the connector; y left; z up), in metres; timestamps are the sensor's clock (the
first valid column of each frame).

The LEGACY lidar packet (Ouster firmware user manual, "Lidar Data Format", little-endian): no packet
header; ``columns_per_packet`` (16) column blocks, each a 16-byte header (timestamp u64 ns,
measurement id u16, frame id u16, encoder count u32), ``pixels_per_column`` pixels of 12 bytes
(range u32 in mm, of which the low 20 bits count; reflectivity u16, signal u16, near-IR u16, 2
reserved bytes) and a u32 status (0xFFFFFFFF valid). The ray of pixel (row i, column m), from the
sensor metadata as the manual gives it: encoder angle te = 2 pi (1 - m / columns_per_frame), beam
azimuth ta = -2 pi beam_azimuth_angles[i] / 360, altitude phi = 2 pi beam_altitude_angles[i] / 360;
the point (r - n) (cos(te + ta) cos(phi), sin(te + ta) cos(phi), sin(phi)) + (n cos te, n sin te, dz)
in the lidar frame (n, dz: the beam-to-lidar offset), then ``lidar_to_sensor_transform`` (mm).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from formats.sources import MissingExtra, SourceError
from sensors.base import SensorFrame, SourceStats
from sensors.pcap import PcapStats, read_udp

LIDAR_PORT = 7502
EXTRA = "ouster"
SDK_MODULE = "ouster-sdk"
MIN_FRAME_FILL = 0.9  # a frame missing more than this share of its columns (a lost packet's worth is fine) is dropped


@dataclass(frozen=True)
class OusterMetadata:
    """What the LEGACY decoder needs from a sensor metadata JSON (any firmware's layout)."""

    pixels_per_column: int  # H
    columns_per_packet: int
    columns_per_frame: int  # W
    column_window: tuple[int, int]  # first, last column the sensor sends (inclusive; may wrap)
    profile: str
    altitude_deg: np.ndarray  # (H,)
    azimuth_deg: np.ndarray  # (H,)
    beam_to_lidar: np.ndarray  # (4, 4), mm
    lidar_to_sensor: np.ndarray  # (4, 4), mm
    lidar_port: int
    fps: float

    @property
    def packet_bytes(self) -> int:
        return self.columns_per_packet * (16 + 12 * self.pixels_per_column + 4)

    @property
    def window_columns(self) -> int:
        a, b = self.column_window
        return (b - a) % self.columns_per_frame + 1


def _mat(values, what: str) -> np.ndarray:
    m = np.asarray(values, dtype=np.float64)
    if m.size != 16:
        raise SourceError(f"metadata {what} has {m.size} values, a 4x4 transform has 16")
    return m.reshape(4, 4)


def parse_metadata(text: str, what: str = "metadata") -> OusterMetadata:
    """A sensor metadata JSON, nested (firmware 2.4+ / SDK) or flat (older firmware)."""
    try:
        j = json.loads(text)
    except json.JSONDecodeError as e:
        raise SourceError(f"{what}: not JSON ({e})") from None
    if not isinstance(j, dict):
        raise SourceError(f"{what}: a metadata JSON is an object")
    beams = j.get("beam_intrinsics", j)
    fmt = j.get("lidar_data_format", j.get("data_format", {}))
    cfg = j.get("config_params", {})
    try:
        altitude = np.asarray(beams["beam_altitude_angles"], dtype=np.float64)
        azimuth = np.asarray(beams["beam_azimuth_angles"], dtype=np.float64)
    except KeyError as e:
        raise SourceError(f"{what}: no {e.args[0]} (is this an Ouster sensor metadata JSON?)") from None
    h = int(fmt.get("pixels_per_column", len(altitude)))
    mode = str(cfg.get("lidar_mode", j.get("lidar_mode", "1024x10")))
    try:
        mode_w, mode_hz = (int(x) for x in mode.split("x"))
    except ValueError:
        raise SourceError(f"{what}: lidar_mode {mode!r} is not WIDTHxHZ") from None
    w = int(fmt.get("columns_per_frame", mode_w))
    if len(altitude) != h or len(azimuth) != h:
        raise SourceError(f"{what}: {len(altitude)} altitude / {len(azimuth)} azimuth angles for {h} rows")
    if "beam_to_lidar_transform" in beams:
        b2l = _mat(beams["beam_to_lidar_transform"], "beam_to_lidar_transform")
    else:
        b2l = np.eye(4)
        b2l[0, 3] = float(beams.get("lidar_origin_to_beam_origin_mm", 0.0))
    l2s = _mat(j.get("lidar_intrinsics", j).get("lidar_to_sensor_transform", np.eye(4).ravel()),
               "lidar_to_sensor_transform")
    window = tuple(int(x) for x in fmt.get("column_window", (0, w - 1)))
    profile = str(fmt.get("udp_profile_lidar", cfg.get("udp_profile_lidar", "LEGACY")))
    return OusterMetadata(h, int(fmt.get("columns_per_packet", 16)), w, window, profile, altitude, azimuth, b2l,
                          l2s, int(cfg.get("udp_port_lidar", j.get("udp_port_lidar", LIDAR_PORT)) or LIDAR_PORT),
                          float(fmt.get("fps", mode_hz)))


def xyz_lut(meta: OusterMetadata) -> tuple[np.ndarray, np.ndarray]:
    """(direction, offset), each (H, W, 3): a pixel's point is ``direction * range_m + offset``, sensor frame."""
    h, w = meta.pixels_per_column, meta.columns_per_frame
    te = 2 * np.pi * (1.0 - np.arange(w) / w)[None, :]  # (1, W) encoder angle of each column
    ta = -2 * np.pi * meta.azimuth_deg[:, None] / 360.0  # (H, 1)
    phi = 2 * np.pi * meta.altitude_deg[:, None] / 360.0  # (H, 1)
    d = np.stack(np.broadcast_arrays(np.cos(te + ta) * np.cos(phi), np.sin(te + ta) * np.cos(phi), np.sin(phi)),
                 axis=-1)  # (H, W, 3) unit rays, lidar frame
    n_x, n_z = meta.beam_to_lidar[0, 3], meta.beam_to_lidar[2, 3]
    n = np.hypot(n_x, n_z)  # mm from the lidar origin to the beam origin, along the ray
    off = np.stack(np.broadcast_arrays(n_x * np.cos(te) - d[..., 0] * n, n_x * np.sin(te) - d[..., 1] * n,
                                       n_z - d[..., 2] * n), axis=-1)  # (H, W, 3) mm
    rot, trans = meta.lidar_to_sensor[:3, :3], meta.lidar_to_sensor[:3, 3]
    direction = d @ rot.T
    offset = (off @ rot.T + trans) * 1e-3
    assert direction.shape == (h, w, 3)
    return direction, offset


def _column_dtype(h: int) -> np.dtype:
    return np.dtype([("timestamp", "<u8"), ("measurement_id", "<u2"), ("frame_id", "<u2"), ("encoder", "<u4"),
                     ("px", [("range", "<u4"), ("reflectivity", "<u2"), ("signal", "<u2"), ("nir", "<u2"),
                             ("reserved", "<u2")], (h,)), ("status", "<u4")])


class MalformedPacket(ValueError):
    """A packet that does not fit the metadata's LEGACY layout; the message says what was wrong."""


def decode_legacy(payload: bytes, meta: OusterMetadata) -> np.ndarray:
    """One LEGACY lidar packet -> its column blocks, a structured array (columns_per_packet,)."""
    if len(payload) != meta.packet_bytes:
        raise MalformedPacket(f"{len(payload)} bytes, a LEGACY packet of {meta.columns_per_packet} columns x "
                              f"{meta.pixels_per_column} pixels has {meta.packet_bytes}")
    cols = np.frombuffer(payload, dtype=_column_dtype(meta.pixels_per_column), count=meta.columns_per_packet)
    if np.any(cols["measurement_id"] >= meta.columns_per_frame):
        raise MalformedPacket(f"measurement id {int(cols['measurement_id'].max())} past the "
                              f"{meta.columns_per_frame} columns of a frame")
    return cols


def encode_legacy(meta: OusterMetadata, *, frame_id: int, first_column: int, range_mm: np.ndarray,
                  timestamp_ns: np.ndarray | int, valid: np.ndarray | bool = True) -> bytes:
    """The writer twin of ``decode_legacy``: one packet of columns from ``first_column``, range_mm (H, C)."""
    c, h = meta.columns_per_packet, meta.pixels_per_column
    cols = np.zeros(c, dtype=_column_dtype(h))
    m = first_column + np.arange(c)
    cols["measurement_id"] = m
    cols["frame_id"] = frame_id & 0xFFFF
    cols["timestamp"] = np.broadcast_to(np.asarray(timestamp_ns, dtype=np.uint64), (c,))
    cols["encoder"] = m * (90112 // meta.columns_per_frame)
    cols["px"]["range"] = np.asarray(range_mm, dtype=np.uint32).T  # (C, H)
    cols["status"] = np.where(np.broadcast_to(valid, (c,)), 0xFFFFFFFF, 0)
    return cols.tobytes()


class LegacyPcapSource:
    """A pcap of LEGACY lidar packets decoded with numpy from the sensor's metadata JSON."""

    live = False

    def __init__(self, name: str, pcap_path: Path, meta: OusterMetadata) -> None:
        self.name = name
        self.meta = meta
        self.rate_hz = meta.fps
        self.stats = SourceStats()
        self._path = pcap_path
        self._direction, self._offset = xyz_lut(meta)

    def _malformed(self, why: str) -> None:
        self.stats.malformed += 1
        if len(self.stats.notes) < 8:
            self.stats.notes.append(why)

    def _frame(self, rng: np.ndarray, seen: np.ndarray, stamp: int | None) -> SensorFrame | None:
        if stamp is None:
            return None
        if seen.sum() < MIN_FRAME_FILL * self.meta.window_columns:
            self.stats.dropped += 1
            return None
        r = (rng & 0xFFFFF).astype(np.float64) * 1e-3  # (H, W) metres
        keep = (r > 0) & seen[None, :]
        pts = self._direction[keep] * r[keep][:, None] + self._offset[keep]
        self.stats.frames += 1
        return SensorFrame(pts.astype(np.float32), stamp * 1e-9)

    def frames(self) -> Iterator[SensorFrame]:
        h, w = self.meta.pixels_per_column, self.meta.columns_per_frame
        pstats = PcapStats()
        rng = np.zeros((h, w), np.uint32)
        seen = np.zeros(w, bool)
        frame_id, stamp = None, None
        for pkt in read_udp(self._path, port=self.meta.lidar_port, stats=pstats):
            self.stats.packets += 1
            try:
                cols = decode_legacy(pkt.payload, self.meta)
            except MalformedPacket as e:
                self._malformed(f"packet {self.stats.packets}: {e}")
                continue
            valid = cols["status"] & 1 == 1
            if not valid.any():
                continue
            fid = int(cols["frame_id"][valid][0])
            if fid != frame_id:
                frame = self._frame(rng, seen, stamp)
                if frame is not None:
                    yield frame
                rng[:] = 0
                seen[:] = False
                frame_id, stamp = fid, int(cols["timestamp"][valid][0])
            m = cols["measurement_id"][valid]
            rng[:, m] = cols["px"]["range"][valid].T
            seen[m] = True
        frame = self._frame(rng, seen, stamp)
        if frame is not None:
            yield frame
        self.stats.malformed += pstats.malformed
        self.stats.notes.extend((pstats.notes or [])[:4])

    def close(self) -> None:
        pass


class SdkSource:
    """Any Ouster source the vendor's SDK opens (a sensor, a pcap with metadata, an OSF file)."""

    def __init__(self, name: str, url: str, *, live: bool, meta: str | None = None) -> None:
        try:
            import ouster.sdk as sdk
            from ouster.sdk import core
        except ImportError:
            raise MissingExtra(name, SDK_MODULE, EXTRA) from None
        self.name = name
        self.live = live
        self.stats = SourceStats()
        kwargs = {"meta": [meta]} if meta else {}
        try:
            self._src = sdk.open_source(url, sensor_idx=0, **kwargs)
        except Exception as e:  # the SDK raises its own and RuntimeError types: name them with the source
            raise SourceError(f"{name}: ouster-sdk could not open {url!r}: {e}") from e
        infos = getattr(self._src, "sensor_info", None)  # SDK 1.x: a list, one per sensor
        info = infos[0] if infos else self._src.metadata  # SDK 0.x: the one sensor's
        self.rate_hz = float(getattr(info.format, "fps", 0) or 10)
        self._lut = core.XYZLut(info)
        self._frame_type = getattr(core, "LidarFrame", None) or core.LidarScan  # 1.x renamed LidarScan
        self._core = core
        self._closed = False

    def frames(self) -> Iterator[SensorFrame]:
        core = self._core
        for scan in self._src:
            if self._closed:
                return
            if not isinstance(scan, self._frame_type):  # a FrameSet (or list), one per sensor: sensor_idx=0 keeps ours
                scan = scan[0] if len(scan) else None
            if scan is None:
                continue
            self.stats.packets += 1  # here: scans the SDK assembled
            try:
                rng = scan.field(core.ChanField.RANGE)
                xyz = self._lut(rng)  # (H, W, 3) metres, sensor frame
            except Exception as e:  # a scan the SDK itself cannot turn into points: count it, go on
                self.stats.malformed += 1
                if len(self.stats.notes) < 8:
                    self.stats.notes.append(f"scan {self.stats.packets}: {e}")
                continue
            pts = xyz[rng > 0].reshape(-1, 3)
            ts = scan.timestamp[scan.status & 1 == 1] if hasattr(scan, "status") else scan.timestamp
            self.stats.frames += 1
            yield SensorFrame(pts.astype(np.float32), float(ts[0]) * 1e-9 if len(ts) else 0.0)

    def close(self) -> None:
        self._closed = True
        close = getattr(self._src, "close", None)
        if close is not None:
            close()


def sdk_available() -> bool:
    try:
        import ouster.sdk  # noqa: F401
    except ImportError:
        return False
    return True


def open(arg: str, name: str, *, prefer_sdk: bool = True):  # noqa: A001 - the registry calls each module's open
    """``HOST`` (live, SDK), ``FILE.pcap[#META.json]`` (SDK, or numpy for LEGACY), ``FILE.osf`` (SDK).

    ``prefer_sdk=False`` reads a LEGACY pcap with the numpy decoder even where the SDK is installed.
    """
    path_text, _, meta_text = arg.partition("#")
    if not path_text:
        raise SourceError(f"{name}: give the sensor's hostname, or a recording (ouster:FILE.pcap, ouster:FILE.osf)")
    path = Path(path_text)
    suffix = path.suffix.lower()
    if suffix not in (".pcap", ".pcapng", ".osf"):
        if meta_text:
            raise SourceError(f"{name}: '#META' only goes with a pcap recording")
        return SdkSource(name, path_text, live=True)
    if not path.is_file():
        raise SourceError(f"{name}: no such recording {path_text!r}")
    if suffix == ".osf":
        return SdkSource(name, path_text, live=False)
    meta_path = Path(meta_text) if meta_text else path.with_suffix(".json")
    if not meta_path.is_file():
        raise SourceError(f"{name}: a pcap needs the sensor's metadata JSON; {str(meta_path)!r} is missing "
                          f"(give it as ouster:{path_text}#META.json)")
    meta = parse_metadata(meta_path.read_text(), str(meta_path))
    if (prefer_sdk or meta.profile != "LEGACY") and sdk_available():
        return SdkSource(name, path_text, live=False, meta=str(meta_path))
    if meta.profile != "LEGACY":
        raise MissingExtra(f"{name} (lidar profile {meta.profile}; without the SDK only LEGACY is read)",
                           SDK_MODULE, EXTRA)
    return LegacyPcapSource(name, path, meta)
