"""Constants of the capture formats (libpcap, pcapng) and the network headers in them.

Shared by the reader and the writer so that both speak exactly the same layout.
"""

from __future__ import annotations

import struct
from typing import Literal

LINKTYPE_NULL = 0  # BSD loopback, 4-byte address family in the capturing host's byte order
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101  # raw IP, version in the first nibble
LINKTYPE_LOOP = 108  # OpenBSD loopback, address family in network byte order
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276
SUPPORTED_LINKTYPES = frozenset(
    {
        LINKTYPE_NULL,
        LINKTYPE_ETHERNET,
        LINKTYPE_RAW,
        LINKTYPE_LOOP,
        LINKTYPE_LINUX_SLL,
        LINKTYPE_IPV4,
        LINKTYPE_IPV6,
        LINKTYPE_LINUX_SLL2,
    }
)


PCAP_MAGICS: dict[bytes, tuple[Literal["<", ">"], int]] = {
    # first four bytes -> (byte order, nanoseconds per fraction unit)
    b"\xd4\xc3\xb2\xa1": ("<", 1000),
    b"\xa1\xb2\xc3\xd4": (">", 1000),
    b"\x4d\x3c\xb2\xa1": ("<", 1),
    b"\xa1\xb2\x3c\x4d": (">", 1),
}
PCAPNG_SHB = b"\x0a\x0d\x0d\x0a"
PCAPNG_BYTE_ORDERS: dict[bytes, Literal["<", ">"]] = {b"\x4d\x3c\x2b\x1a": "<", b"\x1a\x2b\x3c\x4d": ">"}
PCAP_HEADER_BYTES = 24
BLOCK_SHB = 0x0A0D0D0A
BLOCK_IDB = 1
BLOCK_PB = 2  # obsolete Packet Block
BLOCK_SPB = 3
BLOCK_EPB = 6
OPT_END = 0
OPT_IF_TSRESOL = 9
OPT_IF_TSOFFSET = 14

ETHERTYPE_IPV4 = 0x0800
ETHERTYPE_IPV6 = 0x86DD
ETHERTYPE_VLANS = (0x8100, 0x88A8, 0x9100)
IP_PROTO_UDP = 17
IP_MAX_BYTES = 65535
IP_FLAG_MF = 0x2000
IP_FRAGMENT_BITS = 0x3FFF  # MF flag and fragment offset: zero means not a fragment
ETHERNET_MIN_FRAME = 60  # without FCS; shorter frames are padded on the wire

IPV6_HEADER_BYTES = 40
#: IPv6 extension headers a UDP datagram may sit behind: hop-by-hop, routing, destination options.
IPV6_OPTION_HEADERS = frozenset({0, 43, 60})
IPV6_FRAGMENT_HEADER = 44
IPV6_AUTH_HEADER = 51  # its length counts 4-byte units, less 2
IPV6_FRAGMENT_MORE = 0x0001
#: The address family of IPv6 in BSD loopback headers: OpenBSD and NetBSD, FreeBSD, macOS.
AF_INET6_VALUES = frozenset({24, 28, 30})

U16 = struct.Struct(">H")
#: version/IHL, total length, id, flags/fragment offset, protocol, source and destination address
IPV4 = struct.Struct(">BxHHHxBxx8s")
#: payload length, next header, source and destination address
IPV6 = struct.Struct(">4xHBx32s")
#: next header, fragment offset and flags, identification
IPV6_FRAGMENT = struct.Struct(">BxHI")
UDP = struct.Struct(">HHH")
#: Ethernet's ethertype followed by the IPv4 fields above, and then by the UDP ones
ETHER_IPV4 = struct.Struct(">HBxHHHxBxx8s")
ETHER_IPV4_UDP = struct.Struct(">HBxHHHxBxx8sHHH")
