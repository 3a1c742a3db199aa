"""Bag storages read faster than rosbags does by default: without copies, through their indexes, or mapped.

This module reads rosbags' readers' internals (private attributes and helpers); it is
only imported by :mod:`dustdata.formats.ros.bag_read` when the installed rosbags is a
release it was tested against.

rosbags copies every message of a chunk twice on the way out (and reads every chunk of
a topic in full, however few of its messages are wanted). For a single-file MCAP
storage whose chunks follow each other in time, the same messages in the same order
come out of one read per chunk as ``memoryview`` slices of the chunk (no per-message
copy), and the messages of a sparse topic (odometry next to point clouds) come out of
the chunks' message indexes without reading the clouds at all. Anything else (split or
message-compressed bags, overlapping chunks, other storages) gives None and the
caller keeps rosbags' own reader.

A single ROS 1 bag is read the same way: one read per chunk with the messages as
views of it, and a sparse topic's messages read one by one through the bag's index
(uncompressed chunks), in rosbags' order.

sqlite3 storages are switched to memory-mapped reads (:func:`map_sqlite`) and their
blobs are read into reused buffers: they come straight from the page cache instead of
page by page through read calls and an extra copy (same rows, same order).
"""

from __future__ import annotations

import heapq
import os
import struct
from contextlib import suppress
from typing import TYPE_CHECKING, Any

from rosbags.rosbag1.reader import Reader as Reader1
from rosbags.rosbag1.reader import decompressors as ros1_decompressors
from rosbags.rosbag2.reader import DirectoryReader
from rosbags.rosbag2.storage_mcap import McapReader, decompress
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence
    from typing import BinaryIO

    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

_RECORD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_INDEX_ENTRY = struct.Struct("<QQ")  # log time, offset in the chunk's records
_MESSAGE_OP = 0x05
_MESSAGE_INDEX_OP = 0x07
_CHUNK_HEADER = 9 + 40  # opcode, length, 3 times/sizes, crc, compression length, records length

#: Bytes of an sqlite3 storage read through a memory map (sqlite caps it at its compile-time maximum).
SQLITE_MMAP_BYTES = 1 << 31

Message = tuple["Connection", int, memoryview]


def map_sqlite(reader: AnyReader) -> None:
    """Let the open sqlite3 storages of ``reader`` read through a memory map (nothing for other storages)."""
    for bag in getattr(reader, "readers", []):
        storage = getattr(bag, "storage", None)
        storages = storage.storages if isinstance(storage, DirectoryReader) else [storage]
        for inner in storages:
            connection = getattr(inner, "dbconn", None) if isinstance(inner, Sqlite3Reader) else None
            if connection is not None:
                with suppress(Exception):  # an optimisation only: a storage that refuses keeps plain reads
                    list(connection.execute(f"PRAGMA mmap_size={SQLITE_MMAP_BYTES}"))


def storage_messages(
    reader: AnyReader, connections: Sequence[Connection], *, indexed: bool = False
) -> Iterator[Message] | None:
    """The messages of ``connections`` as AnyReader yields them, read by this module; None if it cannot."""
    if not connections:  # AnyReader reads every topic then
        return None
    for read in (mcap_messages, ros1_messages, sqlite_messages):
        found = read(reader, connections, indexed=indexed)
        if found is not None:
            return found
    return None


def sqlite_messages(
    reader: AnyReader, connections: Sequence[Connection], *, indexed: bool = False
) -> Iterator[Message] | None:
    """The messages of ``connections`` of a ROS 2 sqlite3 bag, each blob read into a reused buffer.

    rosbags' own query (same rows, same order: the ``timestamp`` index is required) picks
    the rows; the data comes through sqlite's blob API without an intermediate copy.
    None for anything else. ``indexed`` changes nothing: sqlite3 reads only the rows asked for.
    """
    del indexed
    readers = getattr(reader, "readers", [])
    storage = getattr(readers[0], "storage", None) if reader.is2 and len(readers) == 1 else None
    if isinstance(storage, Sqlite3Reader):
        plans = [(storage, {connection.id: connection for connection in connections})]
    elif isinstance(storage, DirectoryReader) and storage.metadata.compression_mode != "message":
        plans = []
        for inner in storage.storages:
            if not isinstance(inner, Sqlite3Reader):
                return None
            plans.append((inner, _channel_map(inner, connections)))
    else:
        return None
    if not all(inner.dbconn is not None and _timestamp_index(inner) for inner, _ in plans):
        return None
    return _sqlite_messages(plans)


