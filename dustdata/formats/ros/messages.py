"""ROS message types dustdata ships as ``.msg`` text (``dustdata/formats/ros/msg/<pkg>/msg/<Type>.msg``).

Bags usually embed their message definitions; these fill the gaps: old ROS 2 sqlite3
bags carry none, and the ROS 1 Noetic typestore lacks ``tf2_msgs/msg/TFMessage``.
"""

from __future__ import annotations

from importlib import resources
from typing import TYPE_CHECKING

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore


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
