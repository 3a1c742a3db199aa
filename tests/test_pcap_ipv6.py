"""IPv6 UDP datagrams are read like IPv4 ones: every link type, option headers, fragments, counts."""

from __future__ import annotations

import itertools
import random
import struct
import subprocess
from pathlib import Path

import dpkt
import numpy as np
import pytest

from dustdata.formats.pcap.constants import LINKTYPE_ETHERNET, LINKTYPE_IPV6, LINKTYPE_LOOP, LINKTYPE_NULL
from dustdata.formats.pcap.read import iter_datagrams
from dustdata.formats.pcap.records import CaptureStats, Datagram
from dustdata.formats.pcap.write import write_capture, write_records
from dustdata.sources.ouster_pcap import PcapSource

from conftest import DUAL_STEM, OUSTER_DATA
from ouster_util import real_packets, stream

T0 = 1_700_000_000_123_456_000
SRC = bytes.fromhex("fe800000000000000000000000000002")
DST = bytes.fromhex("fe800000000000000000000000000001")


def sample() -> list[Datagram]:
    rng = random.Random(6)
    sizes = [0, 1, 8, 48, 1431, 1432, 1433, 2900, 8448, 16640, 65000]
    return [Datagram(T0 + i * 1000, 7502 + i % 2, 7502 + i % 2, rng.randbytes(size)) for i, size in enumerate(sizes)]


def read_all(path: Path) -> tuple[list[Datagram], CaptureStats]:
    stats = CaptureStats()
    return list(iter_datagrams(path, stats)), stats


def ones_complement_sum(data: bytes) -> int:
    data += b"\0" * (len(data) % 2)
    total = sum(struct.unpack(f">{len(data) // 2}H", data))
    while total > 0xFFFF:
        total = (total & 0xFFFF) + (total >> 16)
    return total


def ipv6(next_header: int, payload: bytes, *, length: int | None = None) -> bytes:
    size = len(payload) if length is None else length
    return struct.pack(">IHBB", 6 << 28, size, next_header, 64) + SRC + DST + payload


def udp(payload: bytes, port: int = 7502) -> bytes:
    return struct.pack(">HHHH", port, port, 8 + len(payload), 0) + payload


def ethernet6(packet: bytes) -> bytes:
    return b"\x02\0\0\0\0\1\xbc\x0f\xa7\0\0\2\x86\xdd" + packet


def fragment(data: bytes, start: int, end: int, ident: int, *, more: bool) -> bytes:
    header = struct.pack(">BxHI", 17, start | int(more), ident)
    return ipv6(44, header + data[start:end])


@pytest.mark.parametrize("fmt", ["pcap", "pcap-ns", "pcapng"])
@pytest.mark.parametrize("link", ["ethernet", "vlan", "sll", "raw"])
@pytest.mark.parametrize("mtu", [None, 1500, 1280])
def test_ipv6_round_trips_like_ipv4(tmp_path: Path, fmt: str, link: str, mtu: int | None) -> None:
    datagrams = sample()
    path4, path6 = tmp_path / "v4.cap", tmp_path / "v6.cap"
    write_capture(path4, datagrams, fmt=fmt, link=link, mtu=mtu)  # type: ignore[arg-type]
    write_capture(path6, datagrams, fmt=fmt, link=link, mtu=mtu, ip_version=6)  # type: ignore[arg-type]
    (got4, stats4), (got6, stats6) = read_all(path4), read_all(path6)
    assert got6 == got4
    assert [(d.src_port, d.dst_port, d.payload) for d in got6] == [
        (d.src_port, d.dst_port, d.payload) for d in datagrams
    ]
    assert stats6.ipv6_datagrams == stats6.udp_datagrams == len(datagrams)
    assert stats4.ipv6_datagrams == 0
    assert stats6.non_udp == stats6.malformed == stats6.incomplete_fragments == 0
    if mtu is None:
        assert stats6.fragments == stats6.reassembled == 0
    else:
        big = sum(8 + len(d.payload) > mtu - 40 for d in datagrams)
        assert stats6.reassembled == big
        assert stats6.fragments > big