def _timestamp_index(storage: Sqlite3Reader) -> bool:
    assert storage.dbconn is not None
    query = "SELECT sql FROM sqlite_master WHERE type = 'index' AND tbl_name = 'messages'"
    return any("timestamp" in str(sql) for (sql,) in storage.dbconn.execute(query))


def _sqlite_messages(plans: list[tuple[Sqlite3Reader, dict[int, Connection]]]) -> Iterator[Message]:
    buffers = _Buffers()
    for storage, channels in plans:
        if not channels:
            continue
        database = storage.dbconn
        assert database is not None
        ids = tuple(channels)
        marks = ",".join("?" for _ in ids)
        query = (  # rosbags' query (its row order), with the row id and size in place of the data
            "SELECT messages.id,topics.id,messages.timestamp,length(messages.data) "  # noqa: S608 - only placeholders
            f"FROM messages JOIN topics ON messages.topic_id=topics.id WHERE topics.id IN ({marks}) ORDER BY timestamp"
        )
        for row, channel, timestamp, size in database.execute(query, ids):
            buffer = buffers.get(size)
            with database.blob_open("main", "messages", "data", row, False) as blob:  # noqa: FBT003 - apsw's signature
                blob.read_into(buffer)
            yield channels[channel], timestamp, memoryview(buffer)


def ros1_messages(
    reader: AnyReader, connections: Sequence[Connection], *, indexed: bool = False
) -> Iterator[Message] | None:
    """The messages of ``connections`` of a single ROS 1 bag, or None for anything else."""
    readers = getattr(reader, "readers", [])
    bag = readers[0] if not reader.is2 and len(readers) == 1 else None
    if not isinstance(bag, Reader1) or bag.bio is None:
        return None
    if any(connection.id not in bag.indexes for connection in connections):
        return None
    return _ros1_messages(bag, connections, indexed=indexed)


_ROS1_MESSAGE_OP = 2
_ROS1_CONNECTION_OP = 7
_U32 = struct.Struct("<I")


def _ros1_messages(bag: Reader1, connections: Sequence[Connection], *, indexed: bool) -> Iterator[Message]:
    bio = bag.bio
    assert bio is not None
    by_id = {connection.id: connection for connection in bag.connections}
    plain = ros1_decompressors["none"]
    buffers = _Buffers()
    current: tuple[int, memoryview] | None = None
    for entry in heapq.merge(*[bag.indexes[connection.id] for connection in connections]):
        chunk = bag.chunks[entry.chunk_pos]
        if indexed and chunk.decompressor is plain:
            connection_id, data = _ros1_record(_FileRecords(bio, chunk.datapos + entry.offset))
        else:
            if current is None or current[0] != entry.chunk_pos:
                current = entry.chunk_pos, _ros1_chunk(bio, chunk, plain, buffers)
            connection_id, data = _ros1_record(_ViewRecords(current[1], entry.offset))
        yield by_id[connection_id], entry.time, data


def _ros1_chunk(bio: BinaryIO, chunk: Any, plain: Any, buffers: _Buffers) -> memoryview:
    bio.seek(chunk.datapos)
    if chunk.decompressor is plain:
        buffer = buffers.get(chunk.datasize)
        if bio.readinto(buffer) != chunk.datasize:  # type: ignore[attr-defined]
            raise ValueError("ROS 1 bag is truncated")
        return memoryview(buffer)
    return memoryview(chunk.decompressor(_read(bio, chunk.datasize)))


class _FileRecords:
    """Sized blocks read from the file from ``offset`` on (positioned reads: the file's buffer is not refilled)."""

    def __init__(self, bio: BinaryIO, offset: int) -> None:
        self.bio, self.offset = bio, offset

    def sized(self) -> memoryview:
        (size,) = _U32.unpack(_pread(self.bio, 4, self.offset))
        data = _pread(self.bio, size, self.offset + 4)
        self.offset += 4 + size
        return memoryview(data)


class _ViewRecords:
    """Sized blocks of a chunk in memory, as views."""

    def __init__(self, view: memoryview, offset: int) -> None:
        self.view, self.offset = view, offset

    def sized(self) -> memoryview:
        (size,) = _U32.unpack_from(self.view, self.offset)
        start = self.offset + 4
        if start + size > len(self.view):
            raise ValueError("truncated record in ROS 1 chunk")
        self.offset = start + size
        return self.view[start : self.offset]


