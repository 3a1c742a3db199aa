"""Tests of the capture reader and writer against real captures, dpkt and hand-built frames."""

from __future__ import annotations

import random
import struct
import tracemalloc
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Literal, cast

import dpkt
import numpy as np
import pytest
from test_pcap_fuzz import general_path_only

from dustdata.errors import CaptureError
from dustdata.formats.pcap import windows as pcap_batch
from dustdata.formats.pcap.constants import (
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_LOOP,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
)
from dustdata.formats.pcap.read import iter_capture_records, iter_datagram_batches, iter_datagrams
from dustdata.formats.pcap.reassembly import MAX_PENDING_REASSEMBLIES, REASSEMBLY_TIMEOUT_NS
from dustdata.formats.pcap.records import CaptureStats, Datagram
from dustdata.formats.pcap.write import ipv4_checksum, write_capture, write_records

OUSTER = Path(__file__).resolve().parents[2] / "shared" / "data" / "ouster"
OS0_32 = OUSTER / "OS-0-32-U1_v2.2.0_1024x10.pcap"
OS0_128 = OUSTER / "OS-0-128-U1_v2.3.0_1024x10.pcap"
OS1_32 = OUSTER / "OS-1-32-G_v2.1.1_1024x10.pcap"
if TYPE_CHECKING:
    from collections.abc import Iterator

Container = Literal["pcap-ns", "pcapng"]
T0 = 1_700_000_000_123_456_789


# ----------------------------------------------------------------------------- helpers


def sample_datagrams() -> list[Datagram]:
    """Payload sizes around every fragmentation boundary, two ports, distinct bytes."""
    sizes = [0, 1, 7, 8, 17, 48, 1471, 1472, 1473, 1480, 2952, 2953, 6464, 8448, 65507]
    rng = random.Random(7)
    return [
        Datagram(T0 + i * 1_000_001, 7502 + i % 2, 7502 + i % 2, rng.randbytes(size)) for i, size in enumerate(sizes)
    ]


