"""Reading ROS bags: opening them with rosbags' ``AnyReader``, and their messages, fast where that is safe.

Message bytes come through :mod:`dustdata.formats.ros.bag_storages` (no per-message
copies, sparse topics through the index, sqlite3 memory-mapped) when it can read the
bag. That module reads rosbags' internals, so it is used only with the rosbags releases
it was tested against (:data:`TESTED_ROSBAGS`); with any other release every message
comes through ``AnyReader.messages``, the same messages in the same order, only slower.
Likewise a bag is opened by :class:`~dustdata.formats.ros.bag_types.DefinitionsReader`
(the typestore of an earlier bag with the same definitions reused, :data:`TYPESTORES`)
only within that range, else by a plain ``AnyReader``.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache
from importlib import metadata
from typing import TYPE_CHECKING, Any

from rosbags.highlevel import AnyReader

from dustdata.errors import BagError, DustdataError
from dustdata.formats.ros.bag_types import DefinitionsReader, TypestoreCache
from dustdata.formats.ros.messages import register_missing, typestore_for
from dustdata.formats.ros.pointcloud2 import select_points

if TYPE_CHECKING:
    from collections.abc import Generator, Iterable, Iterator, Sequence
    from pathlib import Path

    from rosbags.interfaces import Connection

    from dustdata.formats.ros.decode import MessageDecoder

#: rosbags releases whose internals :mod:`dustdata.formats.ros.bag_storages` reads: from the first
#: (major, minor) up to, not including, the second. Keep in step with the pin in pyproject.toml.
TESTED_ROSBAGS = ((0, 11), (0, 12))

RawMessage = tuple["Connection", int, "bytes | memoryview"]

#: The typestores of the bags this process opened, reused for bags with the same definitions (a memo: a
#: typestore depends only on the definitions it is keyed by).
TYPESTORES = TypestoreCache()


@cache
def rosbags_version() -> str | None:
    """The installed rosbags release, or None when its metadata cannot be found."""
    try:
        return metadata.version("rosbags")
    except metadata.PackageNotFoundError:
        return None


def reads_internals(version: str | None) -> bool:
    """Whether rosbags ``version`` lies in :data:`TESTED_ROSBAGS`: only then are its readers' internals read."""
    found = re.match(r"(\d+)\.(\d+)", version or "")
    if found is None:
        return False
    low, high = TESTED_ROSBAGS
    return low <= (int(found[1]), int(found[2])) < high


def map_sqlite(reader: AnyReader) -> None:
    """Let the open sqlite3 storages of ``reader`` read through a memory map (nothing for other storages)."""
    if reads_internals(rosbags_version()):
        from dustdata.formats.ros import bag_storages  # noqa: PLC0415 - rosbags' internals, tested releases only

        bag_storages.map_sqlite(reader)


def fast_messages(
    reader: AnyReader, connections: Sequence[Connection], *, indexed: bool = False
) -> Iterator[RawMessage] | None:
    """The messages of ``connections`` as AnyReader yields them, read without its copies; None if not possible.

    ``indexed`` topics (a small part of the bag's bytes) are read through the bag's message index.
    """
    if not reads_internals(rosbags_version()):
        return None
    from dustdata.formats.ros import bag_storages  # noqa: PLC0415 - rosbags' internals, tested releases only

    return bag_storages.storage_messages(reader, connections, indexed=indexed)


def raw_messages(
    reader: AnyReader, connections: Sequence[Connection], *, indexed: bool = False
) -> Iterator[RawMessage]:
    """The messages of ``connections`` in receive-time order: :func:`fast_messages`, else ``AnyReader.messages``."""
    fast = fast_messages(reader, connections, indexed=indexed)
    return reader.messages(connections=connections) if fast is None else fast


def bag_paths(path: Path) -> list[Path]:
    """The files or directory AnyReader opens for ``path``."""
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if not path.is_dir() or (path / "metadata.yaml").is_file():
        return [path]
    bags = sorted(path.glob("*.bag"))
    if bags:
        return bags
    singles = sorted([*path.glob("*.mcap"), *path.glob("*.db3")])
    if len(singles) == 1:
        return singles
    raise BagError(f"{path}: not a ROS bag directory (no metadata.yaml, .bag files or single .mcap/.db3)")


