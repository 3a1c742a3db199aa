"""Property tests: whatever bytes a capture holds, reading it yields datagrams or raises CaptureError."""

from __future__ import annotations

import random
import struct
import tempfile
import warnings
from dataclasses import replace
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dustdata.errors import CaptureError
from dustdata.formats.pcap import containers as pcap_containers
from dustdata.formats.pcap import windows as pcap_batch
from dustdata.formats.pcap.constants import LINKTYPE_ETHERNET, LINKTYPE_IPV4, SUPPORTED_LINKTYPES
from dustdata.formats.pcap.read import iter_capture_records, iter_datagrams
from dustdata.formats.pcap.reassembly import Reassembler
from dustdata.formats.pcap.records import CaptureStats, Datagram
from dustdata.formats.pcap.write import write_capture, write_records

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MAGICS = [
    b"\xd4\xc3\xb2\xa1",
    b"\xa1\xb2\xc3\xd4",
    b"\x4d\x3c\xb2\xa1",
    b"\xa1\xb2\x3c\x4d",
    b"\x0a\x0d\x0d\x0a",
]


def valid_captures() -> dict[str, bytes]:
    """Small fragmented captures of every container variant, built once."""
    rng = random.Random(11)
    datagrams = [
        Datagram(1_700_000_000_000_000_000 + i, 7502, 7502, rng.randbytes(size))
        for i, size in enumerate([3000, 48, 1500, 9])
    ]
    captures = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, order, link in [
            ("pcap", "<", "ethernet"),
            ("pcap-ns", ">", "vlan"),
            ("pcapng", "<", "sll"),
            ("pcapng", ">", "raw"),
        ]:
            path = Path(tmp) / "capture"
            write_capture(path, datagrams, fmt=fmt, byte_order=order, link=link, mtu=576)  # type: ignore[arg-type]
            captures[f"{fmt}{order}{link}"] = path.read_bytes()
    return captures


CAPTURES = valid_captures()


