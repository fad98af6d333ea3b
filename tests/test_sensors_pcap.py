"""sensors.pcap: classic libpcap (both byte orders, us and ns) and pcapng, IPv4 fragments, bad frames."""

from __future__ import annotations

import socket
import struct
import threading

import pytest

from formats.sources import SourceError
from sensors.pcap import PcapStats, UdpReceiver, read_frames, read_udp, udp_frames, write_pcap, write_pcapng

PACKETS = [(1_700_000_000.123456789 + i * 0.01, bytes([i]) * (100 + i)) for i in range(5)]


@pytest.mark.parametrize("nanoseconds", [True, False])
@pytest.mark.parametrize("big_endian", [False, True])
def test_classic_round_trip(tmp_path, nanoseconds, big_endian):
    path = tmp_path / "take.pcap"
    write_pcap(path, PACKETS, dst_port=2368, nanoseconds=nanoseconds, big_endian=big_endian)
    got = list(read_udp(path))
    assert [p.payload for p in got] == [p for _, p in PACKETS]
    tol = 1e-6 if nanoseconds else 1e-5  # a float64 epoch time keeps ~0.2 us
    assert all(abs(g.timestamp - t) < tol for g, (t, _) in zip(got, PACKETS))
    assert {(g.src, g.dst, g.src_port, g.dst_port) for g in got} == {("192.168.1.201", "192.168.1.100", 2368, 2368)}


def test_pcapng_round_trip(tmp_path):
    path = tmp_path / "take.pcapng"
    write_pcapng(path, PACKETS, dst_port=7502, src_port=40000)
    got = list(read_udp(path))
    assert [p.payload for p in got] == [p for _, p in PACKETS]
    assert all(abs(g.timestamp - t) < 1e-6 for g, (t, _) in zip(got, PACKETS))
    assert got[0].src_port == 40000 and got[0].dst_port == 7502


def test_pcapng_microsecond_default_resolution(tmp_path):
    # an interface block without if_tsresol: timestamps count microseconds (pcapng spec)
    def block(btype, content):
        content += b"\0" * (-len(content) % 4)
        return struct.pack("<II", btype, 12 + len(content)) + content + struct.pack("<I", 12 + len(content))

    frame = udp_frames(b"hello", src="10.0.0.2", dst="10.0.0.1", src_port=1, dst_port=2)[0]
    ticks = 1_500_000_000_250_000
    data = (block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1))
            + block(1, struct.pack("<HHI", 1, 0, 65535))
            + block(6, struct.pack("<IIIII", 0, ticks >> 32, ticks & 0xFFFFFFFF, len(frame), len(frame)) + frame))
    path = tmp_path / "us.pcapng"
    path.write_bytes(data)
    (pkt,) = read_udp(path)
    assert pkt.payload == b"hello" and pkt.timestamp == pytest.approx(1_500_000_000.25)


def test_fragmented_datagram_is_reassembled(tmp_path):
    big = bytes(range(256)) * 50  # 12800 bytes: an Ouster-sized datagram, nine Ethernet frames
    path = tmp_path / "frag.pcap"
    n = write_pcap(path, [(1.0, big), (2.0, b"small")], dst_port=7502)
    assert n == 10
    got = list(read_udp(path, port=7502))
    assert [p.payload for p in got] == [big, b"small"]


def test_port_filter_and_non_udp_frames_pass_silently(tmp_path):
    path = tmp_path / "mixed.pcap"
    write_pcap(path, [(1.0, b"a")], dst_port=2368)
    # append an ARP frame, which is no UDP and no error
    arp = bytes(12) + b"\x08\x06" + bytes(28)
    with path.open("ab") as f:
        f.write(struct.pack("<IIII", 2, 0, len(arp), len(arp)) + arp)
    write_pcap(tmp_path / "other.pcap", [(3.0, b"b")], dst_port=9999)
    with path.open("ab") as f:
        f.write((tmp_path / "other.pcap").read_bytes()[24:])
    stats = PcapStats()
    assert [p.payload for p in read_udp(path, port=2368, stats=stats)] == [b"a"]
    assert stats.frames == 3 and stats.malformed == 0
    assert [p.payload for p in read_udp(path)] == [b"a", b"b"]


def test_cut_udp_frame_is_counted_not_raised(tmp_path):
    path = tmp_path / "cut.pcap"
    write_pcap(path, [(1.0, b"x" * 50), (2.0, b"ok")], dst_port=2368)
    raw = bytearray(path.read_bytes())
    frame_len = struct.unpack_from("<I", raw, 24 + 8)[0]
    # the first record keeps only 30 bytes of its frame: the IPv4 header says more
    cut = raw[:24] + struct.pack("<IIII", 1, 0, 30, frame_len) + raw[24 + 16:24 + 16 + 30] + raw[24 + 16 + frame_len:]
    path.write_bytes(bytes(cut))
    stats = PcapStats()
    assert [p.payload for p in read_udp(path, stats=stats)] == [b"ok"]
    assert stats.malformed == 1 and "cut" in stats.notes[0]


def test_truncated_file_ends_cleanly(tmp_path):
    path = tmp_path / "torn.pcap"
    write_pcap(path, PACKETS, dst_port=2368)
    path.write_bytes(path.read_bytes()[:-40])  # a capture killed mid-record
    assert len(list(read_udp(path))) == len(PACKETS) - 1


def test_not_a_capture(tmp_path):
    bad = tmp_path / "x.pcap"
    bad.write_bytes(b"GIF89a....")
    with pytest.raises(SourceError, match="not a pcap"):
        list(read_frames(bad))
    with pytest.raises(SourceError, match="no such capture"):
        list(read_frames(tmp_path / "missing.pcap"))


def test_receiver_gets_datagrams_and_close_returns():
    rx = UdpReceiver("127.0.0.1", 0, timeout_s=0.05)
    got = []
    t = threading.Thread(target=lambda: got.extend(p.payload for p in rx))
    t.start()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i in range(3):
            tx.sendto(bytes([i]), rx.address)
    for _ in range(200):
        if len(got) == 3:
            break
        t.join(0.01)
    rx.close()
    t.join(2.0)
    assert not t.is_alive()
    assert got == [b"\x00", b"\x01", b"\x02"]


def test_receiver_port_in_use_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(SourceError, match=f"cannot listen on UDP 127.0.0.1:{port}"):
            UdpReceiver("127.0.0.1", port)
