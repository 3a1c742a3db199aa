"""Input hashes worked out ahead by the build process, for its pool's workers.

A pool's first tasks wait, at start-up, for the fork server to import the build modules
(about a second of one core); the build process is done with its own start-up sooner and
would sit idle beside it. It hashes, meanwhile, the raw inputs of the recordings that start
last, and leaves each hash in a folder of the build's temporaries: a worker about to hash a
file looks there first and hashes, and leaves there, only what it does not find. The work is
the same, only it runs on the core that was idle (and a worker's hash of a file the build
process has not reached yet saves the build process that file). The hashing thread runs at
the lowest priority (nice 19, Linux): on a machine with no idle core it yields to the fork
server and the workers instead of slowing them; and the build stops it, mid-file, when the first
recording is done: from then on its pool starts the tasks it was hashing for.

Each hash is keyed by the file's resolved path, size and times, so a file changed since is
hashed again; a hash is left only when the file did not change while it was being read.
"""

from __future__ import annotations

import hashlib
import os
import threading
from contextlib import contextmanager, suppress
from typing import TYPE_CHECKING

from dustdata.files import atomic_path

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator
    from pathlib import Path

#: Name ending of a hash left in the folder.
_SUFFIX = ".sha256"
#: Bytes read at a time when hashing ahead (between them, the thread looks whether to stop).
_CHUNK = 1 << 22
#: Nice value of the hashing thread: the lowest priority, it only takes cores nothing else wants.
_NICE = 19


def file_identity(path: Path) -> str:
    """What a file's hash is valid for: its resolved path, size and times (a file changed since has another)."""
    real = path.resolve()
    status = real.stat()
    return f"{real} {status.st_size} {status.st_mtime_ns} {status.st_ctime_ns}"


def _entry(folder: Path, identity: str) -> Path:
    return folder / (hashlib.sha256(identity.encode()).hexdigest()[:32] + _SUFFIX)


def _lookup(folder: Path, identity: str) -> str | None:
    try:
        digest = _entry(folder, identity).read_text(encoding="ascii")
    except OSError:
        return None
    return digest if len(digest) == hashlib.sha256().digest_size * 2 else None


def _leave(folder: Path, path: Path, identity: str, digest: str) -> None:
    """Leave ``digest`` in ``folder`` when the file is still what ``identity`` says (it did not change meanwhile)."""
    with suppress(OSError):
        if file_identity(path) == identity:
            with atomic_path(_entry(folder, identity)) as tmp:
                tmp.write_text(digest, encoding="ascii")


def through_folder(folder: Path | None, hashed: Callable[[Path], str]) -> Callable[[Path], str]:
    """``hashed``, taking a file's hash from ``folder`` when it is there, and leaving it there when not."""
    if folder is None:
        return hashed

    def sha256(path: Path) -> str:
        identity = file_identity(path)
        known = _lookup(folder, identity)
        if known is not None:
            return known
        digest = hashed(path)
        _leave(folder, path, identity, digest)
        return digest

    return sha256


def hash_ahead(folder: Path, paths: Iterable[Path], stop: threading.Event) -> None:
    """Leave the hash of each of ``paths`` (in order) in ``folder``, unless there already; until ``stop`` is set.

    A file that cannot be read is skipped: the worker that needs it names the problem.
    """
    for path in paths:
        with suppress(OSError):
            identity = file_identity(path)
            if _lookup(folder, identity) is not None:
                continue
            digest = _sha256_unless(stop, path)
            if digest is None:
                return
            _leave(folder, path, identity, digest)


def _sha256_unless(stop: threading.Event, path: Path) -> str | None:
    """SHA-256 of the file, hex, read a chunk at a time; None once ``stop`` is set."""
    digest = hashlib.sha256()
    chunk = bytearray(_CHUNK)
    view = memoryview(chunk)
    with path.open("rb", buffering=0) as handle:
        while size := handle.readinto(chunk):
            if stop.is_set():
                return None
            digest.update(view[:size])
    return None if stop.is_set() else digest.hexdigest()


def _lowest_priority() -> None:
    """Give the calling thread the lowest CPU priority (Linux: a thread's own nice value)."""
    with suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), _NICE)


def _hash_ahead_quietly(folder: Path, paths: list[Path], stop: threading.Event) -> None:
    _lowest_priority()
    hash_ahead(folder, paths, stop)


@contextmanager
def hashing_ahead(folder: Path, paths: Iterable[Path]) -> Iterator[Callable[[], None]]:
    """Run :func:`hash_ahead` on a thread of its own until the block ends; yields the function that stops it sooner.

    Hashing releases the GIL: the block runs on meanwhile.
    """
    folder.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    thread = threading.Thread(
        target=_hash_ahead_quietly, args=(folder, list(paths), stop), name="dustdata-hash-ahead", daemon=True
    )
    thread.start()
    try:
        yield stop.set
    finally:
        stop.set()
        thread.join()


def input_paths(path: Path) -> list[Path]:
    """The files of a recording's raw input: the file itself, or a folder's files (a ROS 2 bag), sorted.

    Empty when it cannot be listed: the worker that opens it names the problem.
    """
    try:
        if path.is_dir():
            return sorted(file for file in path.rglob("*") if file.is_file())
    except OSError:
        return []
    return [path] if path.is_file() else []
