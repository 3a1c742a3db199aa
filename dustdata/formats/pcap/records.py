"""What reading a capture yields: UDP datagrams and the counts kept while reading."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple


class Datagram(NamedTuple):
    """One UDP datagram as captured.

    ``timestamp_ns`` is the capture time of the record that completed it (the
    last fragment to arrive), in nanoseconds since the epoch. A named tuple:
    readers make hundreds of thousands a second, and a tuple is the cheapest
    immutable record Python builds.
    """

    timestamp_ns: int
    src_port: int
    dst_port: int
    payload: bytes


@dataclass
class CaptureStats:
    """Counts filled in while a capture is read, for reports and sanity checks."""

    records: int = 0
    udp_datagrams: int = 0
    fragments: int = 0
    reassembled: int = 0
    incomplete_fragments: int = 0
    non_udp: int = 0
    truncated: bool = False
    bytes_read: int = 0
    #: IPv4/UDP records whose headers contradict their length (cut by snaplen, corrupt) - dropped
    malformed: int = 0
    #: datagrams that came over IPv6 (read by the general, record-by-record path)
    ipv6_datagrams: int = 0
