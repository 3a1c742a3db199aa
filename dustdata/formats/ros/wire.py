"""``sensor_msgs/PointCloud2``, ``nav_msgs/Odometry`` and ``tf2_msgs/TFMessage`` read from their bytes (ROS 1 or CDR).

The generic deserializer copies the point bytes into a new array; clouds are most of a
lidar bag's bytes, so the source reads the fixed PointCloud2 layout itself and keeps
``data`` as a view of the message buffer. Odometry and transforms are read the same way
for speed (a bag holds tens of thousands of poses; only the header and the pose are
kept). Anything that does not parse exactly gives None and the caller falls back to the
generic deserializer.

Every parser reads the encapsulation and the ``std_msgs/Header`` the same way
(:class:`_Cursor`, :meth:`_Cursor.header`), and :func:`same_message` checks any of them
against the generic deserializer's message by reading that message into the same form.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from dustdata.formats.ros.messages import CLOUD_TYPE, NS_PER_S, ODOMETRY_TYPE, TF_TYPE, PointFieldSpec

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    import numpy.typing as npt

_Parsed = TypeVar("_Parsed")


@dataclass(frozen=True)
class Stamp:
    """``builtin_interfaces/Time``."""

    sec: int
    nanosec: int


@dataclass(frozen=True)
class WireHeader:
    """``std_msgs/Header`` (``seq`` is 0 for ROS 2, which has none)."""

    stamp: Stamp
    frame_id: str
    seq: int


@dataclass(frozen=True)
class WireCloud:
    """The PointCloud2 fields :func:`dustdata.formats.ros.pointcloud2.select_points` reads."""

    header: WireHeader
    height: int
    width: int
    fields: list[PointFieldSpec]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: memoryview
    is_dense: bool


@dataclass(frozen=True)
class Vector:
    """``geometry_msgs/Point``, ``Vector3`` or ``Quaternion`` (``w`` unused but for quaternions)."""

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

    header: WireHeader
    child_frame_id: str
    pose: WirePoseWithCovariance


@dataclass(frozen=True)
class WireTransform:
    """``geometry_msgs/Transform``."""

    translation: Vector
    rotation: Vector


@dataclass(frozen=True)
class WireTransformStamped:
    """``geometry_msgs/TransformStamped``."""

    header: WireHeader
    child_frame_id: str
    transform: WireTransform


@dataclass(frozen=True)
class WireTF:
    """``tf2_msgs/TFMessage``."""

    transforms: list[WireTransformStamped]


WireMessage = WireCloud | WireOdometry | WireTF

_STRUCTS = {
    order: (
        struct.Struct(order + "I"),
        struct.Struct(order + "i"),
        {3: struct.Struct(order + "3d"), 4: struct.Struct(order + "4d")},
    )
    for order in "<>"
}


class _Cursor:
    """Reads a message's scalars: CDR (alignment relative to the body, either byte order) or ROS 1 (packed)."""

    def __init__(self, buffer: memoryview, *, ros2: bool) -> None:
        if ros2 and (len(buffer) < 4 or buffer[1] not in (0, 1)):
            raise ValueError("not a CDR encapsulation")
        self.buffer, self.ros2 = buffer, ros2
        self.offset = self.base = 4 if ros2 else 0
        self.u32, self.i32, self.f64s = _STRUCTS["<" if not ros2 or buffer[1] == 1 else ">"]

    def align(self, size: int) -> None:
        """Move to the next multiple of ``size`` (CDR only)."""
        if self.ros2:
            self.offset += -(self.offset - self.base) % size

    def uint32(self) -> int:
        self.align(4)
        (value,) = self.u32.unpack_from(self.buffer, self.offset)
        self.offset += 4
        return int(value)

    def int32(self) -> int:
        self.align(4)
        (value,) = self.i32.unpack_from(self.buffer, self.offset)
        self.offset += 4
        return int(value)

    def float64s(self, count: int) -> tuple[float, ...]:
        self.align(8)
        values = self.f64s[count].unpack_from(self.buffer, self.offset)
        self.offset += 8 * count
        return tuple(float(value) for value in values)

    def skip_float64s(self, count: int) -> None:
        self.align(8)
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

    def string(self) -> str:
        size = self.uint32()
        text = bytes(self.raw(size))
        return (text[:-1] if self.ros2 and text.endswith(b"\0") else text).decode("utf-8")

    def header(self) -> WireHeader:
        """``std_msgs/Header``: ROS 1 leads with ``seq`` and has an unsigned ``sec``; ROS 2 has no ``seq``."""
        seq = 0 if self.ros2 else self.uint32()
        stamp = Stamp(self.int32() if self.ros2 else self.uint32(), self.uint32())
        return WireHeader(stamp, self.string(), seq)

    def stamped_pose(self) -> tuple[WireHeader, str, Vector, Vector]:
        """Header, child frame, translation and rotation: how Odometry and TransformStamped begin."""
        header, child_frame_id = self.header(), self.string()
        return header, child_frame_id, Vector(*self.float64s(3)), Vector(*self.float64s(4))