def _ros1_record(records: _FileRecords | _ViewRecords) -> tuple[int, memoryview]:
    """Connection id and data of the message record at the position (connection records before it skipped)."""
    while True:
        header = _ros1_header(records.sized())
        data = records.sized()
        op = header.get("op")
        if op == bytes([_ROS1_CONNECTION_OP]):
            continue
        if op != bytes([_ROS1_MESSAGE_OP]) or len(header.get("conn", b"")) != 4:
            raise ValueError("expected to find message data")
        return _U32.unpack(header["conn"])[0], data


def _ros1_header(binary: memoryview) -> dict[str, bytes]:
    fields: dict[str, bytes] = {}
    position, end = 0, len(binary)
    while position < end:
        (size,) = _U32.unpack_from(binary, position)
        position += 4
        if position + size > end:
            raise ValueError("declared field size is too large for header")
        name, sep, value = bytes(binary[position : position + size]).partition(b"=")
        if not sep:
            raise ValueError("header field could not be parsed")
        fields[name.decode()] = value
        position += size
    return fields


def mcap_messages(
    reader: AnyReader, connections: Sequence[Connection], *, indexed: bool = False
) -> Iterator[Message] | None:
    """The messages of ``connections`` as AnyReader yields them, or None when the bag is not a plain MCAP.

    With ``indexed`` the messages of uncompressed chunks are found through the chunk's
    message index and read one by one (for topics much smaller than their chunks).
    """
    plan = _plan(reader, connections)
    if plan is None:
        return None
    storage, channels = plan
    return _messages(storage, channels, indexed=indexed)


def _plan(reader: AnyReader, connections: Sequence[Connection]) -> tuple[McapReader, dict[int, Connection]] | None:
    found = _storage(reader, connections)
    if found is None:
        return None
    storage, channels = found
    if storage.bio is None or not storage.chunks:
        return None
    for before, after in zip(storage.chunks, storage.chunks[1:], strict=False):
        if before.chunk_start_offset >= after.chunk_start_offset or before.message_end_time > after.message_start_time:
            return None  # overlapping chunks: rosbags merges them by time
    return storage, channels


def _storage(reader: AnyReader, connections: Sequence[Connection]) -> tuple[McapReader, dict[int, Connection]] | None:
    """The one MCAP file of the bag, and its channel ids of ``connections``."""
    readers = getattr(reader, "readers", [])
    storage = getattr(readers[0], "storage", None) if reader.is2 and len(readers) == 1 else None
    if isinstance(storage, McapReader):
        return storage, {connection.id: connection for connection in connections}
    if not isinstance(storage, DirectoryReader):
        return None
    if storage.metadata.compression_mode == "message" or len(storage.storages) != 1:
        return None
    inner = storage.storages[0]
    return (inner, _channel_map(inner, connections)) if isinstance(inner, McapReader) else None


def _channel_map(storage: McapReader | Sqlite3Reader, connections: Sequence[Connection]) -> dict[int, Connection]:
    """Storage channel id -> the reader's connection, matched as rosbags' DirectoryReader does."""
    channels: dict[int, Connection] = {}
    for inner in storage.connections:
        for outer in connections:
            if (
                outer.topic == inner.topic
                and outer.msgtype == inner.msgtype
                and outer.ext == inner.ext
                and (not inner.digest or not outer.digest or outer.digest == inner.digest)
            ):
                channels[inner.id] = outer
                break
    return channels


class _Buffers:
    """Chunk buffers, each reused once no message view of it is alive any more (saves allocating them).

    Up to ``keep`` buffers of at most ``keep_bytes`` in all are kept for reuse (enough for
    the messages read ahead and waiting for their pair).
    """

    def __init__(self, keep: int = 24, keep_bytes: int = 256 << 20) -> None:
        self.keep, self.keep_bytes = keep, keep_bytes
        self.pool: list[bytearray] = []

    def get(self, size: int) -> bytearray:
        """A buffer of ``size`` bytes that nothing else refers to."""
        for buffer in self.pool:
            if _unexported(buffer):
                if len(buffer) > size:
                    del buffer[size:]
                elif len(buffer) < size:
                    buffer.extend(bytes(size - len(buffer)))
                return buffer
        buffer = bytearray(size)
        if len(self.pool) < self.keep and sum(map(len, self.pool)) + size <= self.keep_bytes:
            self.pool.append(buffer)
        return buffer


def _unexported(buffer: bytearray) -> bool:
    """Whether no memoryview (or array built on one) still uses ``buffer``: only then can it be resized."""
    try:
        buffer.append(0)
    except BufferError:
        return False
    buffer.pop()
    return True


