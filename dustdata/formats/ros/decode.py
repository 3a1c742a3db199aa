"""Messages from their bytes: the wire parsers where they are known to agree, rosbags' deserializer otherwise.

A type whose definitions in the bag are the standard ones is read by its wire parser
(:data:`dustdata.formats.ros.wire.WIRE_PARSERS`); otherwise its first message is also
deserialized generically, and if the two disagree (an unusual definition) every message
of the type goes through the generic deserializer.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any

from dustdata.formats.ros.messages import typestore_for
from dustdata.formats.ros.wire import WIRE_PARSERS, same_message

if TYPE_CHECKING:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys.store import Typestore


@cache
def _reference_store(*, ros2: bool) -> Typestore:
    """The standard message definitions the wire parsers implement (read only)."""
    return typestore_for(ros2=ros2)


def _definitions(store: Typestore, msgtype: str) -> dict[str, Any]:
    """``msgtype``'s field definitions and those of every type it nests."""
    found: dict[str, Any] = {}
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in found or name not in store.fielddefs:
            continue
        found[name] = store.fielddefs[name]
        stack: list[Any] = [found[name]]
        while stack:
            item = stack.pop()
            if isinstance(item, str):
                todo.append(item)
            elif isinstance(item, tuple | list):
                stack.extend(item)
    return found


class MessageDecoder:
    """Deserializes the messages of one bag, reading clouds (points not copied), odometry and tf from their bytes.

    The verdict on each type (wire parser trusted or not) is kept for later passes over the bag.
    """

    def __init__(self, *, ros2: bool) -> None:
        """A decoder for a ROS 2 (CDR) or ROS 1 bag, with no verdicts yet."""
        self.ros2 = ros2
        self.trusted: dict[str, bool] = {}

    def read(self, reader: AnyReader, raw: bytes | memoryview, msgtype: str) -> Any:
        """The message of type ``msgtype`` in ``raw``, as read from ``reader``'s bag."""
        parse = WIRE_PARSERS.get(msgtype)
        trusted = self.trusted.get(msgtype)
        if parse is None or trusted is False:
            return reader.deserialize(bytes(raw) if isinstance(raw, memoryview) else raw, msgtype)
        wire = parse(raw, ros2=self.ros2)
        if trusted is None:
            standard = _definitions(reader.typestore, msgtype) == _definitions(
                _reference_store(ros2=self.ros2), msgtype
            )
            if standard and wire is not None:
                self.trusted[msgtype] = True
                return wire
            message = reader.deserialize(bytes(raw), msgtype)
            self.trusted[msgtype] = wire is not None and same_message(wire, message)
            return message
        return wire if wire is not None else reader.deserialize(bytes(raw), msgtype)
