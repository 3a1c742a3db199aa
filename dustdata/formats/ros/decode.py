"""Messages from their bytes: the wire parsers where they are known to agree, rosbags' deserializer otherwise.

A type whose definition in the bag is the standard one (its hash, RIHS01 for ROS 2 and
MD5 for ROS 1, is the one in :data:`STANDARD_HASHES`) is read by its wire parser
(:data:`dustdata.formats.ros.wire.WIRE_PARSERS`); otherwise its first message is also
deserialized generically, and if the two disagree (an unusual definition) every message
of the type goes through the generic deserializer. Hashes, not rosbags' typestores of
the standard types: loading those costs a tenth of a second in every process.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dustdata.formats.ros.messages import CLOUD_TYPE, ODOMETRY_TYPE, TF_TYPE
from dustdata.formats.ros.wire import WIRE_PARSERS, OdometryBatch, parse_odometry_batch, same_message

if TYPE_CHECKING:
    from collections.abc import Sequence

    from rosbags.highlevel import AnyReader
    from rosbags.typesys.store import Typestore

#: (ROS 2, message type) -> hash of the definition the wire parser reads: rosbags' Noetic (MD5) and Humble
#: (RIHS01) definitions, with the shipped ``tf2_msgs/msg/TFMessage`` for ROS 1 (tests check them against those).
STANDARD_HASHES: dict[tuple[bool, str], str] = {
    (False, CLOUD_TYPE): "1158d486dd51d683ce2f1be655c3c181",
    (False, ODOMETRY_TYPE): "cd5e73d190d741a2f92e81eda573aca7",
    (False, TF_TYPE): "94810edda583a504dfda3829e70d7eec",
    (True, CLOUD_TYPE): "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
    (True, ODOMETRY_TYPE): "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    (True, TF_TYPE): "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
}


def definition_hash(store: Typestore, msgtype: str, *, ros2: bool) -> str | None:
    """The hash of ``msgtype``'s definition in ``store`` (RIHS01 or ROS 1 MD5); None when it cannot be made."""
    try:
        return str(store.hash_rihs01(msgtype)) if ros2 else str(store.generate_msgdef(msgtype)[1])
    except Exception:  # noqa: BLE001 - rosbags raises several types for incomplete definitions
        return None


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
            expected = STANDARD_HASHES.get((self.ros2, msgtype))
            standard = expected is not None and definition_hash(reader.typestore, msgtype, ros2=self.ros2) == expected
            if standard and wire is not None:
                self.trusted[msgtype] = True
                return wire
            message = reader.deserialize(bytes(raw), msgtype)
            self.trusted[msgtype] = wire is not None and same_message(wire, message)
            return message
        return wire if wire is not None else reader.deserialize(bytes(raw), msgtype)

    def odometry_batch(self, reader: AnyReader, raws: Sequence[bytes | memoryview]) -> OdometryBatch | None:
        """``nav_msgs/Odometry`` messages ``raws`` read at once, when the wire parser is trusted; else None."""
        if not raws:
            return None
        self.read(reader, raws[0], ODOMETRY_TYPE)  # the verdict on the type, from the first message
        return parse_odometry_batch(raws, ros2=self.ros2) if self.trusted.get(ODOMETRY_TYPE) else None
