"""The general record-by-record path: link, IPv4/IPv6 and UDP headers, and fragment reassembly.

Captures made without jumbo frames split every lidar packet into IP
fragments. IPv6 datagrams (behind any option headers, fragmented or not)
are only read here: the fast paths take IPv4. :class:`Reassembler` parses any record the fast paths of
:mod:`dustdata.formats.pcap.read` and :mod:`dustdata.formats.pcap.windows` do
not take, and keeps the fragment sets being reassembled, bounded in number
and age as a host's network stack bounds them. :class:`FragmentRun` is the
fast paths' own state for the usual case, fragments arriving in order, and
hands an interrupted run over to the reassembler.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from dustdata.formats.pcap.constants import (
    AF_INET6_VALUES,
    ETHERTYPE_IPV4,
    ETHERTYPE_IPV6,
    ETHERTYPE_VLANS,
    IP_FLAG_MF,
    IP_FRAGMENT_BITS,
    IP_MAX_BYTES,
    IP_PROTO_UDP,
    IPV4,
    IPV6,
    IPV6_AUTH_HEADER,
    IPV6_FRAGMENT,
    IPV6_FRAGMENT_HEADER,
    IPV6_FRAGMENT_MORE,
    IPV6_HEADER_BYTES,
    IPV6_OPTION_HEADERS,
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_IPV6,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_LOOP,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    U16,
    UDP,
)
from dustdata.formats.pcap.records import Datagram

if TYPE_CHECKING:
    from dustdata.formats.pcap.containers import ReadableBuffer
    from dustdata.formats.pcap.records import CaptureStats

#: IPv4 datagrams being reassembled at once; the oldest is dropped beyond this.
MAX_PENDING_REASSEMBLIES = 64
#: A fragment set older than this (capture time) is dropped, as a host's stack would.
REASSEMBLY_TIMEOUT_NS = 30_000_000_000

#: Fragment sets being reassembled, by source and destination address (8 bytes for IPv4, 32 for IPv6)
#: and IP id, oldest first.
Pending = dict[tuple[bytes, int], "_FragmentSet"]


class Reassembler:
    """Link, IPv4 and UDP headers record by record, and the fragment sets being reassembled."""

    def __init__(self, stats: CaptureStats) -> None:
        """Start with no fragment pending; counts go to ``stats``."""
        self.stats = stats
        self.pending: Pending = {}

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
            ip, version = _ip_start(linktype, buf, start, end)
            if version == 6:
                return self._ipv6(ts, buf, ip, end)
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

    def _ipv6(self, ts: int, buf: ReadableBuffer, ip: int, end: int) -> Datagram | None:
        """The datagram an IPv6 packet at ``ip`` carries or completes, behind any option headers."""
        stats = self.stats
        found = _ipv6_udp(buf, ip, end)
        if found == "malformed":
            stats.malformed += 1
            return None
        if found == "non_udp":
            stats.non_udp += 1
            return None
        data, ip_end, addresses, fragment = found
        if fragment is None:
            datagram = self._udp(ts, buf, data, ip_end)
        else:
            offset_flags, ident = fragment
            # In IPv4's terms: more-fragments flag and offset in 8-byte units.
            flags_offset = (IP_FLAG_MF if offset_flags & IPV6_FRAGMENT_MORE else 0) | offset_flags >> 3
            datagram = self._fragment(ts, (addresses, ident), flags_offset, bytes(buf[data:ip_end]))
        if datagram is not None:
            stats.ipv6_datagrams += 1
        return datagram

    def _udp(self, ts: int, buf: ReadableBuffer, start: int, end: int) -> Datagram | None:
        """The datagram of a UDP header and payload in ``buf[start:end]``, honouring the UDP length."""
        if start + 8 <= end:
            src_port, dst_port, udp_len = UDP.unpack_from(buf, start)
            if 8 <= udp_len <= end - start:
                self.stats.udp_datagrams += 1
                return Datagram(ts, src_port, dst_port, buf[start + 8 : start + udp_len])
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


@dataclass(slots=True)
class FragmentRun:
    """IPv4 fragments of one datagram that have so far arrived in order, back to back."""

    addresses: bytes
    ident: int
    first_ts: int
    received: int  # IP payload bytes so far, the UDP header included
    parts: list[bytes]  # the data after the UDP header, fragment by fragment
    src_port: int
    dst_port: int
    udp_len: int

    def datagram(self, ts: int, stats: CaptureStats) -> Datagram | None:
        """The datagram of the completed run, honouring the UDP length."""
        payload = b"".join(self.parts)
        if not 8 <= self.udp_len <= len(payload) + 8:
            stats.malformed += 1
            return None
        stats.reassembled += 1
        stats.udp_datagrams += 1
        if self.udp_len < len(payload) + 8:
            payload = payload[: self.udp_len - 8]
        return Datagram(ts, self.src_port, self.dst_port, payload)

    def hand_over(self, reassembler: Reassembler) -> None:
        """Give an interrupted run to the general path as the pending set it would have made."""
        self.parts[0] = UDP.pack(self.src_port, self.dst_port, self.udp_len) + b"\x00\x00" + self.parts[0]
        pending = reassembler.pending
        if pending:
            _evict(pending, self.first_ts, reassembler.stats)
        pending[self.addresses, self.ident] = _FragmentSet(self.first_ts, self.parts, next_offset=self.received)


#: Link types that name their network protocol: (where the ethertype is, where the link header ends).
_ETHERTYPE_LINKS = {LINKTYPE_ETHERNET: (12, 14), LINKTYPE_LINUX_SLL: (14, 16), LINKTYPE_LINUX_SLL2: (0, 20)}
_IP_VERSIONS = {ETHERTYPE_IPV4: 4, ETHERTYPE_IPV6: 6}
#: Extension headers walked to find UDP, the fragment header among them.
_IPV6_HEADERS = IPV6_OPTION_HEADERS | {IPV6_AUTH_HEADER, IPV6_FRAGMENT_HEADER}


def _ip_start(linktype: int, buf: ReadableBuffer, start: int, end: int) -> tuple[int, int]:
    """Where the IP header of a frame starts and its version (4 or 6); (-1, 0) when it carries no IP."""
    layout = _ETHERTYPE_LINKS.get(linktype)
    if layout is None:
        return _untyped_ip_start(linktype, buf, start, end)
    type_at, header_end = start + layout[0], start + layout[1]
    if header_end > end:
        return -1, 0
    ethertype = U16.unpack_from(buf, type_at)[0]
    while ethertype in ETHERTYPE_VLANS and header_end + 4 <= end:
        ethertype = U16.unpack_from(buf, header_end + 2)[0]
        header_end += 4
    version = _IP_VERSIONS.get(ethertype, 0)
    return (header_end, version) if version else (-1, 0)


def _untyped_ip_start(linktype: int, buf: ReadableBuffer, start: int, end: int) -> tuple[int, int]:
    """:func:`_ip_start` for link types without an ethertype: raw IP, IPv4 or IPv6 only, BSD loopback."""
    if linktype == LINKTYPE_RAW:
        version = buf[start] >> 4 if end > start else 0
        return (start, version) if version in (4, 6) else (-1, 0)
    if linktype in (LINKTYPE_IPV4, LINKTYPE_IPV6):
        return start, 4 if linktype == LINKTYPE_IPV4 else 6
    if linktype in (LINKTYPE_NULL, LINKTYPE_LOOP):
        return _loopback_start(buf, start, end)
    return -1, 0


def _ipv6_udp(
    buf: ReadableBuffer, ip: int, end: int
) -> tuple[int, int, bytes, tuple[int, int] | None] | Literal["malformed", "non_udp"]:
    """Where the UDP header (or fragment data) of an IPv6 packet starts and ends, its addresses and fragment header.

    The fragment header is (offset and flags, identification); after it
    comes data, which names UDP as what the first fragment begins with.
    """
    if ip > end - IPV6_HEADER_BYTES or buf[ip] >> 4 != 6:
        return "non_udp"
    payload_len, next_header, addresses = IPV6.unpack_from(buf, ip)
    data = ip + IPV6_HEADER_BYTES
    ip_end = data + payload_len  # drops Ethernet padding and FCS
    if not payload_len:  # nothing, or a jumbogram (not read)
        return "non_udp"
    if ip_end > end:
        return "malformed"
    fragment: tuple[int, int] | None = None
    while fragment is None and next_header in _IPV6_HEADERS and data + 8 <= ip_end:
        if next_header == IPV6_FRAGMENT_HEADER:
            next_header, offset_flags, ident = IPV6_FRAGMENT.unpack_from(buf, data)
            fragment = (offset_flags, ident)
            data += 8
        else:
            units = buf[data + 1]
            length = (units + 2) * 4 if next_header == IPV6_AUTH_HEADER else (units + 1) * 8
            next_header = buf[data]
            data += length
    if data > ip_end or (fragment is None and next_header in _IPV6_HEADERS):
        return "malformed"
    if next_header != IP_PROTO_UDP:
        return "non_udp"
    return data, ip_end, addresses, fragment


def _loopback_start(buf: ReadableBuffer, start: int, end: int) -> tuple[int, int]:
    """A BSD loopback frame: a 4-byte address family (in either byte order), then IPv4 or IPv6."""
    if start + 4 > end:
        return -1, 0
    family = bytes(buf[start : start + 4])
    value = int.from_bytes(family, "little")
    if value > 0xFFFF:  # written in the other byte order
        value = int.from_bytes(family, "big")
    if value == 2:  # AF_INET everywhere
        return start + 4, 4
    return (start + 4, 6) if value in AF_INET6_VALUES else (-1, 0)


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


def _evict(pending: Pending, now_ns: int, stats: CaptureStats) -> None:
    """Make room for a new fragment set: drop the oldest beyond the bound or the timeout."""
    while pending:
        oldest_key = next(iter(pending))
        if len(pending) < MAX_PENDING_REASSEMBLIES and now_ns - pending[oldest_key].first_ts <= REASSEMBLY_TIMEOUT_NS:
            return
        del pending[oldest_key]
        stats.incomplete_fragments += 1
