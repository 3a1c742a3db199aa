"""Classic pcap files read a window of records at a time: the walk guessed ahead, the headers in numpy.

A sensor capture is hundreds of thousands of near-identical records: UDP
datagrams, or the IPv4 fragments of one datagram back to back. Per record,
Python can afford less than following the length fields, so the file is
memory-mapped, a window of records is found by guessing ahead from the lengths
seen (:class:`dustdata.formats.pcap.walk.RecordWalk`), and every link, IPv4 and UDP
header of the window is then parsed and checked with numpy at once.
Unfragmented datagrams and in-order fragment runs are recognised there;
unfragmented payloads are views of the mapping, so a lidar packet is copied
once, when its sweep is joined. Any record that is anything else (a VLAN tag,
IP options, fragments out of order, a malformed header) goes through the
general record-by-record path of :mod:`dustdata.formats.pcap.reassembly`, in capture
order, with the same counts.
"""

from __future__ import annotations

import contextlib
import mmap
import warnings
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np

from dustdata.formats.pcap.constants import (
    ETHERTYPE_IPV4,
    IP_FLAG_MF,
    IP_FRAGMENT_BITS,
    IP_MAX_BYTES,
    IP_PROTO_UDP,
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_RAW,
    PCAP_HEADER_BYTES,
)
from dustdata.formats.pcap.walk import RecordWalk

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Mapping

    import numpy.typing as npt

    from dustdata.formats.pcap.containers import PcapFile
    from dustdata.formats.pcap.records import CaptureStats, Datagram

    #: The general path: parses one record (timestamp, linktype, buffer, start, end), keeping the reassembly state.
    General = Callable[[int, int, mmap.mmap, int, int], Datagram | None]

#: A payload as handed out: a view of the mapped file, or the bytes of a reassembled datagram.
Payload = bytes | memoryview

#: Records walked and parsed together, at most.
WINDOW_RECORDS = 2048
#: Bytes of capture a window covers, at most: what a batch's payloads are copied into then stays small
#: enough for the allocator to reuse (a window of jumbo packets would otherwise be a 17 MB copy).
WINDOW_BYTES = 4 << 20
#: Mapped pages behind the read position are given back every this many bytes, so memory stays flat.
RELEASE_BYTES = 16 << 20
#: Bytes of each record parsed with numpy: record header, link header, IPv4 and UDP headers.
HEAD_BYTES = 64

#: Link types with a fixed header: (where the ethertype is, or None; where the IPv4 header starts).
LINK_LAYOUTS: dict[int, tuple[int | None, int]] = {
    LINKTYPE_ETHERNET: (12, 14),
    LINKTYPE_LINUX_SLL: (14, 16),
    LINKTYPE_LINUX_SLL2: (0, 20),
    LINKTYPE_RAW: (None, 0),
    LINKTYPE_IPV4: (None, 0),
}


