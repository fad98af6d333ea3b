"""Packet captures: UDP payloads with their capture times, from classic libpcap and pcapng files.

Recorded LiDAR takes (Velodyne, Ouster, Livox, Hesai) are usually ``tcpdump`` / Wireshark captures of
the sensor's UDP stream. This module reads them without a dependency: a classic libpcap file (magic
``a1b2c3d4`` microseconds or ``a1b23c4d`` nanoseconds, either byte order) or a pcapng file (Section
Header, Interface Description and Enhanced/Simple Packet blocks, ``if_tsresol`` honoured), with link
types Ethernet (with 802.1Q VLAN tags), Linux cooked capture v1/v2, raw IPv4/IPv6 and BSD loopback.
IPv4 fragments are reassembled (an Ouster lidar packet is larger than one Ethernet frame). Frames
that are not UDP are passed over silently; a frame that claims to be UDP but is cut or inconsistent
is counted as malformed.

``UdpReceiver`` is the live counterpart: the same ``UdpPacket`` objects from a bound socket (receive
timeout, so ``close()`` from another thread always ends the loop), stamped with the host's clock.

``write_pcap`` / ``write_pcapng`` are the twin writers (classic libpcap, Ethernet, IPv4/UDP, nanosecond or microsecond
times), used by the tests to build captures of packets laid out to each vendor's published format.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from formats.sources import SourceError

LINKTYPE_NULL = 0  # BSD loopback: 4-byte host-order address family
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101  # raw IP (also 12 / 14 on some systems)
LINKTYPE_LINUX_SLL = 113
LINKTYPE_LINUX_SLL2 = 276
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
_RAW_LINKTYPES = {LINKTYPE_RAW, 12, 14, LINKTYPE_IPV4, LINKTYPE_IPV6}

_MAGIC_US = 0xA1B2C3D4
_MAGIC_NS = 0xA1B23C4D
_PCAPNG_SHB = 0x0A0D0D0A
_PCAPNG_BOM = 0x1A2B3C4D
_ETH_IPV4, _ETH_IPV6, _ETH_VLAN, _ETH_QINQ = 0x0800, 0x86DD, 0x8100, 0x88A8
_IP_UDP = 17


@dataclass(frozen=True)
class UdpPacket:
    timestamp: float  # capture time, seconds since the epoch (as the capture's clock wrote it)
    src: str  # source IP address
    dst: str  # destination IP address
    src_port: int
    dst_port: int
    payload: bytes


@dataclass
class PcapStats:
    frames: int = 0  # link-layer frames read
    udp: int = 0  # UDP datagrams yielded
    malformed: int = 0  # frames claiming UDP that were cut or inconsistent
    notes: list[str] | None = None

    def note(self, why: str) -> None:
        self.malformed += 1
        if self.notes is None:
            self.notes = []
        if len(self.notes) < 8:
            self.notes.append(why)


class _Malformed(Exception):
    pass


def _ip4(b: bytes) -> str:
    return ".".join(str(x) for x in b)


def _ip6(b: bytes) -> str:
    return ":".join(f"{int.from_bytes(b[i:i + 2], 'big'):x}" for i in range(0, 16, 2))


class _Reassembler:
    """IPv4 fragments keyed by (src, dst, id); a datagram is whole when its pieces cover it."""

    _LIMIT = 64  # datagrams in flight; the oldest are dropped beyond it

    def __init__(self) -> None:
        self._parts: dict[tuple, dict[int, bytes]] = {}
        self._total: dict[tuple, int] = {}

    def add(self, key: tuple, offset: int, more: bool, data: bytes) -> bytes | None:
        parts = self._parts.setdefault(key, {})
        parts[offset] = data
        if not more:
            self._total[key] = offset + len(data)
        total = self._total.get(key)
        if total is None:
            self._evict()
            return None
        pos, chunks = 0, []
        for off in sorted(parts):
            if off > pos:
                self._evict()
                return None  # a hole: wait for the missing piece
            chunk = parts[off][pos - off:]
            chunks.append(chunk)
            pos = max(pos, off + len(parts[off]))
        if pos < total:
            return None
        del self._parts[key]
        del self._total[key]
        return b"".join(chunks)[:total]

    def _evict(self) -> None:
        while len(self._parts) > self._LIMIT:
            key = next(iter(self._parts))
            self._parts.pop(key)
            self._total.pop(key, None)


def _udp_from_ip(data: bytes, ts: float, frag: _Reassembler) -> UdpPacket | None:
    """An IPv4/IPv6 packet -> its UDP datagram (None: not UDP, or a fragment still incomplete)."""
    if not data:
        raise _Malformed("empty IP packet")
    version = data[0] >> 4
    if version == 4:
        if len(data) < 20:
            raise _Malformed(f"IPv4 header cut at {len(data)} bytes")
        ihl = (data[0] & 0x0F) * 4
        total = int.from_bytes(data[2:4], "big")
        if ihl < 20 or total < ihl or len(data) < ihl:
            raise _Malformed(f"IPv4 header length {ihl} / total {total} inconsistent with {len(data)} bytes")
        if data[9] != _IP_UDP:
            return None
        body = data[ihl:min(total, len(data))] if total else data[ihl:]
        if len(data) < total:
            raise _Malformed(f"IPv4 packet cut: {len(data)} of {total} bytes captured")
        src, dst = _ip4(data[12:16]), _ip4(data[16:20])
        flags_off = int.from_bytes(data[6:8], "big")
        more, offset = bool(flags_off & 0x2000), (flags_off & 0x1FFF) * 8
        if more or offset:
            body = frag.add((src, dst, data[4:6]), offset, more, body)
            if body is None:
                return None
    elif version == 6:
        if len(data) < 40:
            raise _Malformed(f"IPv6 header cut at {len(data)} bytes")
        if data[6] != _IP_UDP:
            return None  # extension headers are not followed: LiDARs send plain UDP
        body = data[40:40 + int.from_bytes(data[4:6], "big")]
        src, dst = _ip6(data[8:24]), _ip6(data[24:40])
    else:
        return None
    if len(body) < 8:
        raise _Malformed(f"UDP header cut at {len(body)} bytes")
    sport, dport, ulen = struct.unpack_from(">HHH", body, 0)
    if ulen < 8 or ulen > len(body):
        raise _Malformed(f"UDP length {ulen} but {len(body)} bytes present")
    return UdpPacket(ts, src, dst, sport, dport, bytes(body[8:ulen]))


def _udp_from_frame(linktype: int, frame: bytes, ts: float, frag: _Reassembler) -> UdpPacket | None:
    if linktype == LINKTYPE_ETHERNET:
        if len(frame) < 14:
            raise _Malformed(f"Ethernet frame cut at {len(frame)} bytes")
        pos, ethertype = 12, int.from_bytes(frame[12:14], "big")
        while ethertype in (_ETH_VLAN, _ETH_QINQ):
            pos += 4
            if len(frame) < pos + 2:
                raise _Malformed("VLAN tag cut")
            ethertype = int.from_bytes(frame[pos:pos + 2], "big")
        if ethertype not in (_ETH_IPV4, _ETH_IPV6):
            return None
        return _udp_from_ip(frame[pos + 2:], ts, frag)
    if linktype in _RAW_LINKTYPES:
        return _udp_from_ip(frame, ts, frag)
    if linktype == LINKTYPE_LINUX_SLL:
        return _udp_from_ip(frame[16:], ts, frag) if int.from_bytes(frame[14:16], "big") in (
            _ETH_IPV4, _ETH_IPV6) else None
    if linktype == LINKTYPE_LINUX_SLL2:
        return _udp_from_ip(frame[20:], ts, frag) if int.from_bytes(frame[0:2], "big") in (
            _ETH_IPV4, _ETH_IPV6) else None
    if linktype == LINKTYPE_NULL:
        return _udp_from_ip(frame[4:], ts, frag)
    raise SourceError(f"pcap link type {linktype} is not supported (Ethernet, raw IP, Linux SLL, loopback are)")


def _classic_frames(f, head: bytes) -> Iterator[tuple[int, float, bytes]]:
    magic_le = struct.unpack("<I", head[:4])[0]
    if magic_le in (_MAGIC_US, _MAGIC_NS):
        endian = "<"
    else:
        endian = ">"
    magic = struct.unpack(endian + "I", head[:4])[0]
    scale = 1e-9 if magic == _MAGIC_NS else 1e-6
    rest = f.read(20)
    if len(rest) < 20:
        raise SourceError("pcap global header cut")
    linktype = struct.unpack(endian + "I", rest[16:20])[0] & 0x0FFFFFFF
    rec = struct.Struct(endian + "IIII")
    while True:
        hdr = f.read(16)
        if len(hdr) < 16:
            return  # end of file (a torn last record header is the usual end of a killed capture)
        sec, frac, incl, _orig = rec.unpack(hdr)
        if incl > 0x4000000:
            raise SourceError(f"pcap record of {incl} bytes: the file is corrupt")
        data = f.read(incl)
        if len(data) < incl:
            return
        yield linktype, sec + frac * scale, data


def _pcapng_frames(f) -> Iterator[tuple[int, float, bytes]]:
    endian = "<"
    links: list[tuple[int, float]] = []  # per interface: (link type, seconds per timestamp unit)
    while True:
        head = f.read(8)
        if len(head) < 8:
            return
        if head[:4] == b"\x0a\x0d\x0d\x0a":  # Section Header Block: its byte-order magic sets the endianness
            bom = f.read(4)
            if len(bom) < 4:
                return
            endian = "<" if struct.unpack("<I", bom)[0] == _PCAPNG_BOM else ">"
            head += bom
            links = []
        btype, blen = struct.unpack(endian + "II", head[:8])
        if blen < 12 or blen % 4 or blen > 0x4000000:
            raise SourceError(f"pcapng block of length {blen}: the file is corrupt")
        body = f.read(blen - len(head))
        if len(body) < blen - len(head):
            return
        content = (head + body)[8:blen - 4]
        if btype == 1:  # Interface Description Block
            linktype = struct.unpack_from(endian + "H", content, 0)[0]
            resol, pos = 1e-6, 8
            while pos + 4 <= len(content):
                code, olen = struct.unpack_from(endian + "HH", content, pos)
                if code == 0:
                    break
                if code == 9 and olen >= 1:  # if_tsresol: a power of ten, or of two with the top bit set
                    v = content[pos + 4]
                    resol = 2.0 ** -(v & 0x7F) if v & 0x80 else 10.0 ** -v
                pos += 4 + (olen + 3) // 4 * 4
            links.append((linktype, resol))
        elif btype == 6:  # Enhanced Packet Block
            iface, hi, lo, cap = struct.unpack_from(endian + "IIII", content, 0)
            if iface >= len(links):
                raise SourceError(f"pcapng packet names interface {iface}, of {len(links)} described")
            linktype, resol = links[iface]
            yield linktype, ((hi << 32) | lo) * resol, bytes(content[20:20 + cap])
        elif btype == 3 and links:  # Simple Packet Block: no timestamp
            yield links[0][0], 0.0, bytes(content[4:])


def read_frames(path: str | Path) -> Iterator[tuple[int, float, bytes]]:
    """(link type, capture time s, frame bytes) for each record of a libpcap or pcapng file."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(f"{path}: no such capture file")
    with path.open("rb") as f:
        head = f.read(4)
        if len(head) < 4:
            raise SourceError(f"{path}: too short to be a capture ({len(head)} bytes)")
        magic = struct.unpack("<I", head)[0]
        if magic in (_MAGIC_US, _MAGIC_NS) or struct.unpack(">I", head)[0] in (_MAGIC_US, _MAGIC_NS):
            yield from _classic_frames(f, head)
        elif magic == _PCAPNG_SHB:
            f.seek(0)
            yield from _pcapng_frames(f)
        else:
            raise SourceError(f"{path}: not a pcap or pcapng file (magic {head.hex()})")


