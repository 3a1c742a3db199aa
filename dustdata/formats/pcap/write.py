"""Write captures of UDP datagrams as a sensor host's network stack would.

IPv4 fragments at an MTU (8-byte multiples, valid header checksums, one IP id
per datagram), or IPv6 ones (fragment headers, UDP checksums), under
Ethernet, VLAN, Linux cooked or raw IP framing, in classic pcap (micro- or
nanosecond) or pcapng. For the simulator and tests.
"""

from __future__ import annotations

import ipaddress
import secrets
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, BinaryIO, Literal

from dustdata.formats.pcap.constants import (
    BLOCK_EPB,
    BLOCK_IDB,
    BLOCK_SHB,
    ETHERNET_MIN_FRAME,
    ETHERTYPE_IPV4,
    ETHERTYPE_IPV6,
    IP_FLAG_MF,
    IP_MAX_BYTES,
    IP_PROTO_UDP,
    IPV6_FRAGMENT_HEADER,
    IPV6_HEADER_BYTES,
    LINKTYPE_ETHERNET,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_RAW,
    OPT_END,
    OPT_IF_TSRESOL,
    U16,
    UDP,
)

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator
    from pathlib import Path

    from dustdata.formats.pcap.records import Datagram

_FIRST_SEC_OUT_OF_RANGE = 1 << 32
#: Default source and destination address of each IP version: the sensor's and the host's link-local ones.
_ADDRESSES = {4: ("169.254.0.2", "169.254.0.1"), 6: ("fe80::2", "fe80::1")}


def write_capture(
    path: Path,
    datagrams: Iterable[Datagram],
    *,
    fmt: Literal["pcap", "pcap-ns", "pcapng"] = "pcap",
    byte_order: Literal["<", ">"] = "<",
    link: Literal["ethernet", "vlan", "sll", "raw"] = "ethernet",
    mtu: int | None = 1500,
    src_ip: str | None = None,
    dst_ip: str | None = None,
    snaplen: int = 65535,
    ip_version: Literal[4, 6] = 4,
) -> None:
    """Write ``datagrams`` as a capture of IPv4 (or IPv6) UDP packets, atomically and deterministically.

    ``mtu=None`` writes each datagram as one (jumbo) packet; otherwise larger
    datagrams become IP fragments carrying multiples of 8 payload bytes.
    IP ids count up from 0 per datagram. Addresses default to link-local
    ones of the version. Classic ``pcap`` keeps microseconds (timestamps are
    floored); ``pcap-ns`` and ``pcapng`` keep nanoseconds.
    """
    if ip_version not in (4, 6):
        raise ValueError(f"unknown IP version {ip_version!r}")
    header = 20 if ip_version == 4 else IPV6_HEADER_BYTES + 8
    if mtu is not None and mtu < header + 8:
        raise ValueError(f"mtu {mtu} cannot carry an IPv{ip_version} fragment")
    source, destination = _ADDRESSES[ip_version]
    address = ipaddress.IPv4Address if ip_version == 4 else ipaddress.IPv6Address
    framing = _Framing(
        link=link,
        mtu=mtu,
        addresses=address(src_ip or source).packed + address(dst_ip or destination).packed,
    )
    linktype = LINKTYPE_LINUX_SLL if link == "sll" else LINKTYPE_RAW if link == "raw" else LINKTYPE_ETHERNET
    write_records(
        path,
        framing.frames(datagrams),
        linktype=linktype,
        fmt=fmt,
        byte_order=byte_order,
        snaplen=snaplen,
    )


