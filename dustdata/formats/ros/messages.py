"""ROS message basics: the types dustdata ships, PointField datatype codes, times.

Shipped types are ``.msg`` text (``dustdata/formats/ros/msg/<pkg>/msg/<Type>.msg``).
Bags usually embed their message definitions; these fill the gaps: old ROS 2 sqlite3
bags carry none, and the ROS 1 Noetic typestore lacks ``tf2_msgs/msg/TFMessage``.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from typing import TYPE_CHECKING, Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
STRING_TYPE = "std_msgs/msg/String"

NS_PER_S = 1_000_000_000

#: ``sensor_msgs/PointField`` datatype codes (INT8 = 1 .. FLOAT64 = 8) and their numpy kinds.
POINTFIELD_KINDS: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

#: numpy kind (``f4``) -> PointField datatype code: the inverse of :data:`POINTFIELD_KINDS`.
POINTFIELD_CODES: dict[str, int] = {kind: code for code, kind in POINTFIELD_KINDS.items()}


@dataclass(frozen=True)
class PointFieldSpec:
    """One entry of a cloud's field list (what ``sensor_msgs/PointField`` holds)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (ROS 1 ``time``: the same ``sec`` and ``nanosec``)."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def split_ns(time_ns: int) -> tuple[int, int]:
    """``(sec, nanosec)`` of a time in nanoseconds: the inverse of :func:`stamp_ns`."""
    return time_ns // NS_PER_S, time_ns % NS_PER_S


def shipped_definitions() -> dict[str, str]:
    """Message type name (``pkg/msg/Type``) -> ``.msg`` text, for every shipped definition."""
    root = resources.files("dustdata.formats.ros") / "msg"
    definitions: dict[str, str] = {}
    for package in sorted(root.iterdir(), key=lambda item: item.name):
        folder = package / "msg"
        if not package.is_dir() or not folder.is_dir():
            continue
        for entry in sorted(folder.iterdir(), key=lambda item: item.name):
            if entry.name.endswith(".msg"):
                definitions[f"{package.name}/msg/{entry.name[:-4]}"] = entry.read_text(encoding="utf-8")
    return definitions


def register_missing(typestore: Typestore, names: set[str] | None = None) -> set[str]:
    """Register shipped types the typestore lacks (all, or only ``names``); return those added."""
    added: set[str] = set()
    for name, text in shipped_definitions().items():
        if name in typestore.fielddefs or (names is not None and name not in names):
            continue
        typestore.register(get_types_from_msg(text, name))
        added.add(name)
    return added


def typestore_for(*, ros2: bool) -> Typestore:
    """ROS 2 Humble or ROS 1 Noetic types plus the shipped ones."""
    typestore = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    register_missing(typestore)
    return typestore
