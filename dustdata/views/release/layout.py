"""What a release folder holds, by name, and which relative paths are acceptable in it."""

from __future__ import annotations

import re
from pathlib import PurePosixPath

from dustdata.errors import DustdataError

KIND = "release"
DATA_DIR = "data"
SPLITS_DIR = "splits"
S3DIS_DIR = "s3dis"
PREVIEW_DIR = "preview"
CARD_FILE = "README.md"
CROISSANT_FILE = "croissant.json"
SUMS_FILE = "SHA256SUMS"
PROVENANCE_FILE = "provenance.json"
CHANGELOG_FILE = "CHANGELOG.md"
#: Every top-level entry a release may hold (what ``replace_folder`` may replace).
ENTRIES = (
    DATA_DIR,
    SPLITS_DIR,
    S3DIS_DIR,
    PREVIEW_DIR,
    CARD_FILE,
    CROISSANT_FILE,
    SUMS_FILE,
    PROVENANCE_FILE,
    CHANGELOG_FILE,
)
RELEASE_FORMAT = "dustdata-release/1"
_VERSION = re.compile(r"^(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)$")


class ReleaseError(DustdataError):
    """A release cannot be made, or a folder is not a readable release."""


def parse_version(text: str) -> tuple[int, int, int]:
    """``X.Y.Z`` as three integers.

    Raises:
        ReleaseError: ``text`` is not three dot-separated numbers.
    """
    match = _VERSION.match(text)
    if match is None:
        msg = f"version {text!r} is not X.Y.Z (three numbers without leading zeros)"
        raise ReleaseError(msg)
    return int(match[1]), int(match[2]), int(match[3])


def check_relative(path: str) -> str | None:
    """Why ``path`` (as written in a release) is not a plain relative path inside it, or None."""
    if not path or "\\" in path or "\x00" in path:
        return "is empty or holds a backslash or NUL"
    pure = PurePosixPath(path)
    if pure.is_absolute() or path.startswith("/"):
        return "is an absolute path"
    if any(part in {"..", "."} for part in path.split("/")) or "" in path.split("/"):
        return "holds '..', '.' or an empty component"
    return None