class DatagramBatch:
    """UDP datagrams in the order they became complete: headers as columns, payloads on demand.

    Ask for payloads while the batch is the iterator's latest: the mapping they
    are cut from is released when the iteration ends. Payloads already taken
    stay valid as long as they are referenced.
    """

    __slots__ = ("_block", "_payloads", "dst_port", "length", "src_port", "timestamp_ns")

    def __init__(
        self,
        timestamp_ns: npt.NDArray[np.int64],
        src_port: npt.NDArray[np.int64],
        dst_port: npt.NDArray[np.int64],
        length: npt.NDArray[np.int64],
        payloads: Callable[[npt.NDArray[np.intp]], list[Payload]],
        block: Callable[[npt.NDArray[np.intp]], npt.NDArray[np.uint8] | None] | None = None,
    ) -> None:
        """Columns of ``len(timestamp_ns)`` datagrams; ``payloads`` (and ``block``) materialize chosen ones."""
        self.timestamp_ns = timestamp_ns
        self.src_port = src_port
        self.dst_port = dst_port
        self.length = length
        self._payloads = payloads
        self._block = block

    def __len__(self) -> int:
        """Number of datagrams."""
        return len(self.timestamp_ns)

    def payloads(self, indices: npt.NDArray[np.intp]) -> list[Payload]:
        """The payloads of the datagrams at ``indices``, in that order."""
        return self._payloads(indices) if len(indices) else []

    def block(self, indices: npt.NDArray[np.intp]) -> npt.NDArray[np.uint8] | None:
        """The payloads at ``indices`` as the rows of one array, copied once; None when not all alike.

        Alike means one length, and, when fragmented, split alike (a sensor's
        packets at one MTU): what a sweep of lidar packets is.
        """
        if self._block is None or not len(indices):
            return None
        return self._block(indices)

    @classmethod
    def of(cls, rows: list[tuple[int, int, int, Payload]]) -> DatagramBatch:
        """A batch of datagrams given one by one: (timestamp, source port, destination port, payload)."""
        columns = np.array([row[:3] for row in rows], dtype=np.int64).reshape(-1, 3)
        payloads = [row[3] for row in rows]
        return cls(
            columns[:, 0],
            columns[:, 1],
            columns[:, 2],
            np.array([len(payload) for payload in payloads], dtype=np.int64),
            lambda indices: [payloads[index] for index in indices.tolist()],
        )


@dataclass
class _Window:
    """The headers of a window of records, parsed and classified: one entry per record."""

    offset: npt.NDArray[np.int64]  # where the record (its pcap header) starts
    incl_len: npt.NDArray[np.int64]
    timestamp_ns: npt.NDArray[np.int64]
    fast: npt.NDArray[np.bool_]  # an unfragmented datagram, or part of a clean in-order fragment run
    run: npt.NDArray[np.bool_]  # part of a clean fragment run
    leader: npt.NDArray[np.intp]  # first record of the datagram, or of the fragment train (else itself)
    last: npt.NDArray[np.intp]  # last record of the same
    completes: npt.NDArray[np.bool_]  # a fast record that completes its datagram
    key: npt.NDArray[np.uint64]  # source and destination address
    ident: npt.NDArray[np.int64]
    src_port: npt.NDArray[np.int64]
    dst_port: npt.NDArray[np.int64]
    length: npt.NDArray[np.int64]  # payload bytes of the datagram a leader starts
    piece_start: npt.NDArray[np.int64]  # file offsets of the payload bytes a fast record carries
    piece_end: npt.NDArray[np.int64]
    open_end: bool  # the last record is a fragment with more to come

    def head(self, count: int) -> _Window:
        """The first ``count`` records (a whole number of datagrams)."""
        arrays = {item.name: getattr(self, item.name)[:count] for item in fields(self) if item.name != "open_end"}
        return replace(self, **arrays)


def map_capture(capture: PcapFile) -> mmap.mmap | None:
    """The capture file mapped into memory, or None when it cannot be (a pipe, an empty file)."""
    try:
        return mmap.mmap(capture.chunks.file.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError):
        return None