def read_udp(path: str | Path, port: int | None = None, stats: PcapStats | None = None) -> Iterator[UdpPacket]:
    """The UDP datagrams of a capture in file order, those to ``port`` only when it is given."""
    stats = stats if stats is not None else PcapStats()
    frag = _Reassembler()
    for linktype, ts, frame in read_frames(path):
        stats.frames += 1
        try:
            pkt = _udp_from_frame(linktype, frame, ts, frag)
        except _Malformed as e:
            stats.note(f"frame {stats.frames}: {e}")
            continue
        if pkt is None or (port is not None and pkt.dst_port != port):
            continue
        stats.udp += 1
        yield pkt


class UdpReceiver:
    """A bound UDP socket giving ``UdpPacket`` objects until ``close()``; ``port=0`` picks a free port."""

    def __init__(self, host: str = "", port: int = 0, *, timeout_s: float = 0.2, buffer_bytes: int = 1 << 22,
                 max_bytes: int = 65535, what: str = "udp") -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, buffer_bytes)
        except OSError:
            pass  # the kernel caps it; the default buffer still works at LiDAR rates, with drops counted upstream
        try:
            self._sock.bind((host, port))
        except OSError as e:
            self._sock.close()
            raise SourceError(f"{what}: cannot listen on UDP {host or '0.0.0.0'}:{port}: {e}") from e
        self._sock.settimeout(timeout_s)
        self._max = max_bytes
        self._closed = threading.Event()
        self.address: tuple[str, int] = self._sock.getsockname()

    def __iter__(self) -> Iterator[UdpPacket]:
        while not self._closed.is_set():
            try:
                data, (src, sport) = self._sock.recvfrom(self._max)[:2]
            except TimeoutError:
                continue
            except OSError:
                if self._closed.is_set():
                    return
                raise
            yield UdpPacket(time.time(), src, self.address[0], sport, self.address[1], data)

    def close(self) -> None:
        self._closed.set()
        self._sock.close()