def read_or_capture_error(data: bytes) -> CaptureStats | None:
    """Read ``data`` as a capture; only CaptureError may escape, and stats stay consistent."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.pcap"
        path.write_bytes(data)
        stats = CaptureStats()
        message = ""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                datagrams = list(iter_datagrams(path, stats))
                list(iter_capture_records(path))
        except CaptureError as exc:
            message = str(exc)
    if message:
        assert message.startswith(str(path))
        assert "\n" not in message
        return None
    assert len(datagrams) == stats.udp_datagrams
    assert all(isinstance(d.payload, bytes) and 0 <= d.src_port <= 0xFFFF for d in datagrams)
    assert stats.reassembled <= stats.fragments <= stats.records
    # every record is counted once: not UDP, malformed, a whole datagram or a fragment
    assert stats.records <= stats.non_udp + stats.malformed + stats.udp_datagrams - stats.reassembled + stats.fragments
    return stats


@SETTINGS
@given(st.binary(max_size=2000))
def test_random_bytes(data: bytes) -> None:
    read_or_capture_error(data)


@SETTINGS
@given(st.sampled_from(MAGICS), st.binary(max_size=2000))
def test_random_bytes_after_a_valid_magic(magic: bytes, data: bytes) -> None:
    read_or_capture_error(magic + data)


@SETTINGS
@given(
    st.sampled_from(sorted(CAPTURES)),
    st.lists(st.tuples(st.integers(min_value=0), st.integers(min_value=0, max_value=255)), max_size=8),
    st.integers(min_value=0),
)
def test_mutated_and_truncated_captures(name: str, flips: list[tuple[int, int]], keep: int) -> None:
    data = bytearray(CAPTURES[name])
    for position, value in flips:
        data[position % len(data)] = value
    read_or_capture_error(bytes(data[: keep % (len(data) + 1)]))


@SETTINGS
@given(
    st.sampled_from(sorted(SUPPORTED_LINKTYPES)),
    st.lists(st.binary(max_size=120), max_size=12),
)
def test_random_frames_in_a_valid_container(linktype: int, frames: list[bytes]) -> None:
    """Random link-layer frames exercise the Ethernet/IPv4/UDP parsing behind a sound container."""
    ipv4_udp = b"\x45\x00\x00\x30\x00\x01\x20\x00\x40\x11\x00\x00\xa9\xfe\x00\x02\xa9\xfe\x00\x01"
    frames = [
        frame if index % 2 else b"\x02" * 12 + b"\x08\x00" + ipv4_udp + frame for index, frame in enumerate(frames)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.pcap"
        write_records(path, [(0, frame) for frame in frames], linktype=linktype)
        stats = read_or_capture_error(path.read_bytes())
    assert stats is not None
    assert stats.records == len(frames)
    assert not stats.truncated


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, 7), st.integers(0, 0x3FFF), st.binary(max_size=64)), max_size=40))
def test_random_fragments(fragments: list[tuple[int, int, bytes]]) -> None:
    """Arbitrary fragment ids, offsets, MF flags and lengths never break reassembly."""
    frames = []
    for ident, flags_offset, data in fragments:
        header = struct.pack(
            ">BBHHHBBH4s4s", 0x45, 0, 20 + len(data), ident, flags_offset, 64, 17, 0, b"\1\1\1\1", b"\2\2\2\2"
        )
        frames.append(header + data)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fragments.pcap"
        write_records(path, [(0, frame) for frame in frames], linktype=LINKTYPE_IPV4)
        stats = read_or_capture_error(path.read_bytes())
    assert stats is not None
    assert stats.records == len(frames)


def fragment_frames(ident: int, payload: bytes, step: int) -> list[bytes]:
    """Ethernet frames of IPv4 fragments of a UDP datagram, ``step`` data bytes each."""
    data = struct.pack(">HHHH", 7502, 7502, 8 + len(payload), 0) + payload
    frames = []
    for offset in range(0, len(data), step):
        piece = data[offset : offset + step]
        more = 0x2000 if offset + step < len(data) else 0
        header = struct.pack(
            ">BBHHHBBH4s4s", 0x45, 0, 20 + len(piece), ident, more | offset // 8, 64, 17, 0, b"\1\1\1\1", b"\2\2\2\2"
        )
        frames.append(b"\2" * 12 + b"\x08\x00" + header + piece)
    return frames


def general_path_only(path: Path) -> tuple[list[Datagram], CaptureStats]:
    """The oracle: every record through the general path, no fast path."""
    stats = CaptureStats()
    capture = pcap_containers.open_capture(path, stats, only_supported_links=True)
    assert isinstance(capture, pcap_containers.PcapFile)
    reassembler = Reassembler(stats)
    records = pcap_containers.pcap_records(capture)
    datagrams = [d for record in records if (d := reassembler.datagram(*record)) is not None]
    reassembler.finish()
    return datagrams, stats


NOISE = [
    b"\2" * 12 + b"\x08\x06" + bytes(28),  # ARP
    b"\2" * 12 + b"\x81\x00\x00\x05" + fragment_frames(9, b"tagged", 1480)[0][12:],  # a VLAN-tagged datagram
    fragment_frames(8, b"imu", 1480)[0],  # an unfragmented datagram
]


@SETTINGS
@given(
    st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 3000), st.sampled_from([8, 16, 1480])), min_size=1, max_size=8
    ),
    st.randoms(use_true_random=False),
    st.integers(0, 4),
)
def test_fast_paths_match_the_general_path(
    datagrams: list[tuple[int, int, int]], rng: random.Random, damage: int
) -> None:
    """Classic pcap's windowed numpy path (any window size), pcapng's inlined runs and the general path agree."""
    frames = [frame for ident, size, step in datagrams for frame in fragment_frames(ident, bytes([ident]) * size, step)]
    for _ in range(damage):  # reorder, duplicate or drop a frame, or slip in another packet
        if not frames:
            break
        index = rng.randrange(len(frames))
        action = rng.randrange(4)
        if action == 0:
            frames.insert(rng.randrange(len(frames) + 1), frames.pop(index))
        elif action == 1:
            frames.insert(rng.randrange(len(frames) + 1), frames[index])
        elif action == 2:
            del frames[index]
        else:
            frames.insert(index, rng.choice(NOISE))
    results = []
    window = pcap_batch.WINDOW_RECORDS
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, window_records in (("pcap-ns", window), ("pcap-ns", 3), ("pcapng", window)):
            path = Path(tmp) / fmt
            records = [(1_000 * index, frame) for index, frame in enumerate(frames)]
            write_records(path, records, linktype=LINKTYPE_ETHERNET, fmt=fmt)
            stats = CaptureStats()
            pcap_batch.WINDOW_RECORDS = window_records  # tiny windows: runs cut at window ends
            try:
                results.append((list(iter_datagrams(path, stats)), replace(stats, bytes_read=0)))
            finally:
                pcap_batch.WINDOW_RECORDS = window
        oracle, oracle_stats = general_path_only(Path(tmp) / "pcap-ns")
    assert results[0] == results[1] == results[2] == (oracle, replace(oracle_stats, bytes_read=0))
