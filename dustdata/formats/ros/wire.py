"""``sensor_msgs/PointCloud2`` and ``nav_msgs/Odometry`` read straight from their serialized bytes (ROS 1 or CDR).

The generic deserializer copies the point bytes into a new array; clouds are most of a
lidar bag's bytes, so the source reads the fixed PointCloud2 layout itself and keeps
``data`` as a view of the message buffer. Odometry is read the same way for speed (a
bag holds tens of thousands of poses; only the header and the pose are kept). Anything
that does not parse exactly gives None and the caller falls back to the generic
deserializer.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from dustdata.formats.ros.pointcloud2 import PointFieldSpec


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
    """The PointCloud2 fields :func:`dustdata.formats.ros.pointcloud2.cloud_points` reads."""

    header: CloudHeader
    height: int
    width: int
    fields: list[PointFieldSpec]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: memoryview
    is_dense: bool


_STRUCTS = {
    order: (
        struct.Struct(order + "I"),
        struct.Struct(order + "i"),
        {3: struct.Struct(order + "3d"), 4: struct.Struct(order + "4d")},
    )
    for order in "<>"
}


class _Cursor:
    """Reads little/big-endian scalars with CDR alignment (relative to ``base``) or none (ROS 1)."""

    def __init__(self, buffer: memoryview, start: int, *, order: str, align: bool) -> None:
        self.buffer, self.offset, self.base = buffer, start, start
        self.u32, self.i32, self.f64s = _STRUCTS[order]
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

    def float64s(self, count: int) -> tuple[float, ...]:
        self._aligned(8)
        values = self.f64s[count].unpack_from(self.buffer, self.offset)
        self.offset += 8 * count
        return tuple(float(value) for value in values)

    def skip_float64s(self, count: int) -> None:
        self._aligned(8)
        if self.offset + 8 * count > len(self.buffer):
            raise ValueError("truncated")
        self.offset += 8 * count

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


#: The last field list parsed, by serialization, byte order and alignment: (its bytes, the fields).
_LAST_FIELDS: dict[tuple[bool, str, int], tuple[bytes, list[PointFieldSpec]]] = {}


def _fields(cursor: _Cursor, *, ros2: bool) -> list[PointFieldSpec]:
    """The PointField list at the cursor; every cloud of a topic repeats the same bytes, parsed once."""
    start = cursor.offset
    key = (ros2, cursor.u32.format[0], (start - cursor.base) % 8 if cursor.align else 0)
    last = _LAST_FIELDS.get(key)
    if last is not None and cursor.buffer[start : start + len(last[0])] == last[0]:
        cursor.offset = start + len(last[0])
        return last[1]
    fields = []
    for _ in range(cursor.uint32()):
        name = cursor.string(nul=ros2)
        offset = cursor.uint32()
        datatype = cursor.uint8()
        fields.append(PointFieldSpec(name, offset, datatype, cursor.uint32()))
    _LAST_FIELDS[key] = (bytes(cursor.buffer[start : cursor.offset]), fields)
    return fields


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
        fields = _fields(cursor, ros2=ros2)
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


@dataclass(frozen=True)
class Vector:
    """``geometry_msgs/Point`` or ``Quaternion`` (``w`` unused for points)."""

    x: float
    y: float
    z: float
    w: float = 1.0


@dataclass(frozen=True)
class WirePose:
    """``geometry_msgs/Pose``."""

    position: Vector
    orientation: Vector


@dataclass(frozen=True)
class WirePoseWithCovariance:
    """``geometry_msgs/PoseWithCovariance`` without the covariance."""

    pose: WirePose


@dataclass(frozen=True)
class WireOdometry:
    """The ``nav_msgs/Odometry`` fields the trajectory reads (no covariance, no twist)."""

    header: CloudHeader
    child_frame_id: str
    pose: WirePoseWithCovariance


def parse_odometry(raw: bytes | memoryview, *, ros2: bool) -> WireOdometry | None:
    """The Odometry in ``raw`` (ROS 1 serialization, or CDR with ``ros2``), or None if it does not parse."""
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
        child_frame_id = cursor.string(nul=ros2)
        position = Vector(*cursor.float64s(3))
        orientation = Vector(*cursor.float64s(4))
        cursor.skip_float64s(36)  # pose covariance
        cursor.skip_float64s(6 + 36)  # twist and its covariance
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        return None
    if len(buffer) - cursor.offset > 3:  # only CDR end padding may follow
        return None
    pose = WirePoseWithCovariance(WirePose(position, orientation))
    return WireOdometry(CloudHeader(stamp, frame_id, seq), child_frame_id, pose)


def same_odometry(wire: WireOdometry, message: object) -> bool:
    """Whether a wire-parsed odometry message agrees with the generic deserializer's message."""
    try:
        header, pose = message.header, message.pose.pose  # type: ignore[attr-defined]
        position, orientation = pose.position, pose.orientation
        return bool(
            wire.header.stamp == Stamp(int(header.stamp.sec), int(header.stamp.nanosec))
            and wire.header.frame_id == header.frame_id
            and wire.header.seq == int(getattr(header, "seq", 0))
            and wire.child_frame_id == message.child_frame_id  # type: ignore[attr-defined]
            and wire.pose.pose.position == Vector(float(position.x), float(position.y), float(position.z))
            and wire.pose.pose.orientation
            == Vector(float(orientation.x), float(orientation.y), float(orientation.z), float(orientation.w))
        )
    except AttributeError:
        return False