def test_written_ipv6_is_valid(tmp_path: Path) -> None:
    """dpkt parses what is written; UDP checksums (mandatory over IPv6) verify; fragments hold 8-byte multiples."""
    path = tmp_path / "v6.pcap"
    write_capture(path, sample(), mtu=1500, ip_version=6)
    with path.open("rb") as file:
        frames = [bytes(frame) for _, frame in dpkt.pcap.Reader(file)]
    whole = [frame for frame in frames if dpkt.ethernet.Ethernet(frame).data.nxt == 17]
    assert len(whole) == 7  # payloads up to 1432 bytes fit a 1500-byte packet
    for frame in whole:
        packet = frame[14:]
        segment = packet[40:]
        pseudo = packet[8:40] + struct.pack(">I3xB", len(segment), 17)
        assert ones_complement_sum(pseudo + segment) == 0xFFFF
    pieces = [frame for frame in frames if frame[14 + 6] == 44]
    assert pieces
    for frame in pieces:
        more = frame[14 + 40 + 3] & 1
        assert len(frame) <= 14 + 1500
        assert not more or (len(frame) - 14 - 48) % 8 == 0


def test_option_headers_out_of_order_fragments_and_what_is_not_udp(tmp_path: Path) -> None:
    payload = bytes(range(256)) * 12
    data = udp(payload)
    hop_by_hop = bytes([60, 0]) + bytes(6)  # then destination options
    destination = bytes([17, 1]) + bytes(14)  # 16 bytes, then UDP
    frames = [
        ethernet6(ipv6(0, hop_by_hop + destination + udp(b"behind options"))),
        ethernet6(fragment(data, 1448, len(data), 7, more=False)),  # the last piece first
        ethernet6(ipv6(6, bytes(20))),  # TCP
        ethernet6(fragment(data, 0, 1448, 7, more=True)),
        ethernet6(ipv6(17, udp(b"cut"), length=400)),  # claims more than the record holds
        ethernet6(ipv6(44, struct.pack(">BxHI", 6, 1, 9) + bytes(16))),  # a fragment of TCP
        ethernet6(ipv6(59, b"")),  # no next header
        ethernet6(ipv6(17, udp(b"plain"))),
    ]
    path = tmp_path / "mixed6.pcap"
    write_records(path, [(T0, frame) for frame in frames], linktype=LINKTYPE_ETHERNET)
    datagrams, stats = read_all(path)
    assert [d.payload for d in datagrams] == [b"behind options", payload, b"plain"]
    assert stats.ipv6_datagrams == 3
    assert stats.reassembled == 1
    assert stats.non_udp == 3
    assert stats.malformed == 1


@pytest.mark.parametrize(
    ("linktype", "prefix"),
    [
        (LINKTYPE_IPV6, b""),
        (LINKTYPE_NULL, struct.pack("<I", 24)),  # OpenBSD, NetBSD
        (LINKTYPE_NULL, struct.pack(">I", 28)),  # FreeBSD, written big-endian
        (LINKTYPE_NULL, struct.pack("<I", 30)),  # macOS
        (LINKTYPE_LOOP, struct.pack(">I", 24)),
        (LINKTYPE_NULL, struct.pack("<I", 2)),  # and IPv4 still
    ],
)
def test_ipv6_under_every_ip_link_type(tmp_path: Path, linktype: int, prefix: bytes) -> None:
    if prefix == struct.pack("<I", 2):
        packet = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 28 + 5, 1, 0, 64, 17, 0, bytes(4), bytes(4)) + udp(b"hello")
    else:
        packet = ipv6(17, udp(b"hello"))
    path = tmp_path / "link.pcap"
    write_records(path, [(T0, prefix + packet), (T0, prefix + b"\x60" + bytes(3))], linktype=linktype)
    datagrams, stats = read_all(path)
    assert [d.payload for d in datagrams] == [b"hello"]
    assert stats.ipv6_datagrams == (0 if prefix == struct.pack("<I", 2) else 1)


