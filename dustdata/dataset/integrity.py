"""Store integrity: what every written file must hold, and checks of files against it.

A :class:`FileRecord` is a file's size and SHA-256, taken when the file was written. Two
checks use it:

* :func:`changed_since` (cheap, one ``stat``): has the file been written, renamed or had
  its times set since a reference time? Every write through the filesystem, also one
  that restores the modification time with ``os.utime``, sets the inode change time
  (``st_ctime``), which no system call can set back. The reference is the modification
  time of the file that holds the record, written after the file it describes.
* :func:`verify` (full): read the whole file and compare size and SHA-256. This is
  what ``dustdata check`` does for every file and what a build does for a file whose
  change time moved; it also finds what ``stat`` cannot see (a disk's bit rot, a
  clock set back).

SHA-256 because OpenSSL computes it with the CPU's SHA extensions (about 1.1 GB/s a core
here, BLAKE2b 0.8) and the manifest already names inputs by it; a faster non-cryptographic
hash (xxHash) would add a dependency to speed up only the full check, which reads from
disk at about the same rate (``benchmarks/check.py`` prints both).
"""

from __future__ import annotations

import hashlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

#: Hash of the records (the key in their JSON form).
HASH_NAME = "sha256"

#: Files hashed at once by :func:`verify_all` (hashlib and reads release the GIL).
VERIFY_THREADS = 4


@dataclass(frozen=True, slots=True)
class FileRecord:
    """A file's size and content hash as written."""

    size: int
    sha256: str

    @classmethod
    def of(cls, path: Path) -> FileRecord:
        """Record ``path`` as it is now."""
        return cls(path.stat().st_size, file_sha256(path))

    def to_json(self) -> dict[str, Any]:
        """JSON form: ``{"bytes": ..., "sha256": ...}`` (the manifest's input form)."""
        return {"bytes": self.size, HASH_NAME: self.sha256}

    @classmethod
    def from_json(cls, values: dict[str, Any]) -> FileRecord:
        """Inverse of :meth:`to_json`."""
        return cls(int(values["bytes"]), str(values[HASH_NAME]))


@dataclass(frozen=True, slots=True)
class Damage:
    """A file that does not hold what was written: its path, what is wrong, what to do."""

    path: Path
    problem: str
    remedy: str = "rebuild with dustdata build"

    def describe(self) -> str:
        """One line naming the file, the problem and the remedy."""
        return f"{self.path}: {self.problem} ({self.remedy})"


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's content, hex."""
    with path.open("rb") as handle:
        return hashlib.file_digest(handle, HASH_NAME).hexdigest()


def changed_since(path: Path, reference_ns: int) -> bool:
    """True when ``path`` is missing or its inode changed at or after ``reference_ns``."""
    try:
        return path.stat().st_ctime_ns >= reference_ns
    except OSError:
        return True


def verify(path: Path, record: FileRecord) -> str | None:
    """What is wrong with ``path`` against its record, or None when it holds what was written."""
    try:
        size = path.stat().st_size
        if size != record.size:
            return f"size mismatch ({size} bytes, {record.size} written)"
        digest = file_sha256(path)
    except FileNotFoundError:
        return "missing"
    except OSError as error:
        return f"unreadable ({error.strerror or error})"
    return None if digest == record.sha256 else "checksum mismatch"


def verify_all(files: Sequence[tuple[Path, FileRecord]], *, threads: int = VERIFY_THREADS) -> list[Damage]:
    """Verify many files, several at once; the damage in the order given."""
    with ThreadPoolExecutor(max_workers=max(1, min(threads, len(files)))) as pool:
        problems = list(pool.map(lambda item: verify(*item), files))
    return [Damage(path, problem) for (path, _), problem in zip(files, problems, strict=True) if problem is not None]