def _messages(storage: McapReader, channels: dict[int, Connection], *, indexed: bool) -> Iterator[Message]:
    bio = storage.bio
    assert bio is not None
    buffers = _Buffers()
    for chunk in storage.chunks:
        if not any(chunk.channel_count.get(channel, 0) for channel in channels):
            continue
        if (
            indexed
            and not chunk.compression
            and all(
                channel in chunk.message_index_offsets for channel in channels if chunk.channel_count.get(channel, 0)
            )
        ):
            yield from _indexed_chunk(bio, chunk, channels)
        else:
            yield from _whole_chunk(bio, chunk, channels, buffers)


def _whole_chunk(bio: BinaryIO, chunk: Any, channels: dict[int, Connection], buffers: _Buffers) -> Iterator[Message]:
    """One read of the chunk; its messages in time order (stable, as rosbags sorts them) as views."""
    bio.seek(chunk.chunk_start_offset + 9 + 24)
    (crc,) = struct.unpack("<I", _read(bio, 4))
    bio.seek(chunk.chunk_start_offset + _CHUNK_HEADER + len(chunk.compression))
    compressed: bytes | bytearray
    if chunk.compression:
        compressed = _read(bio, chunk.compressed_size)
    else:  # read in place into a free buffer: the chunk is the data
        compressed = buffers.get(chunk.compressed_size)
        if bio.readinto(compressed) != chunk.compressed_size:  # type: ignore[attr-defined]
            raise ValueError("MCAP file is truncated")
    data = decompress(compressed, chunk.compression, chunk.uncompressed_size, crc)  # type: ignore[arg-type]
    view = memoryview(data)
    end = len(view)
    found: list[tuple[int, int, int, int]] = []
    position = 0
    while position < end:
        op, length = _RECORD.unpack_from(view, position)
        body = position + 9
        position = body + length
        if position > end:
            raise ValueError("truncated record in MCAP chunk")
        if op == _MESSAGE_OP:
            channel, _, log_time, _ = _MESSAGE.unpack_from(view, body)
            if channel in channels:
                found.append((log_time, channel, body + _MESSAGE.size, position))
    found.sort(key=lambda item: item[0])
    for log_time, channel, start, stop in found:
        yield channels[channel], log_time, view[start:stop]


def _indexed_chunk(bio: BinaryIO, chunk: Any, channels: dict[int, Connection]) -> Iterator[Message]:
    """The wanted messages of an uncompressed chunk, each read on its own through the message index."""
    records_start = chunk.chunk_start_offset + _CHUNK_HEADER
    entries: list[tuple[int, int, int]] = []
    for channel in channels:
        offset = chunk.message_index_offsets.get(channel)
        if offset is None or not chunk.channel_count.get(channel, 0):
            continue
        head = _pread(bio, 9 + 6, offset)
        op, _ = _RECORD.unpack_from(head)
        if op != _MESSAGE_INDEX_OP:
            raise ValueError("MCAP message index offset does not point to a message index")
        index_channel, size = struct.unpack_from("<HI", head, 9)
        if index_channel != channel:
            raise ValueError("MCAP message index names another channel")
        raw = _pread(bio, size, offset + 9 + 6)
        entries.extend((log_time, position, channel) for log_time, position in _INDEX_ENTRY.iter_unpack(raw))
    entries.sort()  # time, then file order: rosbags' stable sort of the chunk by time
    for log_time, position, channel in entries:
        start = records_start + position
        head = _pread(bio, 9 + _MESSAGE.size, start)
        op, length = _RECORD.unpack_from(head)
        record_channel, _, record_time, _ = _MESSAGE.unpack_from(head, 9)
        if op != _MESSAGE_OP or record_channel != channel or record_time != log_time or length < _MESSAGE.size:
            raise ValueError("MCAP message index does not match the chunk")
        yield channels[channel], log_time, memoryview(_pread(bio, length - _MESSAGE.size, start + 9 + _MESSAGE.size))


def _pread(bio: BinaryIO, size: int, offset: int) -> bytes:
    """``size`` bytes at ``offset``, read without moving or refilling the file's buffer."""
    data = os.pread(bio.fileno(), size, offset)
    if len(data) != size:
        raise ValueError("bag file is truncated")
    return data


def _read(bio: BinaryIO, size: int) -> bytes:
    data = bio.read(size)
    if len(data) != size:
        raise ValueError("MCAP file is truncated")
    return data
