"""Helpers for Ouster tests: real lidar packets, re-numbered into synthetic streams."""

from __future__ import annotations

from typing import TYPE_CHECKING

from dustdata.formats.ouster.metadata import SensorInfo, parse_metadata
from dustdata.formats.pcap.read import iter_datagrams

from conftest import OUSTER_DATA

if TYPE_CHECKING:
    from collections.abc import Sequence


def real_packets(stem: str) -> tuple[SensorInfo, list[bytes]]:
    """Metadata and the lidar packets of one shared capture (one whole sweep)."""
    info = parse_metadata(OUSTER_DATA / f"{stem}.json")
    packets = [d.payload for d in iter_datagrams(OUSTER_DATA / f"{stem}.pcap") if len(d.payload) == info.packet_size]
    return info, packets


def with_frame_id(info: SensorInfo, packet: bytes, frame_id: int) -> bytes:
    """A copy of a packet claiming another sweep counter."""
    data = bytearray(packet)
    if info.profile.header == "legacy":
        column = len(packet) // info.columns_per_packet
        for index in range(info.columns_per_packet):
            data[index * column + 10 : index * column + 12] = frame_id.to_bytes(2, "little")
    else:
        data[2:4] = frame_id.to_bytes(2, "little")
    return bytes(data)


def stream(info: SensorInfo, packets: Sequence[bytes], frame_ids: Sequence[int]) -> list[bytes]:
    """Whole sweeps with the given frame ids, in order."""
    return [with_frame_id(info, packet, frame_id) for frame_id in frame_ids for packet in packets]