def test_ipv4_and_ipv6_interleaved_keep_capture_order(tmp_path: Path) -> None:
    """The window path takes the IPv4 records, the general path the IPv6 ones between them, in order."""
    datagrams = sample()
    over_ipv6 = [d._replace(src_port=9000, dst_port=9000) for d in datagrams]
    v4, v6 = tmp_path / "a.pcap", tmp_path / "b.pcap"
    write_capture(v4, datagrams, mtu=1500)
    write_capture(v6, over_ipv6, mtu=1500, ip_version=6)

    def records(path: Path) -> list[bytes]:
        with path.open("rb") as file:
            return [bytes(frame) for _, frame in dpkt.pcap.Reader(file)]

    pairs = itertools.zip_longest(records(v4), records(v6))
    mixed = [frame for pair in pairs for frame in pair if frame is not None]
    path = tmp_path / "mixed.pcap"
    write_records(path, [(T0, frame) for frame in mixed], linktype=LINKTYPE_ETHERNET)
    got, stats = read_all(path)
    assert [d.payload for d in got if d.dst_port == 9000] == [d.payload for d in datagrams]
    assert [d.payload for d in got if d.dst_port != 9000] == [d.payload for d in datagrams]
    assert stats.ipv6_datagrams == len(datagrams)


def lidar_datagrams() -> list[Datagram]:
    info, packets = real_packets(DUAL_STEM)
    return [
        Datagram(T0 + index * 1_562_500, 7502, 7502, packet)
        for index, packet in enumerate(stream(info, packets, [40, 41, 42]))
    ]


@pytest.mark.parametrize("mtu", [None, 1500])
def test_an_ipv6_lidar_capture_decodes_like_the_ipv4_one(tmp_path: Path, mtu: int | None) -> None:
    datagrams = lidar_datagrams()
    v4, v6 = tmp_path / "v4.pcap", tmp_path / "v6.pcap"
    write_capture(v4, datagrams, mtu=mtu)
    write_capture(v6, datagrams, mtu=mtu, ip_version=6)
    meta = OUSTER_DATA / f"{DUAL_STEM}.json"
    ipv6_source = PcapSource(v6, meta=meta)
    frames4, frames6 = list(PcapSource(v4, meta=meta).frames("r")), list(ipv6_source.frames("r"))
    assert [f.frame_id for f in frames6] == [40, 41, 42]
    assert ipv6_source.capture_stats.ipv6_datagrams == len(datagrams)
    for ours, expected in zip(frames6, frames4, strict=True):
        for name, values in expected.points.items():
            np.testing.assert_array_equal(ours.points[name], values, err_msg=name)


VENDOR_RANGES = r"""
import sys
import numpy as np
from ouster.sdk import core, pcap
from ouster.sdk._bindings.client import FrameBatcher
source = pcap.PcapPacketSource(sys.argv[1], meta=[sys.argv[2]])
info = source.sensor_info[0]
batcher, frame, out = FrameBatcher(info), core.LidarFrame(info), {}
for _, packet in source:
    if isinstance(packet, core.LidarPacket) and batcher.batch(packet, frame):
        out[f"range_{len(out)}"] = core.destagger(info, frame.field("RANGE"))
        frame = core.LidarFrame(info)
np.savez(sys.argv[3], **out)
"""


@pytest.mark.ouster_sdk
def test_an_ipv6_capture_decodes_like_ouster_sdk(tmp_path: Path, ouster_python: Path) -> None:
    """ouster-sdk reads unfragmented IPv6 (not fragmented IPv6): the same sweeps as ours."""
    capture, dump = tmp_path / "v6.pcap", tmp_path / "sdk.npz"
    write_capture(capture, lidar_datagrams(), mtu=None, ip_version=6)
    meta = OUSTER_DATA / f"{DUAL_STEM}.json"
    subprocess.run(
        [str(ouster_python), "-c", VENDOR_RANGES, str(capture), str(meta), str(dump)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    reference = np.load(dump)
    frames = list(PcapSource(capture, meta=meta).frames("r"))
    assert len(reference.files) >= 2
    for index in range(len(reference.files)):
        points = frames[index].points
        first = points["echo"] == 0
        image = np.zeros_like(reference[f"range_{index}"])
        image[points["ring"][first], points["column"][first]] = points["range_mm"][first]
        np.testing.assert_array_equal(image, reference[f"range_{index}"])
