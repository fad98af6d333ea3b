"""sensors.ouster: LEGACY lidar packets written by Ouster's own SDK (a committed fixture, see
fixtures/ouster/make_fixture.py) decode with numpy to the points the SDK's XYZLut gives; packets from
the manual's layout decode to the manual's formula; bad packets and missing pieces are named."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from formats.sources import MissingExtra, SourceError
from sensors import ouster
from sensors.ouster import LegacyPcapSource, decode_legacy, encode_legacy, parse_metadata
from sensors.pcap import write_pcap

FIX = Path(__file__).parent / "fixtures" / "ouster"
SDK = ouster.sdk_available()
needs_sdk = pytest.mark.skipif(not SDK, reason="SKIPPED: needs ouster-sdk (pip install -e '.[ouster]')")
no_sdk = pytest.mark.skipif(SDK, reason="SKIPPED: checks the message given when ouster-sdk is absent")


@pytest.fixture(scope="module")
def sdk_points():
    return np.load(FIX / "legacy_xyz.npz")


@pytest.fixture(scope="module")
def meta():
    return parse_metadata((FIX / "legacy.json").read_text())


def test_sdk_written_pcap_decodes_to_the_sdk_points(sdk_points):
    src = ouster.open(str(FIX / "legacy.pcap"), "ouster:legacy.pcap", prefer_sdk=False)
    assert isinstance(src, LegacyPcapSource) and not src.live and src.rate_hz == 10.0
    frames = list(src.frames())
    assert len(frames) == 2 and src.stats.malformed == 0 and src.stats.packets == 4
    for k, f in enumerate(frames):
        want = sdk_points["xyz"][k][sdk_points["range_mm"][k] > 0]  # (N, 3) row-major, as the decoder gives
        assert f.points.shape == want.shape and f.points.dtype == np.float32
        np.testing.assert_allclose(f.points, want, atol=1e-5)
        assert f.timestamp == pytest.approx(1_700_000_000.0 + 0.1 * k)


@needs_sdk
def test_sdk_source_reads_the_same_pcap(sdk_points):
    src = ouster.open(str(FIX / "legacy.pcap"), "ouster:legacy.pcap")
    assert type(src).__name__ == "SdkSource"
    frames = list(src.frames())
    assert len(frames) == 2
    for k, f in enumerate(frames):
        np.testing.assert_allclose(f.points, sdk_points["xyz"][k][sdk_points["range_mm"][k] > 0], atol=1e-5)


def naive_point(meta, row, col, range_mm):
    """The user manual's formula for one pixel, written out: lidar frame, then lidar_to_sensor (mm -> m)."""
    w = meta.columns_per_frame
    te = 2 * math.pi * (1 - col / w)
    ta = -2 * math.pi * meta.azimuth_deg[row] / 360
    phi = 2 * math.pi * meta.altitude_deg[row] / 360
    n = meta.beam_to_lidar[0, 3]
    x = (range_mm - n) * math.cos(te + ta) * math.cos(phi) + n * math.cos(te)
    y = (range_mm - n) * math.sin(te + ta) * math.cos(phi) + n * math.sin(te)
    z = (range_mm - n) * math.sin(phi)
    return (meta.lidar_to_sensor @ np.array([x, y, z, 1.0]))[:3] / 1000.0


def frame_packets(meta, fid, rng, ts0, columns=None):
    """The packets of one frame over the column window; returns (packets, (H, W) ranges in mm)."""
    h, w, c = meta.pixels_per_column, meta.columns_per_frame, meta.columns_per_packet
    ranges = np.zeros((h, w), np.uint32)
    packets = []
    for first in range(0, columns or meta.window_columns, c):
        r = rng.integers(300, 80000, (h, c)).astype(np.uint32)
        r[rng.random((h, c)) < 0.1] = 0
        ranges[:, first:first + c] = r
        packets.append(encode_legacy(meta, frame_id=fid, first_column=first, range_mm=r,
                                     timestamp_ns=ts0 + (first + np.arange(c)) * 195_312))
    return packets, ranges


def test_manual_layout_decodes_to_the_manual_formula(tmp_path, meta):
    rng = np.random.default_rng(1)
    packets, ranges = frame_packets(meta, 7, rng, 5_000_000_000)
    more, _ = frame_packets(meta, 8, rng, 5_100_000_000)
    path = tmp_path / "own.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(packets + more)], dst_port=7502)
    f0 = next(iter(LegacyPcapSource("ouster:own.pcap", path, meta).frames()))
    rows, cols = np.nonzero(ranges)
    want = np.array([naive_point(meta, r, c, ranges[r, c]) for r, c in zip(rows, cols)])
    np.testing.assert_allclose(f0.points, want, atol=1e-5)
    assert f0.timestamp == pytest.approx(5.0)


