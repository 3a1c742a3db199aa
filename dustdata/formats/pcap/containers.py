"""Walk the records of classic libpcap and pcapng files, chunk by chunk.

Yields each packet record as ``(timestamp_ns, linktype, buffer, start, end)``
without copying it, so the datagram layer in :mod:`dustdata.formats.pcap.read` can
parse headers in place. Reading in chunks small enough to stay in the CPU
cache keeps memory independent of the capture length and is 2x faster than
multi-MiB reads.
"""

from __future__ import annotations

import mmap
import struct
import warnings
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, BinaryIO, Literal

from dustdata.errors import CaptureError
from dustdata.formats.pcap.constants import (
    BLOCK_EPB,
    BLOCK_IDB,
    BLOCK_PB,
    BLOCK_SHB,
    BLOCK_SPB,
    OPT_END,
    OPT_IF_TSOFFSET,
    OPT_IF_TSRESOL,
    PCAP_HEADER_BYTES,
    PCAP_MAGICS,
    PCAPNG_BYTE_ORDERS,
    PCAPNG_SHB,
    SUPPORTED_LINKTYPES,
)

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.formats.pcap.records import CaptureStats

#: Bytes read from the file at a time; bounds memory together with the pending reassemblies.
READ_CHUNK_BYTES = 128 << 10  # small enough to stay in cache while parsed: 2x faster than 4 MiB
#: A record longer than this and than the snaplen is corruption, not data.
MAX_RECORD_BYTES = 256 << 10
#: Upper bound for any record or block, whatever the snaplen claims.
HARD_MAX_RECORD_BYTES = 64 << 20

#: What record headers are read from: a chunk of the file, or the whole file mapped.
ReadableBuffer = bytes | mmap.mmap

# A record as the container walkers hand it on: (timestamp_ns, linktype, buffer, start, end).
# The buffer is only valid until the next record is requested.
Record = tuple[int, int, bytes, int, int]
Records = Generator[Record, None, None]


@dataclass
class Chunks:
    """The unread bytes of an open capture file, refilled a chunk at a time."""

    file: BinaryIO
    path: Path
    stats: CaptureStats
    data: bytes
    base: int = 0  # file offset of data[0]

    def refill(self, pos: int, needed_end: int) -> bool:
        """Keep ``data[pos:]`` and read on, at least up to ``needed_end``; False at the end of the file."""
        size = len(self.data)
        more = _read(self.file, self.path, max(READ_CHUNK_BYTES, needed_end - size))
        if not more:
            if pos < size:
                self.stats.truncated = True
                warnings.warn(
                    f"{self.path}: truncated final record at byte {self.base + pos}; ingesting what is whole",
                    stacklevel=4,
                )
            return False
        self.stats.bytes_read += len(more)
        self.data = self.data[pos:] + more
        self.base += pos
        return True


@dataclass
class PcapFile:
    """An open classic pcap file and what its header says."""

    chunks: Chunks
    order: str
    ns_per_unit: int
    linktype: int
    snaplen: int
    record_limit: int = field(init=False)  # beyond the snaplen and 256 KiB a length field is corrupt
    unpack_record_header: Callable[[ReadableBuffer, int], tuple[int, int, int, int]] = field(init=False)

    def __post_init__(self) -> None:
        self.record_limit = min(max(MAX_RECORD_BYTES, self.snaplen), HARD_MAX_RECORD_BYTES)
        self.unpack_record_header = struct.Struct(self.order + "IIII").unpack_from

    def corrupt(self, pos: int, incl_len: int) -> CaptureError:
        """The error for a record at ``pos`` in the buffer whose length field cannot be true."""
        offset = self.chunks.base + pos
        return CaptureError(
            f"{self.chunks.path}: corrupt record at byte {offset}: claims {incl_len} bytes (snaplen {self.snaplen})"
        )


def open_capture(path: Path, stats: CaptureStats, *, only_supported_links: bool) -> PcapFile | Chunks:
    """Open ``path`` and check its header: a classic pcap file, or the chunks of a pcapng one."""
    try:
        file = path.open("rb", buffering=0)
    except FileNotFoundError:
        raise CaptureError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise CaptureError(f"{path}: is a directory, not a pcap/pcapng capture") from None
    except OSError as exc:
        raise CaptureError(f"{path}: cannot open: {exc.strerror}") from None
    try:
        head = _read(file, path, READ_CHUNK_BYTES)
        stats.bytes_read += len(head)
        chunks = Chunks(file, path, stats, head)
        if _container(head, path) == "pcap":
            return _pcap_header(chunks, only_supported_links=only_supported_links)
        _check_pcapng_header(chunks)
    except BaseException:
        file.close()
        raise
    return chunks