@dataclass(frozen=True)
class WireTransform:
    """``geometry_msgs/Transform``."""

    translation: Vector
    rotation: Vector


@dataclass(frozen=True)
class WireTransformStamped:
    """``geometry_msgs/TransformStamped``."""

    header: CloudHeader
    child_frame_id: str
    transform: WireTransform


@dataclass(frozen=True)
class WireTF:
    """``tf2_msgs/TFMessage``."""

    transforms: list[WireTransformStamped]


def parse_tf(raw: bytes | memoryview, *, ros2: bool) -> WireTF | None:
    """The TFMessage in ``raw`` (ROS 1 serialization, or CDR with ``ros2``), or None if it does not parse."""
    buffer = memoryview(raw).cast("B")
    transforms: list[WireTransformStamped] = []
    try:
        if ros2:
            if len(buffer) < 4 or buffer[1] not in (0, 1):
                return None
            cursor = _Cursor(buffer, 4, order="<" if buffer[1] == 1 else ">", align=True)
        else:
            cursor = _Cursor(buffer, 0, order="<", align=False)
        for _ in range(cursor.uint32()):
            seq = 0 if ros2 else cursor.uint32()
            stamp = Stamp(cursor.int32(), cursor.uint32()) if ros2 else Stamp(cursor.uint32(), cursor.uint32())
            frame_id = cursor.string(nul=ros2)
            child_frame_id = cursor.string(nul=ros2)
            translation = Vector(*cursor.float64s(3))
            rotation = Vector(*cursor.float64s(4))
            header = CloudHeader(stamp, frame_id, seq)
            transforms.append(WireTransformStamped(header, child_frame_id, WireTransform(translation, rotation)))
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        return None
    if len(buffer) - cursor.offset > 3:  # only CDR end padding may follow
        return None
    return WireTF(transforms)


def same_tf(wire: WireTF, message: object) -> bool:
    """Whether a wire-parsed TFMessage agrees with the generic deserializer's message."""
    try:
        items = list(message.transforms)  # type: ignore[attr-defined]
        if len(items) != len(wire.transforms):
            return False
        for mine, item in zip(wire.transforms, items, strict=True):
            header, t, q = item.header, item.transform.translation, item.transform.rotation
            if not (
                mine.header.stamp == Stamp(int(header.stamp.sec), int(header.stamp.nanosec))
                and mine.header.frame_id == header.frame_id
                and mine.header.seq == int(getattr(header, "seq", 0))
                and mine.child_frame_id == item.child_frame_id
                and mine.transform.translation == Vector(float(t.x), float(t.y), float(t.z))
                and mine.transform.rotation == Vector(float(q.x), float(q.y), float(q.z), float(q.w))
            ):
                return False
    except AttributeError:
        return False
    return True