def _parse(raw: bytes | memoryview, body: Callable[[_Cursor], _Parsed], *, ros2: bool) -> _Parsed | None:
    """``body`` read from ``raw``, or None when it does not parse or bytes other than CDR end padding remain."""
    buffer = memoryview(raw).cast("B")
    try:
        cursor = _Cursor(buffer, ros2=ros2)
        parsed = body(cursor)
    except (struct.error, ValueError, IndexError, UnicodeDecodeError):
        return None
    return parsed if len(buffer) - cursor.offset <= 3 else None


#: The last field list parsed, by serialization, byte order and alignment: (its bytes, the fields).
_LAST_FIELDS: dict[tuple[bool, str, int], tuple[bytes, list[PointFieldSpec]]] = {}


def _fields(cursor: _Cursor) -> list[PointFieldSpec]:
    """The PointField list at the cursor; every cloud of a topic repeats the same bytes, parsed once."""
    start = cursor.offset
    key = (cursor.ros2, cursor.u32.format[0], (start - cursor.base) % 8 if cursor.ros2 else 0)
    last = _LAST_FIELDS.get(key)
    if last is not None and cursor.buffer[start : start + len(last[0])] == last[0]:
        cursor.offset = start + len(last[0])
        return last[1]
    fields = []
    for _ in range(cursor.uint32()):
        name = cursor.string()
        offset = cursor.uint32()
        datatype = cursor.uint8()
        fields.append(PointFieldSpec(name, offset, datatype, cursor.uint32()))
    _LAST_FIELDS[key] = (bytes(cursor.buffer[start : cursor.offset]), fields)
    return fields


def _cloud(cursor: _Cursor) -> WireCloud:
    header = cursor.header()
    height, width = cursor.uint32(), cursor.uint32()
    fields = _fields(cursor)
    is_bigendian = bool(cursor.uint8())
    point_step, row_step = cursor.uint32(), cursor.uint32()
    data = cursor.raw(cursor.uint32())
    return WireCloud(header, height, width, fields, is_bigendian, point_step, row_step, data, bool(cursor.uint8()))


def _odometry(cursor: _Cursor) -> WireOdometry:
    header, child_frame_id, position, orientation = cursor.stamped_pose()
    cursor.skip_float64s(36)  # pose covariance
    cursor.skip_float64s(6 + 36)  # twist and its covariance
    return WireOdometry(header, child_frame_id, WirePoseWithCovariance(WirePose(position, orientation)))


def _tf(cursor: _Cursor) -> WireTF:
    transforms = []
    for _ in range(cursor.uint32()):
        header, child_frame_id, translation, rotation = cursor.stamped_pose()
        transforms.append(WireTransformStamped(header, child_frame_id, WireTransform(translation, rotation)))
    return WireTF(transforms)


def parse_pointcloud2(raw: bytes | memoryview, *, ros2: bool) -> WireCloud | None:
    """The PointCloud2 in ``raw`` (ROS 1 serialization, or CDR with ``ros2``), or None if it does not parse."""
    return _parse(raw, _cloud, ros2=ros2)


def parse_odometry(raw: bytes | memoryview, *, ros2: bool) -> WireOdometry | None:
    """The Odometry in ``raw`` (ROS 1 serialization, or CDR with ``ros2``), or None if it does not parse."""
    return _parse(raw, _odometry, ros2=ros2)


def parse_tf(raw: bytes | memoryview, *, ros2: bool) -> WireTF | None:
    """The TFMessage in ``raw`` (ROS 1 serialization, or CDR with ``ros2``), or None if it does not parse."""
    return _parse(raw, _tf, ros2=ros2)


@dataclass(frozen=True)
class OdometryBatch:
    """Many ``nav_msgs/Odometry`` of one layout read at once: stamps, positions, orientations (x, y, z, w)."""

    stamps_ns: npt.NDArray[np.int64]
    positions: npt.NDArray[np.float64]
    orientations: npt.NDArray[np.float64]
    frame_id: str
    child_frame_id: str


