"""Read captures (classic libpcap and pcapng) of UDP sensor streams as datagrams.

Lidars such as Ouster's stream UDP, and recordings of them are captures of
those datagrams; captures made without jumbo frames split every lidar packet
into six IPv4 fragments, reassembled here. Classic pcap files with a
fixed-size link header are read in windows of records by
:mod:`dustdata.formats.pcap.windows`; pcapng files, and records that path does
not take, go record by record with the headers parsed by
``struct.unpack_from`` in the buffers the container walk
(:mod:`dustdata.formats.pcap.containers`) reads. Memory stays bounded by the
window or read chunk and the number of pending reassemblies, never by the
capture length. Writing captures lives in :mod:`dustdata.formats.pcap.write`
and is re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dustdata.formats.pcap.constants import (
    ETHER_IPV4_UDP,
    ETHERTYPE_IPV4,
    ETHERTYPE_VLANS,
    IP_FLAG_MF,
    IP_FRAGMENT_BITS,
    IP_MAX_BYTES,
    IP_PROTO_UDP,
    IPV4,
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_LOOP,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    SUPPORTED_LINKTYPES,
    U16,
    UDP,
)
from dustdata.formats.pcap.containers import (
    PcapFile,
    ReadableBuffer,
    Records,
    open_capture,
    pcap_records,
    pcapng_records,
)
from dustdata.formats.pcap.windows import LINK_LAYOUTS, DatagramBatch, Payload, map_capture, mapped_batches
from dustdata.formats.pcap.write import ipv4_checksum, write_capture, write_records

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from pathlib import Path

from dustdata.formats.pcap.records import CaptureStats, Datagram

__all__ = [
    "LINKTYPE_ETHERNET",
    "LINKTYPE_IPV4",
    "LINKTYPE_LINUX_SLL",
    "LINKTYPE_LINUX_SLL2",
    "LINKTYPE_LOOP",
    "LINKTYPE_NULL",
    "LINKTYPE_RAW",
    "MAX_PENDING_REASSEMBLIES",
    "REASSEMBLY_TIMEOUT_NS",
    "SUPPORTED_LINKTYPES",
    "CaptureStats",
    "Datagram",
    "DatagramBatch",
    "ipv4_checksum",
    "iter_capture_records",
    "iter_datagram_batches",
    "iter_datagrams",
    "write_capture",
    "write_records",
]

#: IPv4 datagrams being reassembled at once; the oldest is dropped beyond this.
MAX_PENDING_REASSEMBLIES = 64
#: A fragment set older than this (capture time) is dropped, as a host's stack would.
REASSEMBLY_TIMEOUT_NS = 30_000_000_000


def _datagram_constructor() -> Callable[[int, int, int, bytes], Datagram]:
    """Build Datagrams by setting their slots directly.

    A frozen dataclass's ``__init__`` goes through ``object.__setattr__`` per
    field; setting the slot descriptors is 2.6x faster, which matters at
    hundreds of thousands of datagrams per second.
    """
    new = object.__new__
    slots = Datagram.__dict__
    set_timestamp = slots["timestamp_ns"].__set__
    set_src_port = slots["src_port"].__set__
    set_dst_port = slots["dst_port"].__set__
    set_payload = slots["payload"].__set__

    def construct(timestamp_ns: int, src_port: int, dst_port: int, payload: bytes) -> Datagram:
        datagram = new(Datagram)
        set_timestamp(datagram, timestamp_ns)
        set_src_port(datagram, src_port)
        set_dst_port(datagram, dst_port)
        set_payload(datagram, payload)
        return datagram

    return construct


def iter_datagram_batches(path: Path, stats: CaptureStats | None = None) -> Iterator[DatagramBatch]:
    """Yield the UDP datagrams of a capture in batches, in the order they became complete.

    Classic pcap files are memory-mapped and parsed a window of records at a
    time (:mod:`dustdata.formats.pcap.windows`); payloads of unfragmented
    datagrams are then views of the file, valid while they are referenced.
    Opens and checks the file at once, so a missing or foreign file raises
    :class:`CaptureError` here rather than at the first ``next``.
    """
    stats = stats if stats is not None else CaptureStats()
    capture = open_capture(path, stats, only_supported_links=True)
    if isinstance(capture, PcapFile):
        if capture.linktype in LINK_LAYOUTS and (data := map_capture(capture)) is not None:
            reassembler = _Reassembler(stats)
            return mapped_batches(capture, data, reassembler.datagram, reassembler.pending, reassembler.finish)
        return _batched(_datagrams(pcap_records(capture), stats))
    return _batched(_datagrams(pcapng_records(capture), stats))


def iter_datagrams(path: Path, stats: CaptureStats | None = None) -> Iterator[Datagram]:
    """Yield the UDP datagrams of a capture one by one, in the order they became complete.

    Opens and checks the file at once, like :func:`iter_datagram_batches`.
    """
    return _unbatched(iter_datagram_batches(path, stats))


def _batched(datagrams: Iterator[Datagram], size: int = 256) -> Iterator[DatagramBatch]:
    rows: list[tuple[int, int, int, Payload]] = []
    for datagram in datagrams:
        rows.append((datagram.timestamp_ns, datagram.src_port, datagram.dst_port, datagram.payload))
        if len(rows) == size:
            yield DatagramBatch.of(rows)
            rows = []
    if rows:
        yield DatagramBatch.of(rows)


def _unbatched(batches: Iterator[DatagramBatch]) -> Iterator[Datagram]:
    new_datagram = _datagram_constructor()
    for batch in batches:
        payloads = batch.payloads(np.arange(len(batch)))
        for timestamp_ns, src_port, dst_port, payload in zip(
            batch.timestamp_ns.tolist(), batch.src_port.tolist(), batch.dst_port.tolist(), payloads, strict=True
        ):
            yield new_datagram(timestamp_ns, src_port, dst_port, bytes(payload))


def iter_capture_records(path: Path, stats: CaptureStats | None = None) -> Iterator[tuple[int, int, bytes]]:
    """Yield every record as ``(timestamp_ns, linktype, frame bytes)``, whatever its link layer."""
    stats = stats if stats is not None else CaptureStats()
    capture = open_capture(path, stats, only_supported_links=False)
    records = pcap_records(capture) if isinstance(capture, PcapFile) else pcapng_records(capture)
    return _copied_records(records, stats)


def _copied_records(records: Records, stats: CaptureStats) -> Iterator[tuple[int, int, bytes]]:
    for ts, linktype, buf, start, end in records:
        stats.records += 1
        yield ts, linktype, buf[start:end]


def _ipv4_start(linktype: int, buf: ReadableBuffer, start: int, end: int) -> int:
    """Return where the IPv4 header of a frame starts, or -1 when it carries no IPv4."""
    if linktype == LINKTYPE_ETHERNET:
        type_at, header_end = start + 12, start + 14
    elif linktype == LINKTYPE_LINUX_SLL:
        type_at, header_end = start + 14, start + 16
    elif linktype == LINKTYPE_LINUX_SLL2:
        type_at, header_end = start, start + 20
    elif linktype == LINKTYPE_RAW:
        return start if end > start and buf[start] >> 4 == 4 else -1
    elif linktype == LINKTYPE_IPV4:
        return start
    elif linktype in (LINKTYPE_NULL, LINKTYPE_LOOP):
        family = buf[start : start + 4] if start + 4 <= end else b""
        return start + 4 if family in (b"\x02\x00\x00\x00", b"\x00\x00\x00\x02") else -1
    else:
        return -1
    if header_end > end:
        return -1
    ethertype = U16.unpack_from(buf, type_at)[0]
    while ethertype in ETHERTYPE_VLANS and header_end + 4 <= end:
        ethertype = U16.unpack_from(buf, header_end + 2)[0]
        header_end += 4
    return header_end if ethertype == ETHERTYPE_IPV4 else -1


@dataclass(slots=True)
class _FragmentSet:
    """Fragments of one IPv4 datagram received so far.

    Fragments nearly always arrive in order, so they are appended to ``parts``
    while each starts where the previous ended; the first one that does not
    moves everything to ``pieces`` (by byte offset) and holes are checked there.
    """

    first_ts: int
    parts: list[bytes]
    next_offset: int = 0  # end of the in-order prefix; -1 once out of order
    pieces: dict[int, bytes] | None = None
    received: int = 0  # bytes in pieces (overlaps counted twice)
    total: int = -1  # payload length, known once the last fragment arrived

    def add_out_of_order(self, offset: int, data: bytes, *, last: bool) -> bytes | None:
        """Store a fragment; return the whole IP payload once nothing is missing."""
        pieces = self.pieces
        if pieces is None:
            pieces = self.pieces = {}
            start = 0
            for part in self.parts:
                pieces[start] = part
                start += len(part)
            self.received = start
            self.parts = []
            self.next_offset = -1
        previous = pieces.get(offset)
        if previous is not None:
            self.received -= len(previous)
        pieces[offset] = data
        self.received += len(data)
        if last:
            self.total = offset + len(data)
        if self.total < 0 or self.received < self.total:
            return None
        return self._assemble(pieces)

    def _assemble(self, pieces: dict[int, bytes]) -> bytes | None:
        parts: list[bytes] = []
        covered = 0
        for offset in sorted(pieces):
            if offset > covered:
                return None  # a hole
            piece = pieces[offset]
            piece_end = offset + len(piece)
            if piece_end > covered:
                parts.append(piece[covered - offset :] if offset < covered else piece)
                covered = piece_end
            if covered >= self.total:
                break
        if covered < self.total:
            return None
        whole = b"".join(parts)
        return whole if len(whole) == self.total else whole[: self.total]


class _Reassembler:
    """The general path: link, IPv4 and UDP headers record by record, and fragment reassembly."""

    def __init__(self, stats: CaptureStats) -> None:
        self.stats = stats
        self.pending: dict[tuple[bytes, int], _FragmentSet] = {}
        self.new_datagram = _datagram_constructor()

    def finish(self) -> None:
        """Count the fragment sets still waiting at the end of the capture as incomplete."""
        self.stats.incomplete_fragments += len(self.pending)
        self.pending.clear()

    def datagram(self, ts: int, linktype: int, buf: ReadableBuffer, start: int, end: int) -> Datagram | None:
        """Parse one record; return the datagram it carries or completes, if any."""
        stats = self.stats
        stats.records += 1
        if linktype == LINKTYPE_ETHERNET and buf[start + 12 : start + 14] == b"\x08\x00":
            ip = start + 14  # the common case, inlined: untagged Ethernet
        else:
            ip = _ipv4_start(linktype, buf, start, end)
        header = IPV4.unpack_from(buf, ip) if 0 <= ip <= end - 20 else None
        if header is None or header[0] >> 4 != 4 or header[4] != IP_PROTO_UDP:
            stats.non_udp += 1
            return None
        version_ihl, total_len, ident, flags_offset, _proto, addresses = header
        data = ip + (version_ihl & 0x0F) * 4
        ip_end = ip + total_len  # drops Ethernet padding and FCS
        if data < ip + 20 or ip_end < data or ip_end > end:
            stats.malformed += 1
            return None
        if flags_offset & IP_FRAGMENT_BITS:
            return self._fragment(ts, (addresses, ident), flags_offset, buf[data:ip_end])
        return self._udp(ts, buf, data, ip_end)

    def _udp(self, ts: int, buf: ReadableBuffer, start: int, end: int) -> Datagram | None:
        """The datagram of a UDP header and payload in ``buf[start:end]``, honouring the UDP length."""
        if start + 8 <= end:
            src_port, dst_port, udp_len = UDP.unpack_from(buf, start)
            if 8 <= udp_len <= end - start:
                self.stats.udp_datagrams += 1
                return self.new_datagram(ts, src_port, dst_port, buf[start + 8 : start + udp_len])
        self.stats.malformed += 1
        return None

    def _fragment(self, ts: int, key: tuple[bytes, int], flags_offset: int, data: bytes) -> Datagram | None:
        """Add an IPv4 fragment to its set; return the datagram once the set is complete."""
        stats = self.stats
        stats.fragments += 1
        offset = (flags_offset & 0x1FFF) * 8
        last = not flags_offset & IP_FLAG_MF
        length = len(data)
        if offset + length > IP_MAX_BYTES - 20 or (not last and (length == 0 or length % 8)):
            stats.malformed += 1
            return None
        pending = self.pending
        fragment_set = pending.get(key)
        if fragment_set is None:
            if pending:
                _evict(pending, ts, stats)
            fragment_set = pending[key] = _FragmentSet(ts, [])
        if offset == fragment_set.next_offset:  # in order
            fragment_set.parts.append(data)
            fragment_set.next_offset = offset + length
            whole = b"".join(fragment_set.parts) if last else None
        else:
            whole = fragment_set.add_out_of_order(offset, data, last=last)
        if whole is None:
            return None
        del pending[key]
        datagram = self._udp(ts, whole, 0, len(whole))
        if datagram is not None:
            stats.reassembled += 1
        return datagram


def _datagrams(records: Records, stats: CaptureStats) -> Iterator[Datagram]:
    """Turn link-layer records into UDP datagrams, reassembling IPv4 fragments.

    The two cases that make up nearly every sensor capture are inlined: an
    untagged Ethernet IPv4/UDP packet, and a run of IPv4 fragments arriving
    in order, which is gathered outside the pending sets (1.2x faster on
    fragmented captures). Any other record goes to the general path, after
    the run in progress is handed over to it.
    """
    reassembler = _Reassembler(stats)
    general = reassembler.datagram
    pending = reassembler.pending
    new_datagram = _datagram_constructor()
    unpack_frame = ETHER_IPV4_UDP.unpack_from
    run: _Run | None = None
    try:
        for ts, linktype, buf, start, end in records:
            if linktype == LINKTYPE_ETHERNET and start + 40 <= end:
                (
                    ethertype,
                    version_ihl,
                    total_len,
                    ident,
                    flags_offset,
                    proto,
                    addresses,
                    src_port,
                    dst_port,
                    udp_len,
                ) = unpack_frame(buf, start + 12)
                if (
                    ethertype == ETHERTYPE_IPV4
                    and version_ihl == 0x45
                    and proto == IP_PROTO_UDP
                    and 28 <= total_len <= end - start - 14
                ):
                    fragment_bits = flags_offset & IP_FRAGMENT_BITS
                    length = total_len - 20
                    if fragment_bits == 0:
                        if 8 <= udp_len <= length:
                            stats.records += 1
                            stats.udp_datagrams += 1
                            yield new_datagram(ts, src_port, dst_port, buf[start + 42 : start + 34 + udp_len])
                            continue
                    elif run is not None and ident == run.ident and addresses == run.addresses:
                        last = not flags_offset & IP_FLAG_MF
                        received = run.received
                        if (
                            (flags_offset & 0x1FFF) * 8 == received
                            and (last or length % 8 == 0)
                            and received + length <= IP_MAX_BYTES - 20
                        ):
                            stats.records += 1
                            stats.fragments += 1
                            run.parts.append(buf[start + 34 : start + 14 + total_len])
                            run.received = received + length
                            if last:
                                datagram = run.datagram(ts, new_datagram, stats)
                                run = None
                                if datagram is not None:
                                    yield datagram
                            continue
                    elif fragment_bits == IP_FLAG_MF and length % 8 == 0 and (addresses, ident) not in pending:
                        if run is not None:
                            run.hand_over(reassembler)
                        stats.records += 1
                        stats.fragments += 1
                        first_data = buf[start + 42 : start + 14 + total_len]
                        run = _Run(addresses, ident, ts, length, [first_data], src_port, dst_port, udp_len)
                        continue
            if run is not None:
                run.hand_over(reassembler)
                run = None
            datagram = general(ts, linktype, buf, start, end)
            if datagram is not None:
                yield datagram
        if run is not None:
            run.hand_over(reassembler)
        reassembler.finish()
    finally:
        records.close()


@dataclass(slots=True)
class _Run:
    """IPv4 fragments of one datagram that have so far arrived in order, back to back."""

    addresses: bytes
    ident: int
    first_ts: int
    received: int  # IP payload bytes so far, the UDP header included
    parts: list[bytes]  # the data after the UDP header, fragment by fragment
    src_port: int
    dst_port: int
    udp_len: int

    def datagram(
        self, ts: int, new_datagram: Callable[[int, int, int, bytes], Datagram], stats: CaptureStats
    ) -> Datagram | None:
        """The datagram of the completed run, honouring the UDP length."""
        payload = b"".join(self.parts)
        if not 8 <= self.udp_len <= len(payload) + 8:
            stats.malformed += 1
            return None
        stats.reassembled += 1
        stats.udp_datagrams += 1
        if self.udp_len < len(payload) + 8:
            payload = payload[: self.udp_len - 8]
        return new_datagram(ts, self.src_port, self.dst_port, payload)

    def hand_over(self, reassembler: _Reassembler) -> None:
        """Give an interrupted run to the general path as the pending set it would have made."""
        self.parts[0] = UDP.pack(self.src_port, self.dst_port, self.udp_len) + b"\x00\x00" + self.parts[0]
        pending = reassembler.pending
        if pending:
            _evict(pending, self.first_ts, reassembler.stats)
        pending[self.addresses, self.ident] = _FragmentSet(self.first_ts, self.parts, next_offset=self.received)


def _evict(pending: dict[tuple[bytes, int], _FragmentSet], now_ns: int, stats: CaptureStats) -> None:
    """Make room for a new fragment set: drop the oldest beyond the bound or the timeout."""
    while pending:
        oldest_key = next(iter(pending))
        if len(pending) < MAX_PENDING_REASSEMBLIES and now_ns - pending[oldest_key].first_ts <= REASSEMBLY_TIMEOUT_NS:
            return
        del pending[oldest_key]
        stats.incomplete_fragments += 1
