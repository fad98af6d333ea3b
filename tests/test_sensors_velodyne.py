"""sensors.velodyne: packets laid out as the VLP-16 / VLP-32C / HDL-32E manuals give them, in pcaps and
over loopback UDP, decode to the points that went in (within the 2 mm / 4 mm distance unit)."""

from __future__ import annotations

import math
import socket
import threading

import numpy as np
import pytest

from formats.sources import SourceError
from sensors import velodyne
from sensors.pcap import write_pcap
from sensors.velodyne import HDL32E, VLP16, VLP32C, MalformedPacket, decode_packet, encode_packet

# the manuals' firing timing: (laser id, us after the block's first firing) of channel c, and the block period
TIMING = {
    "VLP-16": (lambda c: (c % 16, 55.296 * (c // 16) + 2.304 * (c % 16)), 110.592),
    "VLP-32C": (lambda c: (c, 2.304 * (c // 2)), 55.296),
    "HDL-32E": (lambda c: (c, 1.152 * c), 46.08),
}


def naive_points(model, block_az, dist, gap):
    """The manual's formulas, one return at a time: the reference the vectorised decoder must match."""
    fire, period = TIMING[model.name]
    out = []
    for b in range(12):
        for c in range(32):
            r = dist[b, c]
            if r == 0:
                continue
            laser, t = fire(c)
            az = block_az[b] + gap * t / period
            if model.azimuth_offset_deg:
                az += model.azimuth_offset_deg[laser]
            w, a = math.radians(model.vertical_deg[laser]), math.radians(az)
            h = model.vertical_offset_m[laser] if model.vertical_offset_m else -model.focal_distance_m * math.tan(w)
            z = r * math.sin(w) + h
            # Velodyne frame (y forward, x right) turned into REP 103 (x forward, y left)
            out.append((r * math.cos(w) * math.cos(a), -r * math.cos(w) * math.sin(a), z))
    return np.array(out)


def revolution_packets(model, *, turns, start_deg=0.0, step_deg=None, seed=0, t0_us=0):
    """Packets covering ``turns`` revolutions; returns (packets, per packet (block azimuths, distances))."""
    rng = np.random.default_rng(seed)
    step = step_deg or (0.4 if model is VLP16 else 0.2)  # degrees a block at 600 rpm
    n = int(round(turns * 360.0 / (12 * step)))
    packets, truth = [], []
    for k in range(n):
        az = (start_deg + (k * 12 + np.arange(12)) * step) % 360.0
        dist = np.round(rng.uniform(0.5, 30.0, (12, 32)) / model.distance_unit_m) * model.distance_unit_m
        dist[rng.random((12, 32)) < 0.1] = 0.0  # no return
        ts = t0_us + int(k * 12 * model.block_period_us)
        packets.append(encode_packet(model, az, dist, timestamp_us=ts % 3_600_000_000))
        truth.append((az, dist))
    return packets, truth, step


@pytest.mark.parametrize("model", [VLP16, VLP32C, HDL32E], ids=lambda m: m.name)
def test_packet_decodes_to_the_manual_formula(model):
    packets, truth, step = revolution_packets(model, turns=0.1, start_deg=100.0)
    for payload, (az, dist) in zip(packets, truth):
        dec = decode_packet(payload)
        assert dec.model is model and dec.return_mode == "strongest"
        want = naive_points(model, az, dist, step)
        assert dec.points.shape == want.shape
        np.testing.assert_allclose(dec.points, want, atol=1e-4)  # only float32 rounding: distances are on the grid


def test_dual_return_packet():
    # dual return: blocks come in pairs at one azimuth (strongest, last); the rotor turns between pairs
    rng = np.random.default_rng(5)
    az = 10.0 + np.repeat(np.arange(6) * 0.4, 2)
    dist = np.round(rng.uniform(1, 20, (12, 32)) / 0.002) * 0.002
    dec = decode_packet(encode_packet(VLP16, az, dist, return_mode=0x39))
    assert dec.return_mode == "dual" and len(dec.points) == 12 * 32
    np.testing.assert_allclose(dec.points, naive_points(VLP16, az, dist, 0.4), atol=1e-4)


def test_known_return_straight_ahead():
    # laser 14 of a VLP-16 points 1 degree down; azimuth 90 degrees is to the sensor's right (-y in REP 103)
    dist = np.zeros((12, 32))
    dist[0, 14] = 10.0
    az = np.arange(12) * 0.0  # a rotor standing still: no interpolation
    (p,) = decode_packet(encode_packet(VLP16, az + 90.0, dist)).points
    assert p == pytest.approx([0.0, -10.0 * math.cos(math.radians(-1)),
                               -10.0 * math.sin(math.radians(1)) + 0.0007], abs=1e-4)


def test_vlp16_offsets_are_its_focal_distance():
    # the manual's table of vertical offsets and the envelope drawing's 41.91 mm focal distance agree
    h = -VLP16.focal_distance_m * np.tan(np.radians(VLP16.vertical_deg))
    np.testing.assert_allclose(VLP16.vertical_offset_m, h, atol=1e-4)
    assert HDL32E.z_offsets()[0] == pytest.approx(0.02883 * math.tan(math.radians(30.67)))


def test_agrees_with_velodyne_decoder(tmp_path):
    vd = pytest.importorskip("velodyne_decoder", reason="SKIPPED: the cross-check needs velodyne-decoder installed")
    from scipy.spatial import cKDTree

    for model, vm in ((VLP16, vd.Model.VLP16), (VLP32C, vd.Model.VLP32C), (HDL32E, vd.Model.HDL32E)):
        packets, _, _ = revolution_packets(model, turns=2)
        path = tmp_path / f"{model.name}.pcap"
        write_pcap(path, [(float(i), p) for i, p in enumerate(packets)], dst_port=2368)
        mine = np.concatenate([f.points for f in velodyne.open(str(path), "v").frames()])
        cfg = vd.Config(model=vm)
        cfg.min_range, cfg.max_range = 0.0, 1000.0
        theirs = np.concatenate([np.asarray(pc)[:, :3] for _, pc in vd.read_pcap(str(path), cfg)])
        d, _ = cKDTree(mine).query(theirs)
        assert len(theirs) > 0.95 * len(mine) and np.percentile(d, 99) < 0.003, model.name


def test_pcap_gives_one_frame_a_revolution(tmp_path):
    packets, truth, step = revolution_packets(VLP16, turns=3)
    path = tmp_path / "vlp16.pcap"
    write_pcap(path, [(1000.0 + i * 0.0013, p) for i, p in enumerate(packets)], dst_port=2368)
    src = velodyne.open(str(path), f"velodyne:{path}")
    frames = list(src.frames())
    assert len(frames) == 3 and src.stats.frames == 3 and src.stats.malformed == 0
    per_turn = len(packets) // 3
    want = [naive_points(VLP16, az, d, step) for az, d in truth]
    # frames in order are the points in firing order; a turn's last channels interpolate past 360 degrees
    # and open the next frame, so each frame is its turn's points give or take one block's channels
    np.testing.assert_allclose(np.concatenate([f.points for f in frames]), np.concatenate(want)[:sum(
        len(f.points) for f in frames)], atol=1e-4)
    for k, f in enumerate(frames):
        assert abs(len(f.points) - sum(len(w) for w in want[k * per_turn:(k + 1) * per_turn])) < 32
    assert frames[0].points.dtype == np.float32 and frames[0].points.shape[1] == 3
    stamps = [f.timestamp for f in frames]
    # a frame's time is its first point's firing: one turn is 900 blocks of 110.592 us apart
    assert np.diff(stamps) == pytest.approx([900 * 110.592e-6] * 2, abs=5e-6)  # the packets carry whole microseconds
    assert src.live is False and src.rate_hz == 10.0 and src.model is VLP16


def test_frames_hold_all_points_in_order(tmp_path):
    packets, truth, step = revolution_packets(HDL32E, turns=2, seed=3)
    path = tmp_path / "hdl.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(packets)], dst_port=2368)
    frames = list(velodyne.open(str(path), "velodyne:x").frames())
    got = np.concatenate([f.points for f in frames])
    want = np.concatenate([naive_points(HDL32E, az, d, step) for az, d in truth])
    # the last part-turn (a few channels past 360 degrees of the 2nd turn) is too short to be a frame
    assert len(frames) == 2
    np.testing.assert_allclose(got, want[:len(got)], atol=1e-4)
    assert len(want) - len(got) < 32


def test_partial_first_turn_is_dropped_and_counted(tmp_path):
    packets, _, _ = revolution_packets(VLP16, turns=3, start_deg=180.0)
    path = tmp_path / "late.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(packets)], dst_port=2368)
    src = velodyne.open(str(path), "velodyne:late.pcap")
    frames = list(src.frames())
    # 180..360 (half a turn, dropped), two whole turns, 180 degrees at the end (dropped)
    assert len(frames) == 2 and src.stats.dropped == 2


def test_malformed_packets_are_counted_and_skipped(tmp_path):
    packets, _, _ = revolution_packets(VLP16, turns=2)
    bad_flag = bytearray(packets[5])
    bad_flag[100] = 0x00  # block 1 flag
    unknown_model = packets[6][:-1] + b"\x99"
    bad = [packets[3][:1000], bytes(bad_flag), unknown_model, b"\xff\xee" * 603]
    stream = packets[:10] + bad + packets[10:]
    path = tmp_path / "bad.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(stream)], dst_port=2368)
    src = velodyne.open(str(path), "velodyne:bad.pcap")
    frames = list(src.frames())
    assert len(frames) == 2
    assert src.stats.malformed == 4 and src.stats.packets == len(stream)
    assert any("1000 bytes" in n for n in src.stats.notes)
    assert any("product id 0x99" in n for n in src.stats.notes)
    with pytest.raises(MalformedPacket, match="flag"):
        decode_packet(bytes(bad_flag))


def test_clock_wraps_at_the_hour(tmp_path):
    packets, _, _ = revolution_packets(VLP16, turns=3, t0_us=3_600_000_000 - 150_000)
    path = tmp_path / "hour.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(packets)], dst_port=2368)
    stamps = [f.timestamp for f in velodyne.open(str(path), "velodyne:h").frames()]
    assert len(stamps) == 3
    assert np.diff(stamps) == pytest.approx([900 * 110.592e-6] * 2, abs=5e-6)  # the packets carry whole microseconds
    assert stamps[-1] > 3600.0


def test_other_port_in_a_capture(tmp_path):
    packets, _, _ = revolution_packets(VLP16, turns=1)
    path = tmp_path / "p.pcap"
    write_pcap(path, [(float(i), p) for i, p in enumerate(packets)], dst_port=2370)
    assert list(velodyne.open(str(path), "velodyne:p").frames()) == []
    assert len(list(velodyne.open(f"{path}#2370", "velodyne:p").frames())) == 1


def test_live_udp_over_loopback():
    src = velodyne.open("udp:127.0.0.1:0", "velodyne:udp:127.0.0.1:0")
    assert src.live and src.address[0] == "127.0.0.1"
    packets, truth, step = revolution_packets(VLP32C, turns=2.05, seed=7)
    frames = []
    t = threading.Thread(target=lambda: frames.extend(src.frames()))
    t.start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i, p in enumerate(packets):
            tx.sendto(p, src.address)
            if i % 16 == 15:
                t.join(0.002)  # let the reader keep up: loopback drops what overflows the socket buffer
    for _ in range(500):
        if src.stats.packets == len(packets):
            break
        t.join(0.01)
    src.close()
    t.join(2.0)
    assert not t.is_alive()
    assert src.stats.packets == len(packets), "loopback lost packets"
    # two wraps: the first turn (it began at 0 degrees, so whole) and the second; the tail at close is short
    assert len(frames) == 2
    want = np.concatenate([naive_points(VLP32C, az, d, step) for az, d in truth])
    got = np.concatenate([f.points for f in frames])
    np.testing.assert_allclose(got, want[:len(got)], atol=1e-4)


def test_bad_source_strings(tmp_path):
    with pytest.raises(SourceError, match="no such capture"):
        velodyne.open(str(tmp_path / "none.pcap"), "velodyne:none.pcap")
    with pytest.raises(SourceError, match="not a number"):
        velodyne.open("udp:abc", "velodyne:udp:abc")
    with pytest.raises(SourceError, match="out of 0..65535"):
        velodyne.open("udp:70000", "velodyne:udp:70000")