def mapped_batches(
    capture: PcapFile,
    data: mmap.mmap,
    general: General,
    pending: Mapping[tuple[bytes, int], object],
    finish: Callable[[], None],
) -> Iterator[DatagramBatch]:
    """Datagram batches of a mapped classic pcap file whose link type is in :data:`LINK_LAYOUTS`.

    ``general`` parses a record the slow way; ``pending`` is its reassembly
    state (fragment sets by addresses and id); ``finish`` ends it.
    """
    chunks = capture.chunks
    stats = chunks.stats
    size = len(data)
    view = memoryview(data)
    bytes_view = np.frombuffer(data, dtype=np.uint8)
    head_type = _head_dtype(capture)
    walk_records = RecordWalk(
        bytes_view, little_endian=capture.order == "<", limit=capture.record_limit, head_bytes=HEAD_BYTES
    )
    released = 0
    pos = PCAP_HEADER_BYTES
    try:
        while True:
            # The walk only follows lengths; they are checked below, all at once.
            offsets, walk = walk_records.window(pos, WINDOW_BYTES, WINDOW_RECORDS)
            error, whole = _check_lengths(capture, offsets, walk, size)
            if whole < len(offsets):
                walk = int(offsets[whole])
                offsets = offsets[:whole]
            if len(offsets):
                window = _parse(walk_records.heads(offsets), offsets, head_type, capture)
                if walk < size and window.open_end and window.leader[-1] > 0:
                    # The window ends inside a fragment train: leave it to the next window, whole.
                    walk = int(offsets[window.leader[-1]])
                    window = window.head(int(window.leader[-1]))
                yield from _emit(window, view, bytes_view, data, general, pending, capture)
                pos = walk
                stats.bytes_read = pos
            if error is not None:
                raise error
            if not len(offsets):
                if pos < size:
                    stats.truncated = True
                    warnings.warn(
                        f"{chunks.path}: truncated final record at byte {pos}; ingesting what is whole", stacklevel=3
                    )
                break
            if pos - released > RELEASE_BYTES:
                released = (pos - RELEASE_BYTES // 2) & ~(mmap.PAGESIZE - 1)
                data.madvise(mmap.MADV_DONTNEED, 0, released)
        finish()
    finally:
        del bytes_view
        view.release()
        with contextlib.suppress(BufferError):  # payload views still alive: unmapped with the last of them
            data.close()
        chunks.file.close()


def _check_lengths(
    capture: PcapFile, offsets: npt.NDArray[np.int64], walk_end: int, size: int
) -> tuple[Exception | None, int]:
    """How many walked records are whole, and the error of a length field that cannot be true, if any.

    A record longer than the limit is corruption (raised once the records
    before it are out); one that runs past the end of the file is the
    truncated last record.
    """
    if not len(offsets):
        return None, 0
    lengths = np.append(offsets[1:], walk_end) - offsets - 16
    too_long = np.flatnonzero(lengths > capture.record_limit)
    if len(too_long):
        first = int(too_long[0])
        return capture.corrupt(int(offsets[first]), int(lengths[first])), first
    return None, len(offsets) - int(walk_end > size)


def _head_dtype(capture: PcapFile) -> np.dtype[np.void]:
    """The head of one record as parsed: pcap record header, then the IPv4 and UDP fields."""
    order = capture.order
    ethertype_at, ip_at = LINK_LAYOUTS[capture.linktype]
    ip = 16 + ip_at
    fields: list[tuple[str, str, int]] = [
        ("sec", f"{order}u4", 0),
        ("frac", f"{order}u4", 4),
        ("incl_len", f"{order}u4", 8),
        ("version_ihl", "u1", ip),
        ("total_len", ">u2", ip + 2),
        ("ident", ">u2", ip + 4),
        ("flags_offset", ">u2", ip + 6),
        ("proto", "u1", ip + 9),
        ("addresses", ">u8", ip + 12),
        ("src_port", ">u2", ip + 20),
        ("dst_port", ">u2", ip + 22),
        ("udp_len", ">u2", ip + 24),
    ]
    if ethertype_at is not None:
        fields.append(("ethertype", ">u2", 16 + ethertype_at))
    return np.dtype(
        {
            "names": [name for name, _, _ in fields],
            "formats": [fmt for _, fmt, _ in fields],
            "offsets": [offset for _, _, offset in fields],
            "itemsize": HEAD_BYTES,
        }
    )


def _parse(
    rows: npt.NDArray[np.uint8],
    offset: npt.NDArray[np.int64],
    head_type: np.dtype[np.void],
    capture: PcapFile,
) -> _Window:
    """Parse and classify the heads of a window of records.

    Fast records follow exactly the rules of the general path: an IPv4 header
    without options carrying UDP, within the record (:func:`_udp_over_ipv4`);
    unfragmented with a sane UDP length, or part of a clean fragment run
    (:func:`_fragment_runs`).
    """
    ethertype_at, ip_at = LINK_LAYOUTS[capture.linktype]
    count = len(offset)
    index = np.arange(count)
    head = rows.view(head_type).reshape(count)
    incl_len = head["incl_len"].astype(np.int64)
    data_len = head["total_len"].astype(np.int64) - 20
    flags_offset = head["flags_offset"].astype(np.int64)
    udp_len = head["udp_len"].astype(np.int64)
    ipv4 = _udp_over_ipv4(head, incl_len, ip_at, has_ethertype=ethertype_at is not None)
    fragment = (flags_offset & IP_FRAGMENT_BITS) != 0
    more = (flags_offset & IP_FLAG_MF) != 0
    fragment_offset = (flags_offset & 0x1FFF) * 8
    simple = ipv4 & ~fragment & (udp_len >= 8) & (udp_len <= data_len)
    piece = (
        ipv4
        & fragment
        & (fragment_offset + data_len <= IP_MAX_BYTES - 20)
        & (~more | ((data_len > 0) & (data_len % 8 == 0)))
    )
    key = head["addresses"].astype(np.uint64)
    ident = head["ident"].astype(np.int64)
    run, leader, last = _fragment_runs(piece, more, key, ident, fragment_offset, data_len, udp_len)
    fast = simple | run
    ip_data = offset + 16 + ip_at + 20
    timestamp_ns = head["sec"].astype(np.int64) * 1_000_000_000 + head["frac"].astype(np.int64) * capture.ns_per_unit
    return _Window(
        offset=offset,
        incl_len=incl_len,
        timestamp_ns=timestamp_ns,
        fast=fast,
        run=run,
        leader=leader,
        last=last,
        completes=fast & (last == index),
        key=key,
        ident=ident,
        src_port=head["src_port"].astype(np.int64),
        dst_port=head["dst_port"].astype(np.int64),
        length=udp_len - 8,
        piece_start=ip_data + np.where(leader == index, 8, 0),
        piece_end=np.where(simple, ip_data + udp_len, ip_data + data_len),
        open_end=bool(piece[-1] and more[-1]),
    )


def _udp_over_ipv4(
    head: npt.NDArray[np.void], incl_len: npt.NDArray[np.int64], ip_at: int, *, has_ethertype: bool
) -> npt.NDArray[np.bool_]:
    """Records holding an IPv4 header without options, carrying UDP, whose total length fits the record."""
    total_len = head["total_len"].astype(np.int64)
    ipv4: npt.NDArray[np.bool_] = (
        (head["version_ihl"] == 0x45)
        & (head["proto"] == IP_PROTO_UDP)
        & (incl_len >= ip_at + 20)
        & (total_len >= 20)
        & (ip_at + total_len <= incl_len)
    )
    if has_ethertype:
        ipv4 &= head["ethertype"] == ETHERTYPE_IPV4
    return ipv4


def _fragment_runs(
    piece: npt.NDArray[np.bool_],
    more: npt.NDArray[np.bool_],
    key: npt.NDArray[np.uint64],
    ident: npt.NDArray[np.int64],
    fragment_offset: npt.NDArray[np.int64],
    data_len: npt.NDArray[np.int64],
    udp_len: npt.NDArray[np.int64],
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """Which records are part of a clean fragment run, and each record's first and last of its train.

    A train is records that each continue the previous fragment: same
    addresses and id, starting where it ended (multiples of 8 bytes). It is a
    clean run when it starts at offset 0, ends with a last fragment and the
    UDP length fits what it carries. A record that continues nothing is a
    train of its own.
    """
    count = len(piece)
    follows = np.zeros(count, dtype=bool)
    follows[1:] = (
        piece[1:]
        & piece[:-1]
        & more[:-1]
        & (key[1:] == key[:-1])
        & (ident[1:] == ident[:-1])
        & (fragment_offset[1:] == fragment_offset[:-1] + data_len[:-1])
        & (fragment_offset[1:] > 0)
    )
    leaders = np.flatnonzero(~follows)
    train = np.cumsum(~follows) - 1
    lasts = np.append(leaders[1:] - 1, count - 1)
    run_bytes = np.add.reduceat(data_len, leaders)
    clean = (
        piece[leaders]
        & more[leaders]
        & (fragment_offset[leaders] == 0)
        & ~more[lasts]
        & (lasts > leaders)
        & (udp_len[leaders] >= 8)
        & (udp_len[leaders] <= run_bytes)
    )
    return clean[train], leaders[train], lasts[train]


def _emit(
    window: _Window,
    view: memoryview,
    bytes_view: npt.NDArray[np.uint8],
    data: mmap.mmap,
    general: General,
    pending: Mapping[tuple[bytes, int], object],
    capture: PcapFile,
) -> Iterator[DatagramBatch]:
    """The window's datagrams in capture order: fast stretches as batches, other records one by one."""
    stats = capture.chunks.stats
    linktype = capture.linktype
    count = len(window.offset)
    slow = np.flatnonzero(~window.fast).tolist()
    slow.append(count)
    rows: list[tuple[int, int, int, Payload]] = []
    next_slow = 0
    start = 0
    while start < count:
        while slow[next_slow] < start:
            next_slow += 1
        stop = slow[next_slow]
        slow_until = stop  # records [stop, slow_until] take the general path
        if pending and stop > start:
            conflict = _pending_run(window, start, stop, pending)
            if conflict is not None:
                stop, slow_until = conflict
        if stop > start:
            if rows:
                yield DatagramBatch.of(rows)
                rows = []
            yield _fast_batch(window, view, bytes_view, start, stop, stats)
        for record in range(stop, min(slow_until, count - 1) + 1):
            begin = int(window.offset[record]) + 16
            datagram = general(
                int(window.timestamp_ns[record]), linktype, data, begin, begin + int(window.incl_len[record])
            )
            if datagram is not None:
                rows.append(datagram)
        start = slow_until + 1
    if rows:
        yield DatagramBatch.of(rows)


def _pending_run(
    window: _Window, start: int, stop: int, pending: Mapping[tuple[bytes, int], object]
) -> tuple[int, int] | None:
    """The first fragment run in records [start, stop) whose datagram the general path is already collecting."""
    keys = {(int.from_bytes(addresses, "big"), ident) for addresses, ident in pending}
    leaders = np.flatnonzero(window.run[start:stop] & (window.leader[start:stop] == np.arange(start, stop))) + start
    for leader in leaders.tolist():
        if (int(window.key[leader]), int(window.ident[leader])) in keys:
            return leader, int(window.last[leader])
    return None


def _fast_batch(
    window: _Window, view: memoryview, bytes_view: npt.NDArray[np.uint8], start: int, stop: int, stats: CaptureStats
) -> DatagramBatch:
    """The datagrams completed by fast records [start, stop)."""
    done = np.flatnonzero(window.completes[start:stop]) + start
    leader = window.leader[done]
    stats.records += stop - start
    stats.udp_datagrams += len(done)
    stats.fragments += int(np.count_nonzero(window.run[start:stop]))
    stats.reassembled += int(np.count_nonzero(leader != done))

    def payloads(indices: npt.NDArray[np.intp]) -> list[Payload]:
        firsts, lasts = leader[indices], done[indices]
        if (firsts == lasts).all():  # unfragmented: views of the file, no copy
            begins, ends = window.piece_start[firsts].tolist(), window.piece_end[firsts].tolist()
            return [view[begin:end] for begin, end in zip(begins, ends, strict=True)]
        return _reassemble(window, view, bytes_view, firsts, lasts)

    def block(indices: npt.NDArray[np.intp]) -> npt.NDArray[np.uint8] | None:
        firsts, lasts = leader[indices], done[indices]
        if not (firsts == lasts).all():
            return _join_alike(window, bytes_view, firsts, lasts)
        begins, ends = window.piece_start[firsts], window.piece_end[firsts]
        size = int(ends[0] - begins[0])
        if not (ends - begins == size).all() or not size:
            return None
        return np.ascontiguousarray(_rows(bytes_view, begins, size))

    return DatagramBatch(
        window.timestamp_ns[done],
        window.src_port[leader],
        window.dst_port[leader],
        window.length[leader],
        payloads,
        block,
    )


def _reassemble(
    window: _Window,
    view: memoryview,
    bytes_view: npt.NDArray[np.uint8],
    firsts: npt.NDArray[np.intp],
    lasts: npt.NDArray[np.intp],
) -> list[Payload]:
    """Datagrams from records [first, last] each, cut to their UDP length."""
    alike = _reassemble_alike(window, bytes_view, firsts, lasts)
    if alike is not None:
        return alike
    payloads: list[Payload] = []
    for first, last in zip(firsts.tolist(), lasts.tolist(), strict=True):
        begins = window.piece_start[first : last + 1].tolist()
        ends = window.piece_end[first : last + 1].tolist()
        joined = b"".join([view[begin:end] for begin, end in zip(begins, ends, strict=True)])
        wanted = int(window.length[first])
        payloads.append(joined if len(joined) == wanted else joined[:wanted])
    return payloads


def _reassemble_alike(
    window: _Window, bytes_view: npt.NDArray[np.uint8], firsts: npt.NDArray[np.intp], lasts: npt.NDArray[np.intp]
) -> list[Payload] | None:
    """Datagrams fragmented alike, as views of the rows of :func:`_join_alike`; None when they are not."""
    joined = _join_alike(window, bytes_view, firsts, lasts)
    if joined is None:
        return None
    total = joined.shape[1]
    flat = joined.reshape(-1).data
    return [flat[offset : offset + total] for offset in range(0, len(firsts) * total, total)]


def _join_alike(
    window: _Window, bytes_view: npt.NDArray[np.uint8], firsts: npt.NDArray[np.intp], lasts: npt.NDArray[np.intp]
) -> npt.NDArray[np.uint8] | None:
    """Datagrams fragmented alike (a sensor's packets at one MTU), reassembled as the rows of one array.

    The n-th fragments of all the datagrams are copied into their place in
    the rows at once (:func:`_rows`), instead of slicing and joining fragment
    by fragment (4x slower). None when the datagrams are not fragmented alike.
    """
    pieces = lasts - firsts + 1
    if not (pieces == pieces[0]).all():
        return None
    records = firsts[:, None] + np.arange(int(pieces[0]))
    begins = window.piece_start[records]
    sizes = window.piece_end[records] - begins
    total = int(sizes[0].sum())
    if not (sizes == sizes[0]).all() or not (window.length[firsts] == total).all():
        return None
    joined = np.empty((len(firsts), total), dtype=np.uint8)
    at = 0
    for piece, size in enumerate(sizes[0].tolist()):
        joined[:, at : at + size] = _rows(bytes_view, begins[:, piece], size)
        at += size
    return joined


def _rows(bytes_view: npt.NDArray[np.uint8], begins: npt.NDArray[np.int64], size: int) -> npt.NDArray[np.uint8]:
    """The ``size`` bytes at each of ``begins`` as the rows of a view, without a copy when they are evenly spaced.

    A sensor's datagrams, fragmented alike, are evenly spaced in a capture
    unless something came between them; otherwise the rows are gathered,
    each as one element of a view with an element at every byte.
    """
    if len(begins) > 1:
        spacing = int(begins[1] - begins[0])
        if spacing > 0 and int(begins[-1]) + size <= len(bytes_view) and (np.diff(begins) == spacing).all():
            return np.lib.stride_tricks.as_strided(
                bytes_view[int(begins[0]) :], (len(begins), size), (spacing, 1), writeable=False
            )
    every = np.ndarray((len(bytes_view) - size + 1,), f"V{size}", bytes_view, strides=(1,))
    rows: npt.NDArray[np.uint8] = every[begins].view(np.uint8).reshape(len(begins), size)
    return rows