# --- writer (tests, and turning a live stream into a capture) ---------------------------------------


def _ip_checksum(header: bytes) -> int:
    s = sum(struct.unpack(f">{len(header) // 2}H", header))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return ~s & 0xFFFF


def udp_frames(payload: bytes, *, src: str, dst: str, src_port: int, dst_port: int, ident: int = 0,
               mtu: int = 1500) -> list[bytes]:
    """Ethernet/IPv4/UDP frames carrying ``payload``, fragmented at ``mtu`` as a sensor's stack would."""
    udp = struct.pack(">HHHH", src_port, dst_port, 8 + len(payload), 0) + payload
    s, d = bytes(int(x) for x in src.split(".")), bytes(int(x) for x in dst.split("."))
    step = (mtu - 20) // 8 * 8
    frames = []
    for off in range(0, len(udp), step):
        chunk = udp[off:off + step]
        more = off + step < len(udp)
        flags = (0x2000 if more else 0) | (off // 8)
        hdr = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(chunk), ident & 0xFFFF, flags, 64, _IP_UDP, 0, s, d)
        hdr = hdr[:10] + struct.pack(">H", _ip_checksum(hdr)) + hdr[12:]
        eth = bytes.fromhex("ffffffffffff") + bytes.fromhex("60766a000001") + struct.pack(">H", _ETH_IPV4)
        frames.append(eth + hdr + chunk)
    return frames


