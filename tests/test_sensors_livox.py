"""sensors.livox: SDK 2 point packets (Cartesian high / low, spherical, dual echo) over loopback UDP and
in .lvx2 recordings decode to the points that went in, within each format's unit; bad ones are counted."""

from __future__ import annotations

import socket
import struct
import threading
import zlib

import numpy as np
import pytest

from formats.sources import SourceError
from sensors import livox
from sensors.base import SourceStats
from sensors.livox import (
    DATA_DUAL,
    DATA_HIGH,
    DATA_IMU,
    DATA_LOW,
    DATA_SPHERICAL,
    Lvx2Device,
    Lvx2Package,
    MalformedPacket,
    RateAssembler,
    decode_packet,
    encode_packet,
    encode_points,
    write_lvx2,
)
from sensors.pcap import write_pcap

# the quantum of each layout, as a bound on the error of one coordinate (spherical: 0.01 degree at 12 m + 1 mm)
TOL = {DATA_HIGH: 0.0005 + 1e-6, DATA_LOW: 0.005 + 1e-6, DATA_SPHERICAL: 0.003, DATA_DUAL: 0.0005 + 1e-6}
MID360 = Lvx2Device("47MDL1234567890", "", 0xC0A8010C, 8, 9, False, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def cloud(n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-12.0, 12.0, (n, 3))
    p[np.linalg.norm(p, axis=1) < 0.1] = 1.0
    return p


def test_header_layout_by_hand():
    # the field offsets of LivoxLidarEthernetPacket, written out byte by byte for one Cartesian-high point
    point = struct.pack("<iiiBB", 1234, -5678, 910, 77, 0)
    stamp = struct.pack("<Q", 123_456_789_000)
    crc = zlib.crc32(stamp + point)
    head = (bytes([0]) + struct.pack("<H", 36 + 14) + struct.pack("<H", 50) + struct.pack("<H", 1)
            + struct.pack("<H", 7) + bytes([3, DATA_HIGH, 0, 0]) + bytes(11) + struct.pack("<I", crc))
    assert len(head) == 28
    dec = decode_packet(head + stamp + point)
    assert dec.crc_ok and dec.udp_cnt == 7 and dec.frame_cnt == 3 and dec.timestamp_ns == 123_456_789_000
    np.testing.assert_allclose(dec.points, [[1.234, -5.678, 0.910]], atol=1e-6)
    mine = encode_packet(np.array([[1.234, -5.678, 0.910]]), timestamp_ns=123_456_789_000, udp_cnt=7, frame_cnt=3,
                         time_interval=50)
    assert mine[:24] == head[:24] and mine[28:36 + 12] == (stamp + point)[:20]


def test_spherical_by_hand():
    # theta is from +z, phi from +x towards +y: (depth 2 m, theta 90, phi 90) is 2 m to the left
    pt = struct.pack("<IHHBB", 2000, 9000, 9000, 10, 0)
    pts = livox.points_from_data(DATA_SPHERICAL, pt)
    np.testing.assert_allclose(pts, [[0.0, 2.0, 0.0]], atol=1e-6)


@pytest.mark.parametrize("data_type", [DATA_HIGH, DATA_LOW, DATA_SPHERICAL, DATA_DUAL])
def test_packet_round_trip(data_type):
    p = cloud(96)
    dec = decode_packet(encode_packet(p, data_type=data_type, timestamp_ns=5))
    want = np.concatenate([p, p]) if data_type == DATA_DUAL else p
    assert dec.crc_ok and dec.points.shape == want.shape and dec.points.dtype == np.float32
    assert np.abs(dec.points - want).max() <= TOL[data_type]


def test_origin_points_are_no_return():
    p = cloud(4)
    p[1] = 0.0
    assert len(decode_packet(encode_packet(p)).points) == 3


def test_malformed_packets_raise_with_the_reason():
    good = encode_packet(cloud(10))
    with pytest.raises(MalformedPacket, match="shorter than"):
        decode_packet(good[:20])
    with pytest.raises(MalformedPacket, match="header length"):
        decode_packet(good[:-3])
    bad_type = bytearray(good)
    bad_type[10] = 0x07
    with pytest.raises(MalformedPacket, match="data type 0x07"):
        decode_packet(bytes(bad_type))
    bad_dots = bytearray(good)
    bad_dots[5:7] = struct.pack("<H", 11)
    with pytest.raises(MalformedPacket, match="do not fill"):
        decode_packet(bytes(bad_dots))
    imu = bytearray(encode_packet(np.zeros((0, 3))))
    imu[10] = DATA_IMU
    assert decode_packet(bytes(imu)) is None


def test_rate_assembler_windows_and_clock_jumps():
    stats = SourceStats()
    asm = RateAssembler(20.0, stats)
    one = np.ones((1, 3), np.float32)
    out = [asm.add(t, one * i) for i, t in enumerate([10.0, 10.01, 10.049, 10.05, 10.07, 10.12, 10.11])]
    frames = [f for f in out if f is not None]
    assert [len(f.points) for f in frames] == [3, 2]  # [10.00, 10.05), [10.05, 10.10)
    assert [f.timestamp for f in frames] == pytest.approx([10.0, 10.05])
    # 10.11 arrived after 10.12: a late packet joins the open frame
    jump = asm.add(500.0, one)
    assert len(jump.points) == 2 and jump.timestamp == pytest.approx(10.10) and stats.clock_jumps == 1
    assert asm.flush().timestamp == 500.0
    with pytest.raises(SourceError, match="positive"):
        RateAssembler(0.0, stats)


def send_all(packets, address, source_ip="127.0.0.1"):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind((source_ip, 0))
        for p in packets:
            tx.sendto(p, address)


def run_live(src, packets, *, last_from=None, expect=None):
    """Send ``packets`` (then ``last_from`` = (ip, packet)) to a live source; its frames once all have arrived."""
    frames = []
    t = threading.Thread(target=lambda: frames.extend(src.frames()))
    t.start()
    for i in range(0, len(packets), 8):
        send_all(packets[i:i + 8], src.address)
        t.join(0.002)  # let the reader keep up: loopback drops what overflows the socket buffer
    if last_from is not None:
        send_all([last_from[1]], src.address, last_from[0])
    expect = len(packets) if expect is None else expect
    for _ in range(500):
        if src.stats.packets >= expect:
            break
        t.join(0.01)
    src.close()
    t.join(2.0)
    assert not t.is_alive(), "close() did not end frames()"
    return frames


def mid360_stream(seconds, *, data_type=DATA_HIGH, per_packet=96, packets_per_s=2000, t0_ns=3_000_000_000, seed=0):
    """A Mid-360-like stream: 2000 packets/s of 96 points, udp_cnt counting up, timestamps in ns."""
    n = int(seconds * packets_per_s)
    clouds = [cloud(per_packet, seed + i) for i in range(n)]
    stamps = [t0_ns + i * 1_000_000_000 // packets_per_s for i in range(n)]
    packets = [encode_packet(c, data_type=data_type, timestamp_ns=s, udp_cnt=i, time_interval=5)
               for i, (c, s) in enumerate(zip(clouds, stamps))]
    return packets, clouds, stamps


def test_live_udp_over_loopback_frames_at_20hz():
    packets, clouds, stamps = mid360_stream(0.2, packets_per_s=400)
    src = livox.open("udp:127.0.0.1:0", "livox:udp:127.0.0.1:0")
    assert src.live and src.rate_hz == 20.0 and src.address[0] == "127.0.0.1"
    frames = run_live(src, packets)
    assert src.stats.packets == len(packets) and src.stats.malformed == 0
    assert len(frames) == 4  # 0.2 s at 20 Hz; the last is flushed at close()
    for k, f in enumerate(frames):
        want = np.concatenate(clouds[k * 20:(k + 1) * 20])
        assert f.points.shape == want.shape and np.abs(f.points - want).max() <= TOL[DATA_HIGH]
        assert f.timestamp == pytest.approx(3.0 + 0.05 * k)


def test_live_rate_and_sensor_filter_and_bad_packets():
    packets, clouds, _ = mid360_stream(0.1, data_type=DATA_LOW, packets_per_s=200)
    bad_crc = bytearray(packets[3])
    bad_crc[-1] ^= 0xFF
    stream = packets[:3] + [bytes(bad_crc), packets[4][:40], b"\x00" * 10] + packets[4:]
    src = livox.open("udp:127.0.0.1:0@10", "livox:udp:127.0.0.1:0@10")
    assert src.rate_hz == 10.0
    frames = run_live(src, stream)
    assert src.stats.malformed == 3
    assert any("CRC-32" in n for n in src.stats.notes)
    assert len(frames) == 1
    want = np.concatenate([c for i, c in enumerate(clouds) if i != 3])
    assert np.abs(frames[0].points - want).max() <= TOL[DATA_LOW]

    other = livox.open("udp:127.0.0.2:0", "livox:udp:127.0.0.2:0")  # only packets from 127.0.0.2
    try:
        frames = run_live(other, packets[:5], last_from=("127.0.0.2", packets[5]), expect=1)
    finally:
        other.close()
    assert other.stats.packets == 1 and len(frames) == 1
    assert np.abs(frames[0].points - clouds[5]).max() <= TOL[DATA_LOW]


def test_pcap_of_the_point_stream(tmp_path):
    packets, clouds, stamps = mid360_stream(0.1, data_type=DATA_SPHERICAL, packets_per_s=200)
    path = tmp_path / "mid360.pcap"
    write_pcap(path, [(s * 1e-9, p) for s, p in zip(stamps, packets)], dst_port=56301, src="192.168.1.12",
               dst="192.168.1.50")
    src = livox.open(str(path), f"livox:{path}")
    assert not src.live and src.address is None
    frames = list(src.frames())
    assert len(frames) == 2 and src.stats.packets == 20 and src.stats.malformed == 0
    for k, f in enumerate(frames):
        assert np.abs(f.points - np.concatenate(clouds[k * 10:(k + 1) * 10])).max() <= TOL[DATA_SPHERICAL]
    assert list(livox.open(f"{path}#56302", "livox:other-port").frames()) == []


def lvx2_frames(packets_per_frame=10, frames=4, data_type=DATA_HIGH, lidar_id=MID360.lidar_id):
    clouds, out = [], []
    t = 1_000_000_000
    for k in range(frames):
        pkgs = []
        for j in range(packets_per_frame):
            c = cloud(96, k * 100 + j)
            clouds.append(c)
            ts = t + (k * packets_per_frame + j) * (50_000_000 // packets_per_frame)
            pkgs.append(Lvx2Package(lidar_id, ts, data_type, encode_points(c, data_type), udp_counter=j,
                                    frame_counter=k))
        out.append(pkgs)
    return out, clouds


@pytest.mark.parametrize("data_type", [DATA_HIGH, DATA_LOW])
def test_lvx2_round_trip(tmp_path, data_type):
    frames_in, clouds = lvx2_frames(data_type=data_type)
    path = tmp_path / "take.lvx2"
    write_lvx2(path, [MID360], frames_in)
    src = livox.open(str(path), f"livox:{path}")
    assert not src.live and src.device.device_type == 9 and src.device.lidar_sn == MID360.lidar_sn
    assert src.frame_duration_ms == 50
    frames = list(src.frames())
    assert len(frames) == 4 and src.stats.malformed == 0 and src.stats.packets == 40
    for k, f in enumerate(frames):
        want = np.concatenate(clouds[k * 10:(k + 1) * 10])
        assert np.abs(f.points - want).max() <= TOL[data_type]
        assert f.timestamp == pytest.approx(1.0 + 0.05 * k)
    assert len(list(livox.open(f"{path}@10", "x").frames())) == 2


def test_lvx2_two_devices_picks_one(tmp_path):
    a, clouds_a = lvx2_frames(frames=2)
    b, _ = lvx2_frames(frames=2, lidar_id=77)
    other = Lvx2Device("HAP0000001", "", 77, 8, 15, True, (0.0, 0.0, 90.0, 0.1, 0.2, 0.3))
    path = tmp_path / "two.lvx2"
    write_lvx2(path, [MID360, other], [fa + fb for fa, fb in zip(a, b)])
    first = np.concatenate([f.points for f in livox.open(str(path), "l").frames()])
    assert np.abs(first - np.concatenate(clouds_a)).max() <= TOL[DATA_HIGH]
    second = livox.open(f"{path}#1", "l")
    assert second.device.device_type == 15 and second.device.extrinsic[2] == 90.0
    assert sum(len(f.points) for f in second.frames()) == 20 * 96
    with pytest.raises(SourceError, match="device #2 asked for"):
        livox.open(f"{path}#2", "livox:two.lvx2#2")


def test_lvx2_bad_package_and_cut_file(tmp_path):
    frames_in, clouds = lvx2_frames(frames=3)
    frames_in[1][2] = Lvx2Package(MID360.lidar_id, frames_in[1][2].timestamp_ns, 0x09, b"\x00" * 14)
    path = tmp_path / "bad.lvx2"
    write_lvx2(path, [MID360], frames_in)
    data = path.read_bytes()
    path.write_bytes(data[:-(27 + 14 * 96) * 3 - 100])  # a recording cut inside its last frame
    src = livox.open(str(path), "livox:bad.lvx2")
    frames = list(src.frames())
    # the bad package, and the package the cut went through
    assert src.stats.malformed == 2 and "data type 0x09" in src.stats.notes[0] and "run past" in src.stats.notes[1]
    got = sum(len(f.points) for f in frames)
    assert got == (10 + 9 + 6) * 96  # frame 2 lost its bad package; frame 3 keeps its 6 whole packages
    assert len(frames) == 3


def test_lvx2_not_a_recording(tmp_path):
    bad = tmp_path / "x.lvx2"
    bad.write_bytes(b"not livox at all, just some bytes here")
    with pytest.raises(SourceError, match="not a Livox recording"):
        livox.open(str(bad), "livox:x.lvx2")
    v1 = tmp_path / "v1.lvx2"
    v1.write_bytes(b"livox_tech".ljust(16, b"\0") + bytes([1, 1, 0, 0]) + struct.pack("<I", 0xAC0EA767)
                   + struct.pack("<IB", 50, 0))
    with pytest.raises(SourceError, match="only LVX2"):
        livox.open(str(v1), "livox:v1.lvx2")
    with pytest.raises(SourceError, match="no such recording"):
        livox.open(str(tmp_path / "none.lvx2"), "livox:none.lvx2")
    with pytest.raises(SourceError, match="not a number of Hz"):
        livox.open("udp@fast", "livox:udp@fast")
    with pytest.raises(SourceError, match="neither"):
        livox.open("udp:sensor", "livox:udp:sensor")