def test_a_pixel_by_hand(meta):
    # row 0 of the design OS-1-64 (every 4th beam kept): altitude and azimuth from the metadata; column 0
    # looks along the lidar frame's +x, which lidar_to_sensor turns to the sensor's -x (the connector side)
    cols = decode_legacy(encode_legacy(meta, frame_id=0, first_column=0, range_mm=np.full((16, 16), 10_000),
                                       timestamp_ns=0), meta)
    assert cols["measurement_id"].tolist() == list(range(16)) and np.all(cols["status"] == 0xFFFFFFFF)
    p = naive_point(meta, 0, 0, 10_000)
    phi = math.radians(meta.altitude_deg[0])
    assert p[2] == pytest.approx((10_000 - meta.beam_to_lidar[0, 3]) * math.sin(phi) / 1000 + 0.03618)
    assert p[0] < -9.0


def test_malformed_and_partial_frames_are_counted(tmp_path, meta):
    rng = np.random.default_rng(2)
    p0, _ = frame_packets(meta, 1, rng, 0, columns=16)  # half the window: a partial first frame
    p1, r1 = frame_packets(meta, 2, rng, 100_000_000)
    p2, r2 = frame_packets(meta, 3, rng, 200_000_000)
    bad_id = bytearray(p2[0])
    bad_id[8:10] = (600).to_bytes(2, "little")  # measurement id past the 512 columns
    stream = p0 + p1 + [p1[0][:1000], bytes(bad_id)] + p2
    path = tmp_path / "bad.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(stream)], dst_port=7502)
    write_pcap(tmp_path / "imu.pcap", [(0.5, bytes(48))], dst_port=7503)  # IMU packets: another port, passed over
    src = LegacyPcapSource("ouster:bad.pcap", path, meta)
    frames = list(src.frames())
    assert src.stats.malformed == 2 and src.stats.dropped == 1
    assert any("1000 bytes" in n for n in src.stats.notes) and any("measurement id 600" in n for n in src.stats.notes)
    assert [len(f.points) for f in frames] == [int((r1 > 0).sum()), int((r2 > 0).sum())]


def test_flat_metadata_of_older_firmware(meta):
    j = json.loads((FIX / "legacy.json").read_text())
    flat = {**j["beam_intrinsics"], **j["lidar_intrinsics"], "data_format": j["lidar_data_format"],
            "lidar_mode": "512x10"}
    del flat["beam_to_lidar_transform"]  # older firmware gives only lidar_origin_to_beam_origin_mm
    old = parse_metadata(json.dumps(flat))
    a, b = ouster.xyz_lut(meta), ouster.xyz_lut(old)
    np.testing.assert_allclose(a[0], b[0])
    np.testing.assert_allclose(a[1], b[1])
    with pytest.raises(SourceError, match="no beam_altitude_angles"):
        parse_metadata(json.dumps({"lidar_mode": "1024x10"}))
    with pytest.raises(SourceError, match="not JSON"):
        parse_metadata("{")


def test_missing_metadata_is_named(tmp_path):
    pcap = tmp_path / "take.pcap"
    write_pcap(pcap, [(0.0, b"x")], dst_port=7502)
    with pytest.raises(SourceError, match="take.json"):
        ouster.open(str(pcap), "ouster:take.pcap")
    with pytest.raises(SourceError, match="no such recording"):
        ouster.open(str(tmp_path / "none.pcap"), "ouster:none.pcap")


@no_sdk
def test_without_the_sdk_the_extra_is_named(tmp_path):
    with pytest.raises(MissingExtra, match=r"pip install -e \"\.\[ouster\]\""):
        ouster.open("os-122201000999.local", "ouster:os-122201000999.local")
    osf = tmp_path / "take.osf"
    osf.write_bytes(b"\0" * 64)
    with pytest.raises(MissingExtra, match="ouster-sdk"):
        ouster.open(str(osf), "ouster:take.osf")
    j = json.loads((FIX / "legacy.json").read_text())
    j["lidar_data_format"]["udp_profile_lidar"] = "RNG19_RFL8_SIG16_NIR16"
    (tmp_path / "new.json").write_text(json.dumps(j))
    (tmp_path / "new.pcap").write_bytes((FIX / "legacy.pcap").read_bytes())
    with pytest.raises(MissingExtra, match="RNG19_RFL8_SIG16_NIR16"):
        ouster.open(str(tmp_path / "new.pcap"), "ouster:new.pcap")