def write_records(
    path: Path,
    records: Iterable[tuple[int, bytes]],
    *,
    linktype: int,
    fmt: Literal["pcap", "pcap-ns", "pcapng"] = "pcap",
    byte_order: Literal["<", ">"] = "<",
    snaplen: int = 65535,
) -> None:
    """Write ``(timestamp_ns, frame)`` records of one link type; frames are cut at ``snaplen``."""
    if fmt not in ("pcap", "pcap-ns", "pcapng"):
        raise ValueError(f"unknown capture format {fmt!r}")
    if byte_order not in ("<", ">"):
        raise ValueError(f"unknown byte order {byte_order!r}")
    if not 0 < snaplen < 1 << 32:
        raise ValueError(f"snaplen {snaplen} out of range")
    temporary = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        with temporary.open("xb", buffering=1 << 20) as file:
            if fmt == "pcapng":
                _write_pcapng(file, records, linktype, byte_order, snaplen)
            else:
                _write_pcap(file, records, linktype, byte_order, snaplen, nanoseconds=fmt == "pcap-ns")
        # Renaming makes the file appear whole or not at all; no fsync: captures are regenerable and
        # durability against power loss is not worth its cost for many small simulated files.
        temporary.replace(path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def _write_pcap(
    file: BinaryIO,
    records: Iterable[tuple[int, bytes]],
    linktype: int,
    order: str,
    snaplen: int,
    *,
    nanoseconds: bool,
) -> None:
    magic = 0xA1B23C4D if nanoseconds else 0xA1B2C3D4
    file.write(struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, snaplen, linktype))
    record_header = struct.Struct(order + "IIII")
    for timestamp_ns, frame in records:
        seconds, nanos = divmod(_check_timestamp(timestamp_ns), 1_000_000_000)
        kept = frame[:snaplen]
        fraction = nanos if nanoseconds else nanos // 1000
        file.write(record_header.pack(seconds, fraction, len(kept), len(frame)))
        file.write(kept)


def _write_pcapng(
    file: BinaryIO,
    records: Iterable[tuple[int, bytes]],
    linktype: int,
    order: str,
    snaplen: int,
) -> None:
    # Section header: byte-order magic, version 1.0, section length unknown (-1), no options.
    file.write(_pcapng_block(order, BLOCK_SHB, struct.pack(order + "IHHq", 0x1A2B3C4D, 1, 0, -1)))
    tsresol_ns = struct.pack(order + "HHB3x", OPT_IF_TSRESOL, 1, 9) + struct.pack(order + "HH", OPT_END, 0)
    file.write(_pcapng_block(order, BLOCK_IDB, struct.pack(order + "HHI", linktype, 0, snaplen) + tsresol_ns))
    packet_header = struct.Struct(order + "IIIIIII")  # type, length, interface, ts high, ts low, cap, orig
    trailer = struct.Struct(order + "I")
    for timestamp_ns, frame in records:
        ts = _check_timestamp(timestamp_ns)
        kept = frame[:snaplen]
        padding = -len(kept) % 4
        block_len = 32 + len(kept) + padding
        file.write(packet_header.pack(BLOCK_EPB, block_len, 0, ts >> 32, ts & 0xFFFFFFFF, len(kept), len(frame)))
        file.write(kept)
        file.write(b"\x00" * padding + trailer.pack(block_len))


def _pcapng_block(order: str, block_type: int, body: bytes) -> bytes:
    body += b"\x00" * (-len(body) % 4)
    length = len(body) + 12
    return struct.pack(order + "II", block_type, length) + body + struct.pack(order + "I", length)


def _check_timestamp(timestamp_ns: int) -> int:
    if not 0 <= timestamp_ns < _FIRST_SEC_OUT_OF_RANGE * 1_000_000_000:
        raise ValueError(f"timestamp {timestamp_ns} ns does not fit a capture record")
    return timestamp_ns


def ipv4_checksum(header: bytes) -> int:
    """Return the RFC 791 header checksum of ``header`` (whose checksum field is zero)."""
    total = int(sum(struct.unpack(f">{len(header) // 2}H", header)))
    while total > 0xFFFF:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def udp6_checksum(addresses: bytes, segment: bytes) -> int:
    """The UDP checksum over IPv6 (RFC 8200 pseudo-header), which IPv6 makes mandatory; never 0."""
    data = addresses + struct.pack(">IxxxB", len(segment), IP_PROTO_UDP) + segment
    checksum = ipv4_checksum(data + b"\x00" * (len(data) % 2))
    return checksum or 0xFFFF