#: Where a header's stamp lies in both serializations (after ROS 1's ``seq`` or the CDR encapsulation).
_STAMP_AT, _STAMP_END = 4, 12


def parse_odometry_batch(raws: Sequence[bytes | memoryview], *, ros2: bool) -> OdometryBatch | None:
    """The Odometry messages ``raws`` read as arrays when all share the first one's layout; else None.

    One layout: the same length and the same bytes outside the stamp, the pose and what
    follows it (encapsulation, frame ids, padding), so every stamp and pose sits at the
    first message's offsets, and the first message parses in full.
    """
    if not raws or parse_odometry(raws[0], ros2=ros2) is None:
        return None
    first = memoryview(raws[0]).cast("B")
    cursor = _Cursor(first, ros2=ros2)
    header, child_frame_id = cursor.header(), cursor.string()
    cursor.align(8)  # the position starts here, as float64s reads it
    pose_at, size = cursor.offset, len(first)
    if any(len(raw) != size for raw in raws):
        return None
    table = np.frombuffer(b"".join(raws), dtype=np.uint8).reshape(len(raws), size)
    same = table[:, _STAMP_END:pose_at] == table[0, _STAMP_END:pose_at]
    if not same.all() or (ros2 and not (table[:, :_STAMP_AT] == table[0, :_STAMP_AT]).all()):
        return None
    order = cursor.u32.format[0]
    layout = np.dtype(
        {
            "names": ["sec", "nanosec", "pose"],
            "formats": [order + ("i4" if ros2 else "u4"), order + "u4", (np.dtype(order + "f8"), (7,))],
            "offsets": [_STAMP_AT, _STAMP_AT + 4, pose_at],
            "itemsize": size,
        }
    )
    records = table.reshape(-1).view(layout)
    stamps = records["sec"].astype(np.int64) * NS_PER_S + records["nanosec"].astype(np.int64)
    pose = records["pose"].astype(np.float64)
    return OdometryBatch(stamps, pose[:, :3], pose[:, 3:], header.frame_id, child_frame_id)


#: Message type -> the parser of its standard definition.
WIRE_PARSERS: dict[str, Callable[..., WireMessage | None]] = {
    CLOUD_TYPE: parse_pointcloud2,
    ODOMETRY_TYPE: parse_odometry,
    TF_TYPE: parse_tf,
}

# ---------------------------------------------------------------- the generic deserializer's messages in wire form


def _header_of(header: Any) -> WireHeader:
    return WireHeader(
        Stamp(int(header.stamp.sec), int(header.stamp.nanosec)), header.frame_id, int(getattr(header, "seq", 0))
    )


def _vector_of(value: Any, *, rotation: bool = False) -> Vector:
    return Vector(float(value.x), float(value.y), float(value.z), float(value.w) if rotation else 1.0)


def _cloud_of(message: Any) -> WireCloud:
    fields = [
        PointFieldSpec(item.name, int(item.offset), int(item.datatype), int(item.count)) for item in message.fields
    ]
    return WireCloud(
        _header_of(message.header),
        int(message.height),
        int(message.width),
        fields,
        bool(message.is_bigendian),
        int(message.point_step),
        int(message.row_step),
        memoryview(message.data).cast("B"),
        bool(message.is_dense),
    )


def _odometry_of(message: Any) -> WireOdometry:
    pose = message.pose.pose
    wire_pose = WirePose(_vector_of(pose.position), _vector_of(pose.orientation, rotation=True))
    return WireOdometry(_header_of(message.header), message.child_frame_id, WirePoseWithCovariance(wire_pose))


def _tf_of(message: Any) -> WireTF:
    return WireTF(
        [
            WireTransformStamped(
                _header_of(item.header),
                item.child_frame_id,
                WireTransform(
                    _vector_of(item.transform.translation), _vector_of(item.transform.rotation, rotation=True)
                ),
            )
            for item in message.transforms
        ]
    )


_WIRE_FORM: dict[type, Callable[[Any], WireMessage]] = {
    WireCloud: _cloud_of,
    WireOdometry: _odometry_of,
    WireTF: _tf_of,
}


def same_message(wire: WireMessage, message: object) -> bool:
    """Whether a wire-parsed message agrees with the generic deserializer's ``message`` of the same type."""
    try:
        return bool(wire == _WIRE_FORM[type(wire)](message))
    except (AttributeError, TypeError, ValueError):
        return False
