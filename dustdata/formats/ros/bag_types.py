"""An ``AnyReader`` that reuses the typestore of an earlier bag with the same message definitions.

Opening a bag with rosbags parses every message definition the bag embeds and
generates a class per type: about two thirds of the CPU of opening one of the
simulated caren bags, and the same work again for every bag of a build that
embeds the same definitions (a reference opened once per recording, recordings of
one robot). :class:`DefinitionsReader` keeps the typestores it built, by the bag's
definitions (text, format and hash of every connection), so a bag whose
definitions were seen before gets the same typestore. The default typestore (for a
bag without definitions) is made only when such a bag is opened.

It overrides ``AnyReader._open`` (the readers' internals), so it is used only with
the rosbags releases :mod:`dustdata.formats.ros.bag_read` was tested against.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.interfaces import MessageDefinitionFormat
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence
    from pathlib import Path

    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore

#: Typestores kept for reuse, at most this many (one per distinct set of definitions a process meets).
KEEP_TYPESTORES = 16

#: The line between the IDL files of one definition (ROS 2 bags written by rosbag2 with IDL types).
_IDL_SEPARATOR = "=" * 80 + "\n"

DefinitionsKey = tuple[bool, tuple[tuple[str, str, str, str], ...]]


class TypestoreCache:
    """Typestores built from bags' definitions, by those definitions (bounded: oldest dropped)."""

    def __init__(self, keep: int = KEEP_TYPESTORES) -> None:
        """An empty cache keeping at most ``keep`` typestores."""
        self.keep = keep
        self.stores: dict[DefinitionsKey, Typestore] = {}

    def get(self, key: DefinitionsKey, build: Callable[[], Typestore]) -> Typestore:
        """The typestore kept for ``key``, else the one ``build`` makes (then kept)."""
        store = self.stores.get(key)
        if store is None:
            store = build()
            if len(self.stores) >= self.keep:
                del self.stores[next(iter(self.stores))]
            self.stores[key] = store
        return store


class DefinitionsReader(AnyReader):
    """``AnyReader`` whose typestore comes from ``cache`` when a bag with the same definitions was opened before.

    A typestore in the cache is shared by the readers that use it: shipped types added to
    it (:func:`dustdata.formats.ros.messages.register_missing`) are the ones any bag with the
    same definitions lacks.
    """

    def __init__(
        self, paths: Sequence[Path], *, cache: TypestoreCache, default_typestore: Callable[[], Typestore]
    ) -> None:
        """A reader of ``paths``; ``default_typestore`` makes the typestore of a bag without definitions."""
        super().__init__(list(paths))
        self.cache = cache
        self.make_default = default_typestore

    def _open(self) -> None:
        """Open the bag readers; the typestore of their definitions from the cache, else built and checked."""
        assert self.stack is not None
        for bag in self.readers:
            self.stack.enter_context(bag)
        connections = [connection for bag in self.readers for connection in bag.connections]
        defined = [item for item in connections if item.msgdef.format != MessageDefinitionFormat.NONE]
        if connections and not defined:  # nothing to reuse: the default types, as AnyReader does
            store = get_typestore(Stores.EMPTY)
            store.register(self.make_default().fielddefs)
        else:
            key = definitions_key(defined, ros2=self.is2)
            store = self.cache.get(key, lambda: definitions_typestore(defined, ros2=self.is2))
        self.connections = connections
        self.typestore = store


def definitions_key(connections: Sequence[Connection], *, ros2: bool) -> DefinitionsKey:
    """What the typestore of ``connections``' definitions depends on: each one's type, format, text and hash."""
    return ros2, tuple(
        (item.msgtype, item.msgdef.format.name, item.msgdef.data, item.digest or "") for item in connections
    )


def definitions_typestore(connections: Sequence[Connection], *, ros2: bool) -> Typestore:
    """A typestore of the definitions ``connections`` embed, each type's hash checked against the bag's.

    Raises:
        AnyReaderError: a definition's hash differs from the one the bag records.
    """
    types: dict[str, Any] = {}
    digests: dict[str, str] = {}
    parsed: dict[tuple[str, str, str], dict[str, Any]] = {}  # each definition parsed once (/tf and /tf_static)
    for connection in connections:
        definition = (connection.msgtype, connection.msgdef.format.name, connection.msgdef.data)
        if definition not in parsed:
            parsed[definition] = _parsed(connection)
        types.update(parsed[definition])
        if connection.digest:
            digests[connection.msgtype] = connection.digest
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    for msgtype, digest in digests.items():
        found = store.hash_rihs01(msgtype) if ros2 else store.generate_msgdef(msgtype)[1]
        if found != digest:
            raise AnyReaderError(f"message type {msgtype!r} hash mismatch {found} != {digest}")
    return store


def _parsed(connection: Connection) -> dict[str, Any]:
    """The types of one connection's definition: ``.msg`` text, or one or more IDL files."""
    text = connection.msgdef.data
    if connection.msgdef.format == MessageDefinitionFormat.MSG:
        return dict(get_types_from_msg(text, connection.msgtype))
    if not text.startswith(f"{_IDL_SEPARATOR}IDL: "):
        return dict(get_types_from_idl(text))
    types: dict[str, Any] = {}
    for part in text.split(_IDL_SEPARATOR)[1:]:
        _, idl = part.split("\n", 1)
        types.update(get_types_from_idl(idl))
    return types
