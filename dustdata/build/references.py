"""Reference models shared by the recordings of one build that use the same reference.

Several recordings of a drive are often compared with one dust-free reference
drive (``reference = { path = "raw/clean" }``); building its map once per build
process, not once per recording, saves decoding and accumulating its sweeps.
The cache is keyed by everything the model depends on (the reference's
files (path, size and times), its frame selection, the source options, the range filter and the
pre-label parameters), so a hit gives the very model a fresh build would.
It is an object the task runner owns and hands to each task; pickled into
another process it arrives empty. Worker processes share a model through a
folder instead (:func:`shared_model`): the first to need it builds it and
stores it there, holding the folder's lock for that key meanwhile, and the
others load it; the reference's input hashes likewise (:func:`shared_sha256`).
The build gives that folder to the recordings whose reference another
recording of the same run uses, and removes it when done.
"""

from __future__ import annotations

import fcntl
import hashlib
import pickle
from collections import OrderedDict
from contextlib import suppress
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from dustdata.build.hashes import file_identity
from dustdata.dataset.integrity import file_sha256
from dustdata.files import atomic_path

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

Model = TypeVar("Model")

#: References kept: recordings sharing one usually follow each other.
_KEPT = 2


class ReferenceCache:
    """Built reference models by key, the ``_KEPT`` most recently used."""

    def __init__(self) -> None:
        """An empty cache."""
        self._models: OrderedDict[str, Any] = OrderedDict()
        self._hashes: dict[str, str] = {}

    def get(self, key: str) -> Any | None:
        """The model built for ``key``, or None."""
        model = self._models.get(key)
        if model is not None:
            self._models.move_to_end(key)
        return model

    def put(self, key: str, model: object) -> None:
        """Keep ``model`` for ``key``, dropping the least recently used beyond ``_KEPT``."""
        self._models[key] = model
        self._models.move_to_end(key)
        while len(self._models) > _KEPT:
            self._models.popitem(last=False)

    def sha256(self, shared: Iterable[str | Path]) -> Callable[[Path], str]:
        """``file_sha256`` reading each of the ``shared`` files (a reference's) once in this process.

        What :func:`shared_sha256` is to workers, for the recordings one process builds in turn
        (``--jobs 1``): three recordings against one 126 MB clean capture hashed it three times.
        """
        return _hashed_once(shared, self._hash)

    def _hash(self, identity: str, compute: Callable[[], str]) -> str:
        digest = self._hashes.get(identity)
        if digest is None:
            digest = self._hashes[identity] = compute()
        return digest

    def get_or_build(
        self, key: str | None, build: Callable[[], Model], kind: type[Model], folder: Path | None = None
    ) -> Model:
        """The ``kind`` model kept for ``key``, else one built (or loaded from ``folder``) and kept for it.

        ``key`` None: built, not kept. ``folder``: shared with other processes (:func:`shared_model`).
        """
        model = None if key is None else self.get(key)
        if isinstance(model, kind):
            return model
        if key is None:
            return build()
        built = build() if folder is None else shared_model(folder, key, build, kind)
        self.put(key, built)
        return built

    def __len__(self) -> int:
        """How many models are kept."""
        return len(self._models)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled (sent to a worker process) empty: its models are large and rebuilt there, its hashes taken again."""
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Arrives empty in the other process."""
        del state
        self._models = OrderedDict()
        self._hashes = {}


def shared_model(folder: Path, key: str, build: Callable[[], Model], kind: type[Model]) -> Model:
    """The ``kind`` model another process stored in ``folder`` for ``key``, else ``build()``, stored there.

    One process at a time per key (an exclusive lock on the key's lock file), so a
    model is built once however many workers need it; the file is written under a
    temporary name and renamed. The folder is the build's own, written in this run
    only, so what it holds is what ``build()`` would give. A folder that cannot be
    used (gone, read-only) just means building here.
    """
    name = hashlib.sha256(key.encode()).hexdigest()
    path = folder / f"{name}.pickle"
    try:
        lock = (folder / f"{name}.lock").open("a")
    except OSError:
        return build()
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        stored = _stored(path, kind)
        if stored is not None:
            return stored
        built = build()
        with suppress(OSError), atomic_path(path) as temporary:
            temporary.write_bytes(pickle.dumps(built, protocol=pickle.HIGHEST_PROTOCOL))
        return built


def _stored(path: Path, kind: type[Model]) -> Model | None:
    """The ``kind`` model stored at ``path``, or None (not there yet)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    model = pickle.loads(data)  # noqa: S301 - written by this build's own workers, this run
    return model if isinstance(model, kind) else None


def shared_sha256(folder: Path, shared: Iterable[str | Path]) -> Callable[[Path], str]:
    """``file_sha256``, through ``folder`` for the ``shared`` files (a reference's): each read once per build.

    Keyed by the file's resolved path, size and times, so a file changed meanwhile is read again.
    """
    return _hashed_once(shared, lambda identity, compute: shared_model(folder, identity, compute, str))


def _hashed_once(
    shared: Iterable[str | Path], through: Callable[[str, Callable[[], str]], str]
) -> Callable[[Path], str]:
    """``file_sha256`` of the ``shared`` files looked up ``through`` a store of hashes by the file's identity."""
    resolved = {Path(path).resolve() for path in shared}

    def sha256(path: Path) -> str:
        real = path.resolve()
        if real not in resolved:
            return file_sha256(path)
        return through(f"sha256 {file_identity(real)}", partial(file_sha256, path))

    return sha256
