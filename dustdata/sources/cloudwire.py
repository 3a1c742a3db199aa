"""``sensor_msgs/PointCloud2`` read straight from its serialized bytes (ROS 1 or CDR), data not copied.

The generic deserializer copies the point bytes into a new array; clouds are most of a
lidar bag's bytes, so the source reads the fixed PointCloud2 layout itself and keeps
``data`` as a view of the message buffer. Anything that does not parse exactly gives
None and the caller falls back to the generic deserializer.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from dustdata.sources.pointcloud2 import PointFieldSpec


@dataclass(frozen=True)
class Stamp:
    """``builtin_interfaces/Time``."""

    sec: int
    nanosec: int


@dataclass(frozen=True)
class CloudHeader:
    """``std_msgs/Header`` (``seq`` is 0 for ROS 2, which has none)."""

    stamp: Stamp
    frame_id: str
    seq: int


@dataclass(frozen=True)
class WireCloud:
    """The PointCloud2 fields :func:`dustdata.sources.pointcloud2.cloud_points` reads."""

    header: CloudHeader
    height: int
    width: int
    fields: list[PointFieldSpec]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: memoryview
    is_dense: bool


class _Cursor:
    """Reads little/big-endian scalars with CDR alignment (relative to ``base``) or none (ROS 1)."""

    def __init__(self, buffer: memoryview, start: int, *, order: str, align: bool) -> None:
        self.buffer, self.offset, self.base = buffer, start, start
        self.u32 = struct.Struct(order + "I")
        self.i32 = struct.Struct(order + "i")
        self.align = align

    def _aligned(self, size: int) -> None:
        if self.align:
            self.offset += -(self.offset - self.base) % size

    def uint32(self) -> int:
        self._aligned(4)
        (value,) = self.u32.unpack_from(self.buffer, self.offset)
        self.offset += 4
        return int(value)

    def int32(self) -> int:
        self._aligned(4)
        (value,) = self.i32.unpack_from(self.buffer, self.offset)
        self.offset += 4
        return int(value)

    def uint8(self) -> int:
        value = self.buffer[self.offset]
        self.offset += 1
        return int(value)

    def raw(self, size: int) -> memoryview:
        if size < 0 or self.offset + size > len(self.buffer):
            raise ValueError("truncated")
        view = self.buffer[self.offset : self.offset + size]
        self.offset += size
        return view

    def string(self, *, nul: bool) -> str:
        size = self.uint32()
        text = bytes(self.raw(size))
        return (text[:-1] if nul and text.endswith(b"\0") else text).decode("utf-8")


def parse_pointcloud2(raw: bytes | memoryview, *, ros2: bool) -> WireCloud | None:
    """The PointCloud2 in ``raw`` (ROS 1 serialization, or CDR with ``ros2``), or None if it does not parse."""
    buffer = memoryview(raw).cast("B")
    try:
        if ros2:
            if len(buffer) < 4 or buffer[1] not in (0, 1):
                return None
            cursor = _Cursor(buffer, 4, order="<" if buffer[1] == 1 else ">", align=True)
            seq = 0
            stamp = Stamp(cursor.int32(), cursor.uint32())
        else:
            cursor = _Cursor(buffer, 0, order="<", align=False)
            seq = cursor.uint32()
            stamp = Stamp(cursor.uint32(), cursor.uint32())
        frame_id = cursor.string(nul=ros2)
        height, width = cursor.uint32(), cursor.uint32()
        fields = []
        for _ in range(cursor.uint32()):
            name = cursor.string(nul=ros2)
            offset = cursor.uint32()
            datatype = cursor.uint8()
            fields.append(PointFieldSpec(name, offset, datatype, cursor.uint32()))
        is_bigendian = bool(cursor.uint8())
        point_step, row_step = cursor.uint32(), cursor.uint32()
        data = cursor.raw(cursor.uint32())
        is_dense = bool(cursor.uint8())
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        return None
    if len(buffer) - cursor.offset > 3:  # only CDR end padding may follow
        return None
    header = CloudHeader(stamp, frame_id, seq)
    return WireCloud(header, height, width, fields, is_bigendian, point_step, row_step, data, is_dense)


def same_cloud(wire: WireCloud, message: object) -> bool:
    """Whether a wire-parsed cloud agrees with the generic deserializer's message."""
    other = message.__dict__ if hasattr(message, "__dict__") else {}
    header = getattr(message, "header", None)
    if header is None:
        return False
    fields = [
        PointFieldSpec(item.name, int(item.offset), int(item.datatype), int(item.count))
        for item in getattr(message, "fields", [])
    ]
    data = getattr(message, "data", b"")
    return (
        wire.header.stamp == Stamp(int(header.stamp.sec), int(header.stamp.nanosec))
        and wire.header.frame_id == header.frame_id
        and wire.header.seq == int(getattr(header, "seq", 0))
        and (wire.height, wire.width, wire.point_step, wire.row_step)
        == (other.get("height"), other.get("width"), other.get("point_step"), other.get("row_step"))
        and wire.fields == fields
        and wire.is_bigendian == bool(getattr(message, "is_bigendian", False))
        and bytes(wire.data) == bytes(memoryview(data).cast("B"))
    )
