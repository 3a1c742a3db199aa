"""``SHA256SUMS``: the digest of every file of a release, in the format ``sha256sum -c`` reads."""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path

from dustdata.dataset.integrity import file_sha256
from dustdata.files import MARKER
from dustdata.views.release.layout import SUMS_FILE, check_relative

_LINE = re.compile(r"^(?P<digest>[0-9a-f]{64})  (?P<path>.+)$")
#: Top-level files no digest covers: the digests themselves and the output folder's marker.
UNLISTED = frozenset({SUMS_FILE, MARKER})


@dataclass(frozen=True, slots=True)
class TreeEntry:
    """One entry found under a release: its relative POSIX path and what it is."""

    path: str
    kind: str  # "file", "link" or "other"


def walk(root: Path) -> list[TreeEntry]:
    """Every entry below ``root`` except folders, sorted; symbolic links are listed, never followed."""
    found: list[TreeEntry] = []
    for folder, subfolders, files in os.walk(root, followlinks=False):
        relative = os.path.relpath(folder, root)
        prefix = "" if relative == "." else relative.replace(os.sep, "/") + "/"
        for name in [*subfolders, *files]:
            mode = (Path(folder) / name).lstat().st_mode
            if stat.S_ISDIR(mode):
                continue
            kind = "file" if stat.S_ISREG(mode) else "link" if stat.S_ISLNK(mode) else "other"
            found.append(TreeEntry(prefix + name, kind))
    return sorted(found, key=lambda entry: entry.path)


def sums_text(root: Path) -> str:
    """The ``SHA256SUMS`` of ``root``: every regular file but :data:`UNLISTED`, sorted by path."""
    lines = [
        f"{file_sha256(root / entry.path)}  {entry.path}\n"
        for entry in walk(root)
        if entry.kind == "file" and entry.path not in UNLISTED
    ]
    return "".join(lines)


def parse_sums(text: str) -> tuple[dict[str, str], list[str]]:
    """Path -> digest from a ``SHA256SUMS`` text, and a problem per bad line (nothing is trusted)."""
    digests: dict[str, str] = {}
    problems: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        match = _LINE.match(line)
        if match is None:
            problems.append(f"{SUMS_FILE}: line {number}: not '<sha256>  <path>'")
            continue
        path = match["path"]
        why = check_relative(path)
        if why is not None:
            problems.append(f"{SUMS_FILE}: line {number}: {path!r} {why}; refused")
        elif path in digests:
            problems.append(f"{SUMS_FILE}: line {number}: {path} listed twice")
        else:
            digests[path] = match["digest"]
    return digests, problems
