"""Read captures (classic libpcap and pcapng) of UDP sensor streams as datagrams.

Lidars such as Ouster's stream UDP, and recordings of them are captures of
those datagrams; captures made without jumbo frames split every lidar packet
into six IPv4 fragments, reassembled here. Classic pcap files with a
fixed-size link header are read in windows of records by
:mod:`dustdata.formats.pcap.windows`; pcapng files, and records that path does
not take, go record by record with the headers parsed by
``struct.unpack_from`` in the buffers the container walk
(:mod:`dustdata.formats.pcap.containers`) reads, and anything unusual goes to
:mod:`dustdata.formats.pcap.reassembly`. Memory stays bounded by the window or
read chunk and the number of pending reassemblies, never by the capture
length. Writing captures is :mod:`dustdata.formats.pcap.write`.
"""

from __future__ import annotations

from itertools import starmap
from typing import TYPE_CHECKING

import numpy as np

from dustdata.formats.pcap.constants import (
    ETHER_IPV4_UDP,
    ETHERTYPE_IPV4,
    IP_FLAG_MF,
    IP_FRAGMENT_BITS,
    IP_MAX_BYTES,
    IP_PROTO_UDP,
    LINKTYPE_ETHERNET,
)
from dustdata.formats.pcap.containers import PcapFile, Records, open_capture, pcap_records, pcapng_records
from dustdata.formats.pcap.reassembly import FragmentRun, Reassembler
from dustdata.formats.pcap.records import CaptureStats, Datagram
from dustdata.formats.pcap.windows import LINK_LAYOUTS, DatagramBatch, Payload, map_capture, mapped_batches

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

__all__ = ["iter_capture_records", "iter_datagram_batches", "iter_datagrams"]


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
            reassembler = Reassembler(stats)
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
        rows.append(datagram)
        if len(rows) == size:
            yield DatagramBatch.of(rows)
            rows = []
    if rows:
        yield DatagramBatch.of(rows)


def _unbatched(batches: Iterator[DatagramBatch]) -> Iterator[Datagram]:
    for batch in batches:
        payloads = map(bytes, batch.payloads(np.arange(len(batch))))
        columns = batch.timestamp_ns.tolist(), batch.src_port.tolist(), batch.dst_port.tolist()
        yield from starmap(Datagram, zip(*columns, payloads, strict=True))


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


def _datagrams(records: Records, stats: CaptureStats) -> Iterator[Datagram]:
    """Turn link-layer records into UDP datagrams, reassembling IPv4 fragments; closes ``records`` at the end."""
    reassembler = Reassembler(stats)
    try:
        yield from _walk_records(records, reassembler)
        reassembler.finish()
    finally:
        records.close()


def _walk_records(records: Records, reassembler: Reassembler) -> Iterator[Datagram]:
    """The datagrams of ``records``, the two cases that make up nearly every sensor capture inlined.

    They are an untagged Ethernet IPv4/UDP packet, and a run of IPv4
    fragments arriving in order, which is gathered outside the pending sets
    (1.2x faster on fragmented captures). Any other record goes to the
    general path, after the run in progress is handed over to it.
    """
    stats = reassembler.stats
    general = reassembler.datagram
    pending = reassembler.pending
    unpack_frame = ETHER_IPV4_UDP.unpack_from
    run: FragmentRun | None = None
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
                        yield Datagram(ts, src_port, dst_port, buf[start + 42 : start + 34 + udp_len])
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
                            datagram = run.datagram(ts, stats)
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
                    run = FragmentRun(addresses, ident, ts, length, [first_data], src_port, dst_port, udp_len)
                    continue
        if run is not None:
            run.hand_over(reassembler)
            run = None
        datagram = general(ts, linktype, buf, start, end)
        if datagram is not None:
            yield datagram
    if run is not None:
        run.hand_over(reassembler)