def _container(head: bytes, path: Path) -> Literal["pcap", "pcapng"]:
    """Tell the container format from the first bytes of a file."""
    if not head:
        raise CaptureError(f"{path}: empty file, not a pcap/pcapng capture")
    if head[:4] in PCAP_MAGICS:
        return "pcap"
    if head[:4] == PCAPNG_SHB:
        return "pcapng"
    raise CaptureError(f"{path}: not a pcap/pcapng capture (starts with {head[:4].hex()})")


def _read(file: BinaryIO, path: Path, size: int) -> bytes:
    """Read up to ``size`` bytes, turning I/O failures into CaptureError."""
    try:
        return file.read(size)
    except OSError as exc:
        raise CaptureError(f"{path}: read failed: {exc.strerror}") from None


def _pcap_header(chunks: Chunks, *, only_supported_links: bool) -> PcapFile:
    """Parse and check a classic pcap file header."""
    path, head = chunks.path, chunks.data
    if len(head) < PCAP_HEADER_BYTES:
        raise CaptureError(f"{path}: truncated pcap file header ({len(head)} of {PCAP_HEADER_BYTES} bytes)")
    order, ns_per_unit = PCAP_MAGICS[head[:4]]
    major, snaplen, network = struct.unpack_from(order + "H10xII", head, 4)
    linktype = network & 0xFFFF  # the upper bits describe an FCS, which honouring IP lengths discards
    if major != 2:
        raise CaptureError(f"{path}: unsupported pcap version {major}")
    if only_supported_links and linktype not in SUPPORTED_LINKTYPES:
        raise CaptureError(
            f"{path}: link type {linktype} is not supported (Ethernet, Linux cooked SLL/SLL2, raw IPv4, loopback are)"
        )
    return PcapFile(chunks, order=order, ns_per_unit=ns_per_unit, linktype=linktype, snaplen=snaplen)


def pcap_records(capture: PcapFile) -> Records:
    """Yield classic pcap records, reading the file chunk by chunk."""
    chunks = capture.chunks
    unpack_header = capture.unpack_record_header
    ns_per_unit, linktype, limit = capture.ns_per_unit, capture.linktype, capture.record_limit
    pos = PCAP_HEADER_BYTES
    with chunks.file:
        while True:
            buf = chunks.data
            size = len(buf)
            needed = 0
            while pos + 16 <= size:
                sec, frac, incl_len, _orig_len = unpack_header(buf, pos)
                if incl_len > limit:
                    raise capture.corrupt(pos, incl_len)
                start = pos + 16
                end = start + incl_len
                if end > size:
                    needed = end
                    break
                yield sec * 1_000_000_000 + frac * ns_per_unit, linktype, buf, start, end
                pos = end
            if not chunks.refill(pos, needed):
                return
            pos = 0


@dataclass(slots=True)
class _Interface:
    """A pcapng interface: its link type and how its timestamps convert to ns."""

    linktype: int
    snaplen: int
    ts_mul: int = 1000  # default resolution is microseconds
    ts_div: int = 1
    ts_offset_ns: int = 0

    def to_ns(self, units: int) -> int:
        return units * self.ts_mul // self.ts_div + self.ts_offset_ns


def _check_pcapng_header(chunks: Chunks) -> None:
    head = chunks.data
    if len(head) < 12:
        raise CaptureError(f"{chunks.path}: truncated pcapng section header ({len(head)} bytes)")
    if head[8:12] not in PCAPNG_BYTE_ORDERS:
        raise CaptureError(f"{chunks.path}: not a pcap/pcapng capture (bad pcapng byte-order magic {head[8:12].hex()})")