def _frames_of(packets, *, dst_port, src_port, src, dst) -> Iterator[tuple[float, bytes]]:
    for i, (ts, payload) in enumerate(packets):
        for frame in udp_frames(payload, src=src, dst=dst, src_port=src_port or dst_port, dst_port=dst_port, ident=i):
            yield ts, frame


def write_pcap(path: str | Path, packets: Iterable[tuple[float, bytes]], *, dst_port: int, src_port: int | None = None,
               src: str = "192.168.1.201", dst: str = "192.168.1.100", nanoseconds: bool = True,
               big_endian: bool = False) -> int:
    """Write (capture time s, UDP payload) pairs as a classic libpcap file (Ethernet); returns frames written."""
    e = ">" if big_endian else "<"
    scale = 1_000_000_000 if nanoseconds else 1_000_000
    n = 0
    with Path(path).open("wb") as f:
        f.write(struct.pack(e + "IHHiIII", _MAGIC_NS if nanoseconds else _MAGIC_US, 2, 4, 0, 0, 65535,
                            LINKTYPE_ETHERNET))
        for ts, frame in _frames_of(packets, dst_port=dst_port, src_port=src_port, src=src, dst=dst):
            ticks = round(ts * scale)
            f.write(struct.pack(e + "IIII", ticks // scale, ticks % scale, len(frame), len(frame)))
            f.write(frame)
            n += 1
    return n


def _pcapng_block(btype: int, content: bytes) -> bytes:
    content += b"\0" * (-len(content) % 4)
    return struct.pack("<II", btype, 12 + len(content)) + content + struct.pack("<I", 12 + len(content))


def write_pcapng(path: str | Path, packets: Iterable[tuple[float, bytes]], *, dst_port: int,
                 src_port: int | None = None, src: str = "192.168.1.201", dst: str = "192.168.1.100") -> int:
    """The pcapng twin of ``write_pcap``: one section, one Ethernet interface with nanosecond times."""
    n = 0
    with Path(path).open("wb") as f:
        f.write(_pcapng_block(_PCAPNG_SHB, struct.pack("<IHHq", _PCAPNG_BOM, 1, 0, -1)))
        tsresol = struct.pack("<HHB", 9, 1, 9) + b"\0\0\0" + struct.pack("<HH", 0, 0)
        f.write(_pcapng_block(1, struct.pack("<HHI", LINKTYPE_ETHERNET, 0, 65535) + tsresol))
        for ts, frame in _frames_of(packets, dst_port=dst_port, src_port=src_port, src=src, dst=dst):
            ticks = round(ts * 1e9)
            f.write(_pcapng_block(6, struct.pack("<IIIII", 0, ticks >> 32, ticks & 0xFFFFFFFF, len(frame),
                                                 len(frame)) + frame))
            n += 1
    return n