@contextmanager
def open_reader(paths: Sequence[Path], origin: str) -> Iterator[AnyReader]:
    """An open AnyReader; rosbags' errors become one-line :class:`BagError`."""
    try:
        if reads_internals(rosbags_version()):
            reader: AnyReader = DefinitionsReader(
                paths, cache=TYPESTORES, default_typestore=lambda: typestore_for(ros2=True)
            )
        else:
            reader = AnyReader(list(paths), default_typestore=typestore_for(ros2=True))
        reader.open()
    except Exception as error:  # noqa: BLE001 - rosbags raises many types on bad files
        raise BagError(f"{origin}: cannot read bag: {one_line(error)}") from None
    try:
        yield reader
    finally:
        reader.close()


@dataclass(frozen=True)
class BagTopics:
    """What an open bag holds: each topic's message type and count, the time span, ROS 1 or 2."""

    types: dict[str, str]
    counts: dict[str, int]
    start_ns: int
    end_ns: int
    ros2: bool

    @classmethod
    def of(cls, reader: AnyReader) -> BagTopics:
        """The topics of an open reader."""
        return cls(
            types={topic: info.msgtype or "" for topic, info in reader.topics.items()},
            counts={topic: info.msgcount for topic, info in reader.topics.items()},
            start_ns=int(reader.start_time),
            end_ns=int(reader.end_time),
            ros2=reader.is2,
        )


def one_line(error: BaseException) -> str:
    """An exception's message on one line of at most 300 characters (rosbags' can span many)."""
    text = " ".join(str(error).split()) or type(error).__name__
    return text[:300]


def topic_connections(reader: AnyReader, topics: Iterable[str | None]) -> list[Connection]:
    """The reader's connections of ``topics`` (None entries are skipped)."""
    wanted = {topic for topic in topics if topic is not None}
    return [connection for connection in reader.connections if connection.topic in wanted]


def require_definitions(reader: AnyReader, connections: Iterable[Connection], *, origin: str) -> None:
    """Register shipped definitions the bag lacks for ``connections``' types; error when there is none."""
    for connection in connections:
        if connection.msgtype not in reader.typestore.fielddefs:
            register_missing(reader.typestore, {connection.msgtype})
        if connection.msgtype not in reader.typestore.fielddefs:
            raise BagError(
                f"{origin}: topic {connection.topic} has message type {connection.msgtype} "
                "with no definition in the bag and none shipped with dustdata"
            )


def read_messages(
    reader: AnyReader,
    connections: list[Connection],
    decoder: MessageDecoder,
    *,
    origin: str,
    sparse: bool = False,
    select: bool = False,
    undecoded: str | None = None,
) -> Generator[tuple[Connection, int, Any], None, None]:
    """Deserialized messages in receive-time order; read errors name the bag (``origin``).

    Close this generator before closing ``reader``. ``sparse`` topics (a small part
    of the bag's bytes) are read through the bag's message index. With ``select``
    each message is a PointCloud2 and comes as ``(message, its valid points)``:
    finding them touches every byte of the cloud, which is cheapest right where the
    bytes were just read. (A background reading thread was measured slower here.)
    The messages of topic ``undecoded`` come as their bytes (a view that may be reused
    once the next message is read).
    """
    raw_items = raw_messages(reader, connections, indexed=sparse)
    with read_errors(origin):  # one for the whole pass: entering one per message costs more than an odometry read
        for connection, receive_ns, raw in raw_items:
            if connection.topic == undecoded:
                yield connection, int(receive_ns), raw
                continue
            message = decoder.read(reader, raw, connection.msgtype)
            if select:
                message = (message, select_points(message, origin=f"{origin}:{connection.topic}"))
            yield connection, int(receive_ns), message


@contextmanager
def read_errors(origin: str) -> Iterator[None]:
    """Errors reading or decoding a bag's messages as one-line :class:`BagError` naming the bag (``origin``)."""
    try:
        yield
    except DustdataError:
        raise
    except Exception as error:  # noqa: BLE001 - corrupt chunks fail in struct, zlib, lz4, ...
        raise BagError(f"{origin}: corrupt or unreadable bag: {one_line(error)}") from None