def pcapng_records(chunks: Chunks) -> Records:
    """Yield pcapng packet records (EPB, SPB, obsolete PB), reading chunk by chunk."""
    path = chunks.path
    order: Literal["<", ">"] = "<"
    u32 = struct.Struct("<I").unpack_from
    packet_headers = _packet_headers(order)
    interfaces: list[_Interface] = []
    last_ts = 0  # simple packet blocks carry no timestamp: they inherit the previous one
    pos = 0
    with chunks.file:
        while True:
            buf = chunks.data
            size = len(buf)
            needed = 0
            while pos + 12 <= size:
                offset = chunks.base + pos
                block_type = u32(buf, pos)[0]
                if block_type == BLOCK_SHB:  # the same bytes in both orders
                    bom = buf[pos + 8 : pos + 12]
                    if bom not in PCAPNG_BYTE_ORDERS:
                        raise CaptureError(f"{path}: section header at byte {offset} has a bad byte-order magic")
                    order = PCAPNG_BYTE_ORDERS[bom]
                    u32 = struct.Struct(order + "I").unpack_from
                    packet_headers = _packet_headers(order)
                block_len = u32(buf, pos + 4)[0]
                if block_len < 12 or block_len % 4 or block_len > HARD_MAX_RECORD_BYTES:
                    raise CaptureError(f"{path}: corrupt block at byte {offset}: length {block_len}")
                end = pos + block_len
                if end > size:
                    needed = end
                    break
                if u32(buf, end - 4)[0] != block_len:
                    raise CaptureError(f"{path}: corrupt block at byte {offset}: trailing length differs")
                body, body_end = pos + 8, end - 4
                packet_header = packet_headers.get(block_type)
                if packet_header is not None:  # an Enhanced or an obsolete Packet Block: the same but for if_id
                    if body_end - body < 20:
                        raise CaptureError(f"{path}: corrupt packet block at byte {offset}: too short")
                    if_id, ts_high, ts_low, cap_len = packet_header(buf, body)
                    start = body + 20
                    if start + cap_len > body_end:
                        raise CaptureError(f"{path}: corrupt packet block at byte {offset}: {cap_len} bytes claimed")
                    interface = _interface(interfaces, if_id, path, offset)
                    last_ts = interface.to_ns(ts_high << 32 | ts_low)
                    yield last_ts, interface.linktype, buf, start, start + cap_len
                elif block_type == BLOCK_SPB:
                    if body_end - body < 4:
                        raise CaptureError(f"{path}: corrupt packet block at byte {offset}: too short")
                    interface = _interface(interfaces, 0, path, offset)
                    cap_len = min(u32(buf, body)[0], body_end - body - 4)
                    if interface.snaplen:
                        cap_len = min(cap_len, interface.snaplen)
                    yield last_ts, interface.linktype, buf, body + 4, body + 4 + cap_len
                elif block_type == BLOCK_IDB:
                    interfaces.append(_parse_interface(buf, body, body_end, order=order, path=path, offset=offset))
                elif block_type == BLOCK_SHB:
                    if body_end - body < 16:
                        raise CaptureError(f"{path}: corrupt section header at byte {offset}: too short")
                    major = struct.unpack_from(order + "H", buf, body + 4)[0]
                    if major != 1:
                        raise CaptureError(f"{path}: unsupported pcapng version {major} at byte {offset}")
                    interfaces = []
                pos = end
            if not chunks.refill(pos, needed):
                return
            pos = 0


def _packet_headers(order: str) -> dict[int, Callable[[ReadableBuffer, int], tuple[int, int, int, int]]]:
    """Readers of the packet blocks' headers: interface id, timestamp high and low words, captured length."""
    return {
        BLOCK_EPB: struct.Struct(order + "IIII").unpack_from,
        BLOCK_PB: struct.Struct(order + "H2xIII").unpack_from,  # a 16-bit interface id and a drop count
    }


def _interface(interfaces: list[_Interface], if_id: int, path: Path, offset: int) -> _Interface:
    if if_id >= len(interfaces):
        raise CaptureError(
            f"{path}: packet block at byte {offset} names interface {if_id}, but {len(interfaces)} are described"
        )
    return interfaces[if_id]


def _parse_interface(buf: bytes, body: int, body_end: int, *, order: str, path: Path, offset: int) -> _Interface:
    """Parse an Interface Description Block body, honouring if_tsresol and if_tsoffset."""
    if body_end - body < 8:
        raise CaptureError(f"{path}: corrupt interface block at byte {offset}: too short")
    linktype, snaplen = struct.unpack_from(order + "H2xI", buf, body)
    interface = _Interface(linktype=linktype, snaplen=snaplen)
    pos = body + 8
    while pos + 4 <= body_end:
        code, length = struct.unpack_from(order + "HH", buf, pos)
        value = pos + 4
        if code == OPT_END:
            break
        if value + length > body_end:
            raise CaptureError(f"{path}: corrupt interface block at byte {offset}: option overruns the block")
        if code == OPT_IF_TSRESOL and length == 1:
            resolution = buf[value]
            exponent = resolution & 0x7F
            interface.ts_mul, interface.ts_div = 1_000_000_000, (2 if resolution & 0x80 else 10) ** exponent
        elif code == OPT_IF_TSOFFSET and length == 8:
            interface.ts_offset_ns = struct.unpack_from(order + "q", buf, value)[0] * 1_000_000_000
        pos = value + (length + 3) // 4 * 4
    return interface