@dataclass
class _Framing:
    """Wraps datagrams in IPv4 (fragmenting at the MTU) and a link-layer header."""

    link: Literal["ethernet", "vlan", "sll", "raw"]
    mtu: int | None
    addresses: bytes  # source then destination address: 8 bytes (IPv4) or 32 (IPv6)
    next_ident: int = 0

    @property
    def ipv6(self) -> bool:
        """Whether the addresses are IPv6 ones."""
        return len(self.addresses) == 32

    _SRC_MAC = bytes.fromhex("bc0fa7000002")  # an Ouster-registered OUI, like the sensor's own
    _DST_MAC = bytes.fromhex("020000000001")  # locally administered: the recording host
    _VLAN_TAG = struct.pack(">HH", 0x8100, 100)

    def frames(self, datagrams: Iterable[Datagram]) -> Iterator[tuple[int, bytes]]:
        for datagram in datagrams:
            for packet in self._packets(datagram):
                yield datagram.timestamp_ns, self._link_header(packet)

    def _packets(self, datagram: Datagram) -> Iterator[bytes]:
        if self.ipv6:
            yield from self._packets6(datagram)
            return
        udp_len = 8 + len(datagram.payload)
        if 20 + udp_len > IP_MAX_BYTES:
            raise ValueError(f"a {len(datagram.payload)}-byte payload does not fit one IPv4 datagram")
        if not (0 <= datagram.src_port <= 0xFFFF and 0 <= datagram.dst_port <= 0xFFFF):
            raise ValueError(f"ports {datagram.src_port}, {datagram.dst_port} out of range")
        ip_payload = UDP.pack(datagram.src_port, datagram.dst_port, udp_len) + b"\x00\x00" + datagram.payload
        ident = self.next_ident
        self.next_ident = (ident + 1) & 0xFFFF
        if self.mtu is None or 20 + udp_len <= self.mtu:
            yield self._ip_header(len(ip_payload), ident, 0) + ip_payload
            return
        step = (self.mtu - 20) // 8 * 8
        for offset in range(0, udp_len, step):
            piece = ip_payload[offset : offset + step]
            more = IP_FLAG_MF if offset + step < udp_len else 0
            yield self._ip_header(len(piece), ident, more | offset // 8) + piece

    def _packets6(self, datagram: Datagram) -> Iterator[bytes]:
        """IPv6 packets of a datagram: one, or fragments behind a fragment header."""
        udp_len = 8 + len(datagram.payload)
        if udp_len > IP_MAX_BYTES:
            raise ValueError(f"a {len(datagram.payload)}-byte payload does not fit one IPv6 datagram")
        if not (0 <= datagram.src_port <= 0xFFFF and 0 <= datagram.dst_port <= 0xFFFF):
            raise ValueError(f"ports {datagram.src_port}, {datagram.dst_port} out of range")
        unchecked = UDP.pack(datagram.src_port, datagram.dst_port, udp_len) + b"\x00\x00" + datagram.payload
        segment = unchecked[:6] + U16.pack(udp6_checksum(self.addresses, unchecked)) + unchecked[8:]
        ident = self.next_ident
        self.next_ident = (ident + 1) & 0xFFFFFFFF
        if self.mtu is None or IPV6_HEADER_BYTES + udp_len <= self.mtu:
            yield self._ip6_header(udp_len, IP_PROTO_UDP) + segment
            return
        step = (self.mtu - IPV6_HEADER_BYTES - 8) // 8 * 8
        for offset in range(0, udp_len, step):
            piece = segment[offset : offset + step]
            more = 1 if offset + step < udp_len else 0
            fragment = struct.pack(">BxHI", IP_PROTO_UDP, offset | more, ident)
            yield self._ip6_header(8 + len(piece), IPV6_FRAGMENT_HEADER) + fragment + piece

    def _ip6_header(self, payload_len: int, next_header: int) -> bytes:
        # version 6, no traffic class or flow label, hop limit 64
        return struct.pack(">IHBB", 6 << 28, payload_len, next_header, 64) + self.addresses

    def _ip_header(self, payload_len: int, ident: int, flags_offset: int) -> bytes:
        header = struct.pack(">BBHHHBBH", 0x45, 0, 20 + payload_len, ident, flags_offset, 64, IP_PROTO_UDP, 0)
        header += self.addresses
        return header[:10] + U16.pack(ipv4_checksum(header)) + header[12:]

    def _link_header(self, packet: bytes) -> bytes:
        if self.link == "raw":
            return packet
        ethertype = ETHERTYPE_IPV6 if self.ipv6 else ETHERTYPE_IPV4
        if self.link == "sll":
            # packet type 0 (to us), ARPHRD_ETHER, 6-byte sender address padded to 8, protocol
            return struct.pack(">HHH8sH", 0, 1, 6, self._SRC_MAC, ethertype) + packet
        tag = self._VLAN_TAG if self.link == "vlan" else b""
        frame = self._DST_MAC + self._SRC_MAC + tag + U16.pack(ethertype) + packet
        minimum = ETHERNET_MIN_FRAME + len(tag)
        return frame if len(frame) >= minimum else frame + b"\x00" * (minimum - len(frame))