def floored_to_us(datagrams: list[Datagram]) -> list[Datagram]:
    return [Datagram(d.timestamp_ns // 1000 * 1000, d.src_port, d.dst_port, d.payload) for d in datagrams]


def udp(payload: bytes, src_port: int = 7502, dst_port: int = 7502, length: int | None = None) -> bytes:
    return struct.pack(">HHHH", src_port, dst_port, 8 + len(payload) if length is None else length, 0) + payload


def ipv4(
    data: bytes,
    *,
    ident: int = 1,
    flags_offset: int = 0,
    proto: int = 17,
    options: bytes = b"",
    total: int | None = None,
) -> bytes:
    ihl = 5 + len(options) // 4
    length = ihl * 4 + len(data) if total is None else total
    header = struct.pack(
        ">BBHHHBBH4s4s", 0x40 | ihl, 0, length, ident, flags_offset, 64, proto, 0, b"\xa9\xfe\0\2", b"\xa9\xfe\0\1"
    )
    header += options
    return header[:10] + struct.pack(">H", ipv4_checksum(header)) + header[12:] + data


def ethernet(packet: bytes, ethertype: int = 0x0800, tags: tuple[int, ...] = ()) -> bytes:
    vlan = b"".join(struct.pack(">HH", tpid, 5) for tpid in tags)
    return b"\x02\0\0\0\0\1\xbc\x0f\xa7\0\0\2" + vlan + struct.pack(">H", ethertype) + packet


def fragments(payload: bytes, ident: int, pieces: list[tuple[int, int]], total_last: bool = True) -> list[bytes]:
    """IPv4 fragments of udp(payload) covering byte ranges (start, end); MF set unless end is the end."""
    data = udp(payload)
    frames = []
    for start, end in pieces:
        more = 0 if (end == len(data) and total_last) else 0x2000
        frames.append(ethernet(ipv4(data[start:end], ident=ident, flags_offset=more | start // 8)))
    return frames


def read_all(path: Path) -> tuple[list[Datagram], CaptureStats]:
    stats = CaptureStats()
    return list(iter_datagrams(path, stats)), stats


def pcapng_block(order: str, block_type: int, body: bytes) -> bytes:
    body += b"\0" * (-len(body) % 4)
    return struct.pack(order + "II", block_type, len(body) + 12) + body + struct.pack(order + "I", len(body) + 12)


def pcapng_shb(order: str) -> bytes:
    return pcapng_block(order, 0x0A0D0D0A, struct.pack(order + "IHHq", 0x1A2B3C4D, 1, 0, -1))


def pcapng_idb(order: str, linktype: int, *, options: bytes = b"", snaplen: int = 0) -> bytes:
    return pcapng_block(order, 1, struct.pack(order + "HHI", linktype, 0, snaplen) + options)


def pcapng_option(order: str, code: int, value: bytes) -> bytes:
    return struct.pack(order + "HH", code, len(value)) + value + b"\0" * (-len(value) % 4)


def pcapng_epb(order: str, interface: int, units: int, frame: bytes) -> bytes:
    header = struct.pack(order + "IIIII", interface, units >> 32, units & 0xFFFFFFFF, len(frame), len(frame))
    return pcapng_block(order, 6, header + frame)


# ----------------------------------------------------------------------------- real captures


@pytest.mark.parametrize(
    ("path", "lidar_size", "imu_count"),
    [(OS0_32, 8448, 10), (OS0_128, 8448, 10), (OS1_32, 6464, 0)],
)
def test_real_ouster_captures(path: Path, lidar_size: int, imu_count: int) -> None:
    datagrams, stats = read_all(path)
    lidar = [d for d in datagrams if d.dst_port == 7502]
    imu = [d for d in datagrams if d.dst_port == 7503]
    assert len(lidar) == 64
    assert {len(d.payload) for d in lidar} == {lidar_size}
    assert len(imu) == imu_count
    assert all(len(d.payload) == 48 for d in imu)
    assert stats.records == stats.udp_datagrams == 64 + imu_count
    assert stats.fragments == stats.non_udp == stats.malformed == 0
    assert not stats.truncated
    assert stats.bytes_read == path.stat().st_size


def test_real_capture_matches_dpkt() -> None:
    """Payloads, ports and timestamps equal what dpkt's packet objects give."""
    with OS0_32.open("rb") as file:
        expected = []
        for ts, frame in dpkt.pcap.Reader(file):
            datagram = dpkt.ethernet.Ethernet(frame).data.data
            expected.append((round(ts * 1e6) * 1000, datagram.sport, datagram.dport, bytes(datagram.data)))
    got = [(d.timestamp_ns, d.src_port, d.dst_port, d.payload) for d in iter_datagrams(OS0_32)]
    assert got == expected


def test_real_capture_round_trips_fragmented_at_every_variant(tmp_path: Path) -> None:
    original = list(iter_datagrams(OS0_32))
    for fmt in ("pcap", "pcap-ns", "pcapng"):
        path = tmp_path / f"os0.{fmt}"
        write_capture(path, original, fmt=fmt, link="vlan")
        datagrams, stats = read_all(path)
        assert datagrams == original  # the sample's timestamps are whole microseconds
        assert stats.reassembled == 64
        assert stats.fragments == 64 * 6  # 8456 UDP bytes in 1480-byte pieces
        assert stats.records == 64 * 6 + 10


# ----------------------------------------------------------------------------- writer round trips


@pytest.mark.parametrize("fmt", ["pcap", "pcap-ns", "pcapng"])
@pytest.mark.parametrize("byte_order", ["<", ">"])
@pytest.mark.parametrize("link", ["ethernet", "vlan", "sll", "raw"])
@pytest.mark.parametrize("mtu", [None, 1500, 576])
def test_round_trip(tmp_path: Path, fmt: str, byte_order: str, link: str, mtu: int | None) -> None:
    original = sample_datagrams()
    path = tmp_path / "capture"
    # a jumbo frame of the largest UDP datagram is longer than the default snaplen of 65535
    write_capture(path, original, fmt=fmt, byte_order=byte_order, link=link, mtu=mtu, snaplen=1 << 18)  # type: ignore[arg-type]
    datagrams, stats = read_all(path)
    assert datagrams == (floored_to_us(original) if fmt == "pcap" else original)
    assert stats.udp_datagrams == len(original)
    assert stats.incomplete_fragments == stats.non_udp == stats.malformed == 0
    if mtu is None:
        assert stats.fragments == 0
        assert stats.records == len(original)
    else:
        step = (mtu - 20) // 8 * 8
        expected = [-(-(8 + len(d.payload)) // step) for d in original]
        assert stats.records == sum(expected)
        assert stats.reassembled == sum(1 for count in expected if count > 1)


@pytest.mark.parametrize("fmt", ["pcap", "pcap-ns", "pcapng"])
@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_written_captures_parse_with_dpkt(tmp_path: Path, fmt: str, byte_order: str) -> None:
    """An independent parser sees valid IPv4 fragments: checksums, 8-byte multiples, ids, MF."""
    original = sample_datagrams()
    path = tmp_path / "capture"
    write_capture(path, original, fmt=fmt, byte_order=byte_order, mtu=1500)  # type: ignore[arg-type]
    with path.open("rb") as file:
        reader = dpkt.pcapng.Reader(file) if fmt == "pcapng" else dpkt.pcap.Reader(file)
        assert reader.datalink() == dpkt.pcap.DLT_EN10MB
        packets = [dpkt.ethernet.Ethernet(frame).data for _, frame in reader]
    by_id: dict[int, list[dpkt.ip.IP]] = {}
    for packet in packets:
        raw = bytes(packet)
        assert ipv4_checksum(raw[:20]) == 0  # a header with a correct checksum sums to 0xFFFF
        assert packet.src == bytes([169, 254, 0, 2])
        assert packet.dst == bytes([169, 254, 0, 1])
        by_id.setdefault(packet.id, []).append(packet)
    assert sorted(by_id) == list(range(len(original)))
    for ident, datagram in enumerate(original):
        pieces = by_id[ident]
        assert [p.offset for p in pieces] == sorted(p.offset for p in pieces)
        assert all(p.mf for p in pieces[:-1])
        assert not pieces[-1].mf
        assert all(len(p.data if isinstance(p.data, bytes) else bytes(p.data)) % 8 == 0 for p in pieces[:-1])
        assert all(p.len <= 1500 for p in pieces)
        whole = b"".join(p.data if isinstance(p.data, bytes) else bytes(p.data) for p in pieces)
        assert whole[8:] == datagram.payload
        assert struct.unpack(">HHH", whole[:6]) == (datagram.src_port, datagram.dst_port, 8 + len(datagram.payload))


def test_writer_is_deterministic_and_atomic(tmp_path: Path) -> None:
    first, second = tmp_path / "a.pcap", tmp_path / "b.pcap"
    write_capture(first, sample_datagrams(), fmt="pcapng")
    write_capture(second, sample_datagrams(), fmt="pcapng")
    assert first.read_bytes() == second.read_bytes()

    def datagrams_then_failure() -> Iterator[Datagram]:
        yield from sample_datagrams()
        raise RuntimeError("source broke")

    with pytest.raises(RuntimeError, match="source broke"):
        write_capture(first, datagrams_then_failure())
    assert first.read_bytes() == second.read_bytes()  # the old file is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pcap", "b.pcap"]  # no temp files left


def test_writer_pads_short_ethernet_frames_and_reader_strips_padding(tmp_path: Path) -> None:
    path = tmp_path / "short.pcap"
    write_capture(path, [Datagram(T0, 1, 2, b"abc")], mtu=None)
    ((_, _, frame),) = iter_capture_records(path)
    assert len(frame) == 60
    assert [d.payload for d in iter_datagrams(path)] == [b"abc"]


def test_writer_rejects_what_ipv4_cannot_carry(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not fit"):
        write_capture(tmp_path / "x.pcap", [Datagram(T0, 1, 2, bytes(65508))])
    with pytest.raises(ValueError, match="mtu"):
        write_capture(tmp_path / "x.pcap", [], mtu=27)
    with pytest.raises(ValueError, match="timestamp"):
        write_capture(tmp_path / "x.pcap", [Datagram(-1, 1, 2, b"")])
    assert list(tmp_path.iterdir()) == []


def test_snaplen_cut_packets_are_counted_malformed(tmp_path: Path) -> None:
    path = tmp_path / "cut.pcap"
    write_capture(path, [Datagram(T0, 1, 2, bytes(1000)), Datagram(T0, 1, 2, b"ok")], mtu=None, snaplen=200)
    datagrams, stats = read_all(path)
    assert [d.payload for d in datagrams] == [b"ok"]
    assert stats.malformed == 1


# ----------------------------------------------------------------------------- fragment reassembly


def fragmented_records(tmp_path: Path, datagrams: list[Datagram]) -> list[tuple[int, bytes]]:
    path = tmp_path / "source.pcap"
    write_capture(path, datagrams, fmt="pcap-ns", mtu=1500)
    return [(ts, frame) for ts, _, frame in iter_capture_records(path)]


def group_by_ip_id(records: list[tuple[int, bytes]]) -> list[list[tuple[int, bytes]]]:
    groups: dict[int, list[tuple[int, bytes]]] = {}
    for record in records:
        groups.setdefault(struct.unpack_from(">H", record[1], 18)[0], []).append(record)
    return list(groups.values())


@pytest.fixture(params=["pcap-ns", "pcapng"])
def container(request: pytest.FixtureRequest) -> Container:
    """Both datagram loops: classic pcap's fused one and the general one (with inlined runs) pcapng takes."""
    return cast("Container", request.param)


def test_shuffled_and_duplicated_fragments(tmp_path: Path, container: Container) -> None:
    original = sample_datagrams()
    rng = random.Random(3)
    records: list[tuple[int, bytes]] = []
    for group in group_by_ip_id(fragmented_records(tmp_path, original)):
        shuffled = group[:]
        rng.shuffle(shuffled)
        if len(group) > 1:  # duplicate some fragment, before the one that completes the set
            shuffled.insert(rng.randrange(len(shuffled)), rng.choice(shuffled[:-1]))
        records += shuffled
    path = tmp_path / "shuffled.pcap"
    write_records(path, records, linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert datagrams == original
    assert stats.incomplete_fragments == 0


def test_interleaved_fragment_sets(tmp_path: Path, container: Container) -> None:
    original = [Datagram(T0, 7502, 7502, bytes([n]) * 8448) for n in range(4)]
    groups = group_by_ip_id(fragmented_records(tmp_path, original))
    records = [record for layer in zip(*groups, strict=True) for record in layer]  # round robin
    path = tmp_path / "interleaved.pcap"
    write_records(path, records, linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert sorted(d.payload for d in datagrams) == [d.payload for d in original]
    assert stats.reassembled == 4


def test_missing_fragment_drops_only_its_datagram(tmp_path: Path, container: Container) -> None:
    original = sample_datagrams()
    groups = group_by_ip_id(fragmented_records(tmp_path, original))
    victim = next(i for i, group in enumerate(groups) if len(group) >= 3)
    del groups[victim][1]
    path = tmp_path / "lossy.pcap"
    write_records(path, [r for g in groups for r in g], linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert datagrams == original[:victim] + original[victim + 1 :]
    assert stats.incomplete_fragments == 1


def test_duplicate_after_completion_is_an_incomplete_set(tmp_path: Path, container: Container) -> None:
    original = [Datagram(T0, 1, 2, bytes(3000))]
    records = fragmented_records(tmp_path, original)
    path = tmp_path / "late-duplicate.pcap"
    write_records(path, [*records, records[0]], linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert datagrams == original
    assert stats.incomplete_fragments == 1


def test_overlapping_fragments_and_holes(tmp_path: Path, container: Container) -> None:
    payload = bytes(range(256)) * 10  # 2568 UDP bytes
    overlapping = fragments(payload, 7, [(0, 1200), (800, 2000), (1600, 2568)])
    with_hole = fragments(payload, 8, [(0, 800), (1600, 2568)])
    path = tmp_path / "overlap.pcap"
    write_records(path, [(T0, f) for f in overlapping + with_hole], linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert [d.payload for d in datagrams] == [payload]
    assert stats.incomplete_fragments == 1
    assert stats.fragments == 5


def test_last_fragment_first(tmp_path: Path, container: Container) -> None:
    payload = bytes(range(200)) * 20
    frames = fragments(payload, 9, [(0, 1480), (1480, 2960), (2960, 4008)])
    path = tmp_path / "reverse.pcap"
    write_records(
        path, [(T0 + i, f) for i, f in enumerate(reversed(frames))], linktype=LINKTYPE_ETHERNET, fmt=container
    )
    datagrams, _ = read_all(path)
    assert datagrams == [Datagram(T0 + 2, 7502, 7502, payload)]  # stamped with the completing record


def test_pending_reassemblies_are_bounded(tmp_path: Path, container: Container) -> None:
    count = MAX_PENDING_REASSEMBLIES * 3
    starts = [fragments(bytes(3000), ident, [(0, 1480)])[0] for ident in range(count)]
    path = tmp_path / "starts.pcap"
    complete = fragments(bytes(100), 60000, [(0, 56), (56, 108)])
    write_records(path, [(T0, f) for f in [*starts, *complete]], linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert [len(d.payload) for d in datagrams] == [100]
    assert stats.incomplete_fragments == count


def test_stale_fragment_sets_expire(tmp_path: Path, container: Container) -> None:
    """A set older than the reassembly timeout is dropped when a new one starts, even below the bound."""
    first = fragments(bytes(3000), 1, [(0, 1480)])[0]
    later = fragments(bytes(3000), 1, [(1480, 2960), (2960, 3008)])
    late = T0 + REASSEMBLY_TIMEOUT_NS + 1
    fresh = fragments(bytes(3000), 2, [(0, 1480), (1480, 2960), (2960, 3008)])
    records = [(T0, first), (late, fresh[0]), *((late, f) for f in later), *((late, f) for f in fresh[1:])]
    path = tmp_path / "stale.pcap"
    write_records(path, records, linktype=LINKTYPE_ETHERNET, fmt=container)
    datagrams, stats = read_all(path)
    assert len(datagrams) == 1  # id 1 expired before its rest arrived; id 2 completed
    assert stats.incomplete_fragments == 2  # the expired set and the rest of id 1 never completing


def test_bad_fragment_lengths_are_malformed(tmp_path: Path, container: Container) -> None:
    data = udp(bytes(100))
    odd = ethernet(ipv4(data[:13], ident=3, flags_offset=0x2000))  # non-final fragment not a multiple of 8
    beyond = ethernet(ipv4(data, ident=4, flags_offset=8190))  # ends past 65535
    path = tmp_path / "bad.pcap"
    write_records(path, [(T0, odd), (T0, beyond)], linktype=LINKTYPE_ETHERNET, fmt=container)
    _, stats = read_all(path)
    assert stats.malformed == 2
    assert stats.fragments == 2


# ----------------------------------------------------------------------------- link and network layers


def test_link_layers(tmp_path: Path) -> None:
    packet = ipv4(udp(b"payload"))
    cases = {
        LINKTYPE_ETHERNET: [
            ethernet(packet),
            ethernet(packet, tags=(0x8100,)),
            ethernet(packet, tags=(0x88A8, 0x8100)),
            ethernet(packet, tags=(0x9100, 0x9100, 0x8100)),
        ],
        LINKTYPE_LINUX_SLL: [struct.pack(">HHH8sH", 0, 1, 6, b"\xbc\x0f\xa7\0\0\2", 0x0800) + packet],
        LINKTYPE_LINUX_SLL2: [struct.pack(">HHIHBB8s", 0x0800, 0, 3, 1, 0, 6, b"\xbc\x0f\xa7\0\0\2") + packet],
        LINKTYPE_RAW: [packet],
        LINKTYPE_IPV4: [packet],
        LINKTYPE_NULL: [b"\2\0\0\0" + packet, b"\0\0\0\2" + packet],
        LINKTYPE_LOOP: [b"\0\0\0\2" + packet],
    }
    for linktype, frames in cases.items():
        path = tmp_path / f"link{linktype}.pcap"
        write_records(path, [(T0, frame) for frame in frames], linktype=linktype)
        datagrams, stats = read_all(path)
        assert [d.payload for d in datagrams] == [b"payload"] * len(frames), linktype
        assert stats.non_udp == 0


def test_non_ipv4_and_non_udp_are_counted_and_skipped(tmp_path: Path) -> None:
    good = ethernet(ipv4(udp(b"x")))
    frames = [
        ethernet(bytes(28), ethertype=0x0806),  # ARP
        ethernet(bytes(40), ethertype=0x86DD),  # IPv6
        ethernet(ipv4(bytes(20), proto=6)),  # TCP
        ethernet(ipv4(bytes(8), proto=1)),  # ICMP
        ethernet(b"\x60" + bytes(39)),  # IPv6 version nibble under an IPv4 ethertype
        ethernet(b"", tags=(0x8100,))[:-2],  # tag with nothing after it
        b"\1\2\3",  # shorter than an Ethernet header
        good,
    ]
    path = tmp_path / "mixed.pcap"
    write_records(path, [(T0, f) for f in frames], linktype=LINKTYPE_ETHERNET)
    datagrams, stats = read_all(path)
    assert [d.payload for d in datagrams] == [b"x"]
    assert stats.non_udp == len(frames) - 1
    raw = tmp_path / "raw6.pcap"
    write_records(raw, [(T0, b"\x60" + bytes(47)), (T0, ipv4(udp(b"y")))], linktype=LINKTYPE_RAW)
    datagrams, stats = read_all(raw)
    assert [d.payload for d in datagrams] == [b"y"]
    assert stats.non_udp == 1


def test_ip_options_udp_length_and_padding(tmp_path: Path) -> None:
    frames = [
        ethernet(ipv4(udp(b"with options"), options=b"\x94\x04\0\0" + b"\1\1\1\0")),  # router alert, NOPs
        ethernet(ipv4(udp(b"abcdef", length=8 + 3) + b"junk")),  # UDP length shorter than the IP payload
        ethernet(ipv4(udp(b"padded"))) + b"\0" * 20 + b"FCS!",  # padding and FCS after the IP datagram
        ethernet(ipv4(udp(b"lies", length=100))),  # UDP length beyond the IP payload
        ethernet(ipv4(udp(b"lies"), total=200)),  # IP total length beyond the frame
        ethernet(ipv4(udp(b"short"), total=10)),  # IP total length shorter than its header
        ethernet(ipv4(b"\0" * 4)),  # no room for a UDP header
    ]
    path = tmp_path / "headers.pcap"
    write_records(path, [(T0, f) for f in frames], linktype=LINKTYPE_ETHERNET)
    datagrams, stats = read_all(path)
    assert [d.payload for d in datagrams] == [b"with options", b"abc", b"padded"]
    assert stats.malformed == 4


# ----------------------------------------------------------------------------- pcapng specifics


@pytest.mark.parametrize("order", ["<", ">"])
def test_pcapng_interfaces_resolutions_and_block_kinds(tmp_path: Path, order: str) -> None:
    frame = ethernet(ipv4(udp(b"eth")))
    raw = ipv4(udp(b"raw"))
    nanosecond = pcapng_option(order, 9, b"\x09") + pcapng_option(order, 0, b"")
    binary = pcapng_option(order, 2, b"comment") + pcapng_option(order, 9, b"\x8a")  # 2^-10 s
    offset = pcapng_option(order, 14, struct.pack(order + "q", 1_000))  # +1000 s, microsecond default
    blob = (
        pcapng_shb(order)
        + pcapng_idb(order, 1, options=nanosecond)
        + pcapng_block(order, 4, b"\0\0\0\0")  # name resolution block: skipped
        + pcapng_idb(order, 101, options=binary)
        + pcapng_idb(order, 1, options=offset)
        + pcapng_epb(order, 0, T0, frame)
        + pcapng_epb(order, 1, 3 * 1024 + 512, raw)  # 3.5 s
        + pcapng_epb(order, 2, 5_000_000, frame)  # 5 s + 1000 s
        + pcapng_block(order, 3, struct.pack(order + "I", len(frame)) + frame)  # simple packet block
        + pcapng_block(order, 2, struct.pack(order + "HHIIII", 1, 0, 0, 7 * 1024, len(raw), len(raw)) + raw)
        + pcapng_block(order, 0x0BAD, b"custom")
    )
    path = tmp_path / "multi.pcapng"
    path.write_bytes(blob)
    datagrams, stats = read_all(path)
    assert [(d.timestamp_ns, d.payload) for d in datagrams] == [
        (T0, b"eth"),
        (3_500_000_000, b"raw"),
        (1_005_000_000_000, b"eth"),
        (1_005_000_000_000, b"eth"),  # simple packet blocks carry no time: the previous one's
        (7_000_000_000, b"raw"),
    ]
    assert stats.records == 5
    assert [linktype for _, linktype, _ in iter_capture_records(path)] == [1, 101, 1, 1, 101]


def test_pcapng_sections_may_change_byte_order(tmp_path: Path) -> None:
    frame = ethernet(ipv4(udp(b"s")))
    ns = pcapng_option(">", 9, b"\x09")
    blob = pcapng_shb("<") + pcapng_idb("<", 1) + pcapng_epb("<", 0, 5, frame)
    blob += pcapng_shb(">") + pcapng_idb(">", 1, options=ns) + pcapng_epb(">", 0, 7, frame)
    path = tmp_path / "sections.pcapng"
    path.write_bytes(blob)
    assert [d.timestamp_ns for d in iter_datagrams(path)] == [5000, 7]


def test_pcapng_unknown_interface_and_bad_lengths_are_errors(tmp_path: Path) -> None:
    frame = ethernet(ipv4(udp(b"s")))
    path = tmp_path / "bad.pcapng"
    path.write_bytes(pcapng_shb("<") + pcapng_idb("<", 1) + pcapng_epb("<", 1, 0, frame))
    with pytest.raises(CaptureError, match=r"bad\.pcapng: packet block at byte 48 names interface 1"):
        list(iter_datagrams(path))
    block = bytearray(pcapng_epb("<", 0, 0, frame))
    block[-4:] = struct.pack("<I", 999)
    path.write_bytes(pcapng_shb("<") + pcapng_idb("<", 1) + bytes(block))
    with pytest.raises(CaptureError, match="trailing length"):
        list(iter_datagrams(path))
    block[4:8] = struct.pack("<I", 13)
    path.write_bytes(pcapng_shb("<") + pcapng_idb("<", 1) + bytes(block))
    with pytest.raises(CaptureError, match="corrupt block at byte 48: length 13"):
        list(iter_datagrams(path))


# ----------------------------------------------------------------------------- damaged and foreign files


@pytest.mark.parametrize("fmt", ["pcap", "pcap-ns", "pcapng"])
def test_truncated_final_record(tmp_path: Path, fmt: str) -> None:
    original = sample_datagrams()[:9]  # the last one is 1480 bytes: two fragments
    whole = tmp_path / "whole"
    write_capture(whole, original, fmt=fmt, mtu=1500)  # type: ignore[arg-type]
    data = whole.read_bytes()
    # the final record (the 1-byte second fragment, padded to 60) is 76 bytes in pcap, 92 in pcapng;
    # a longer cut reaches into the first fragment as well
    for cut in (1, 10, 70, 200):
        path = tmp_path / f"cut{cut}"
        path.write_bytes(data[:-cut])
        stats = CaptureStats()
        with pytest.warns(UserWarning, match=rf"cut{cut}: truncated final record at byte \d+; ingesting what is whole"):
            datagrams = list(iter_datagrams(path, stats))
        assert stats.truncated
        assert datagrams == (floored_to_us(original) if fmt == "pcap" else original)[:8]
        assert stats.incomplete_fragments == (1 if cut < 76 else 0)  # the last datagram lost a fragment


def test_truncation_offset_is_where_the_record_starts(tmp_path: Path) -> None:
    path = tmp_path / "cut.pcap"
    write_capture(path, [Datagram(T0, 1, 2, b"a" * 100)] * 2, mtu=None)
    path.write_bytes(path.read_bytes()[:-5])
    record_bytes = 16 + 14 + 28 + 100
    with pytest.warns(UserWarning, match=f"truncated final record at byte {24 + record_bytes};"):
        assert len(list(iter_datagrams(path))) == 1


def test_absurd_record_length_is_corruption(tmp_path: Path) -> None:
    path = tmp_path / "corrupt.pcap"
    write_capture(path, [Datagram(T0, 1, 2, b"a")] * 3, mtu=None)
    data = bytearray(path.read_bytes())
    second = 24 + 16 + 60
    data[second + 8 : second + 12] = struct.pack("<I", 300_000)
    path.write_bytes(bytes(data))
    datagrams = iter_datagrams(path)
    assert next(datagrams).payload == b"a"
    with pytest.raises(CaptureError, match=rf"corrupt\.pcap: corrupt record at byte {second}: claims 300000 bytes"):
        next(datagrams)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"nope\.pcap: no such file"):
        iter_datagrams(tmp_path / "nope.pcap")  # raised at the call, before iteration


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match="is a directory"):
        iter_datagrams(tmp_path)


def test_garbage_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.pcap"
    path.write_bytes(b"this is a text file, not a capture\n" * 10)
    with pytest.raises(CaptureError, match=r"garbage\.pcap: not a pcap/pcapng capture"):
        iter_datagrams(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty file, not a pcap/pcapng capture"),
        (b"\xd4", "not a pcap/pcapng capture"),
        (b"\xd4\xc3\xb2\xa1\x02\x00", "truncated pcap file header"),
        (b"\x0a\x0d\x0d\x0a\x1c\x00", "truncated pcapng section header"),
        (b"\x0a\x0d\x0d\x0a\x1c\x00\x00\x00abcd", "bad pcapng byte-order magic"),
        (struct.pack("<IHHiIII", 0xA1B2C3D4, 3, 0, 0, 0, 65535, 1), "unsupported pcap version 3"),
        (struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 105), "link type 105 is not supported"),
    ],
)
def test_tiny_and_foreign_files(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "tiny.pcap"
    path.write_bytes(content)
    with pytest.raises(CaptureError, match=message):
        list(iter_datagrams(path))


def test_header_only_captures_are_empty(tmp_path: Path) -> None:
    for fmt in ("pcap", "pcap-ns", "pcapng"):
        path = tmp_path / f"empty.{fmt}"
        write_capture(path, [], fmt=fmt)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            datagrams, stats = read_all(path)
        assert datagrams == []
        assert not stats.truncated


def test_unsupported_link_type_records_are_still_listed(tmp_path: Path) -> None:
    path = tmp_path / "usb.pcap"
    write_records(path, [(T0, b"\1\2\3")], linktype=189)
    assert list(iter_capture_records(path)) == [(T0 // 1000 * 1000, 189, b"\1\2\3")]


@pytest.mark.parametrize("fmt", ["pcap", "pcapng"])
def test_memory_does_not_grow_with_capture_length(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fmt: Literal["pcap", "pcapng"]
) -> None:
    """Traced memory peaks the same for 10 and 40 sweeps: reading is windowed (small windows here)."""
    monkeypatch.setattr(pcap_batch, "WINDOW_RECORDS", 128)
    monkeypatch.setattr(pcap_batch, "RELEASE_BYTES", 1 << 20)
    sweep = list(iter_datagrams(OS0_32))
    peaks = []
    for sweeps in (10, 40):
        path = tmp_path / f"{sweeps}.{fmt}"
        datagrams = [Datagram(T0 + i, d.src_port, d.dst_port, d.payload) for i in range(sweeps) for d in sweep]
        write_capture(path, datagrams, fmt=fmt)
        tracemalloc.start()
        try:
            count = sum(1 for _ in iter_datagrams(path))
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert count == sweeps * 74
        peaks.append(peak)
    assert peaks[1] < 1.05 * peaks[0] + 64_000, peaks
    assert peaks[0] < 8_000_000, peaks  # a window, or a batch of datagrams


def test_fragment_runs_of_a_batch_reassemble_like_the_general_path(tmp_path: Path) -> None:
    """Lidar-sized datagrams at one MTU, IMU packets between them: payloads equal the original."""
    rng = random.Random(3)
    lidar = [Datagram(T0 + i, 7502, 7502, rng.randbytes(8448)) for i in range(40)]
    imu = [Datagram(T0 + 100 + i, 7503, 7503, rng.randbytes(48)) for i in range(5)]
    datagrams = lidar[:10] + imu[:2] + lidar[10:25] + imu[2:] + lidar[25:]
    path = tmp_path / "f.pcap"
    write_capture(path, datagrams, mtu=1500)
    stats = CaptureStats()
    lidar_payloads: list[bytes] = []
    for batch in iter_datagram_batches(path, stats):
        chosen = np.flatnonzero(batch.dst_port == 7502)
        lidar_payloads += [bytes(payload) for payload in batch.payloads(chosen)]
    assert lidar_payloads == [d.payload for d in lidar]
    assert stats.reassembled == 40
    assert [d.payload for d in iter_datagrams(path)] == [d.payload for d in datagrams]


def test_reassembly_honours_a_udp_length_shorter_than_the_fragments(tmp_path: Path) -> None:
    """A run carrying more than its UDP length says is cut to the UDP length, as the general path does."""
    rng = random.Random(4)
    datagrams = [Datagram(T0 + i, 9, 9, rng.randbytes(size)) for i, size in enumerate([8448, 3000, 8448, 2000])]
    path = tmp_path / "mixed.pcap"
    write_capture(path, datagrams, mtu=1500)
    data = bytearray(path.read_bytes())
    # The second datagram's first fragment starts after the first datagram's six records.
    first_fragment = 24 + sum(16 + 1514 for _ in range(5)) + 16 + 14 + 20 + (8448 + 8 - 5 * 1480)
    assert data[first_fragment + 16 + 14 + 9] == 17  # its IPv4 protocol: UDP
    udp_len_at = first_fragment + 16 + 14 + 20 + 4
    data[udp_len_at : udp_len_at + 2] = (2000 + 8).to_bytes(2, "big")
    path.write_bytes(bytes(data))
    expected = [d.payload for d in datagrams]
    expected[1] = expected[1][:2000]
    payloads = [bytes(p) for batch in iter_datagram_batches(path) for p in batch.payloads(np.arange(len(batch)))]
    assert payloads == expected
    oracle, _ = general_path_only(path)
    assert [d.payload for d in oracle] == expected
