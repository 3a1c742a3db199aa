"""Split lists of a build: which point clouds are train, val and test.

Layout inside a build directory::

    splits/<subset>/train.txt   one ``<recording>/<source frame>`` per line
    splits/<subset>/val.txt
    splits/<subset>/test.txt

A point cloud is named by its recording and its frame index in the source (the
``source_frame`` of ``frames.parquet``), so that the lists keep their meaning
when a config's frame slice renumbers the store. Views read them with
:func:`read_split_lists`; a malformed line is an error naming the file and line.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from dustdata.errors import StoreError
from dustdata.files import NAME_PATTERN

if TYPE_CHECKING:
    from pathlib import Path

SPLITS_DIR = "splits"
#: The splits of every subset, in the order views number them (S3DIS Area_1, 2, 3).
SPLIT_NAMES = ("train", "val", "test")

_LINE = re.compile(rf"(?P<recording>{NAME_PATTERN[1:-1]})/(?P<frame>0|[1-9][0-9]*)")

#: subset -> split -> (recording, source frame), in file order.
SplitLists = dict[str, dict[str, list[tuple[str, int]]]]


def read_split_lists(build: Path) -> SplitLists:
    """Every subset's split lists in ``build`` (subsets by name); empty when it has none.

    Raises:
        StoreError: a list is missing beside its siblings, unreadable, or has a malformed line.
    """
    root = build / SPLITS_DIR
    if not root.is_dir():
        return {}
    lists: SplitLists = {}
    for folder in sorted(entry for entry in root.iterdir() if entry.is_dir()):
        if not re.fullmatch(NAME_PATTERN, folder.name):
            continue  # not a subset's folder (hidden, or a leftover of an interrupted write)
        lists[folder.name] = {split: _read_list(folder / f"{split}.txt") for split in SPLIT_NAMES}
    return lists


def _read_list(path: Path) -> list[tuple[str, int]]:
    """The (recording, source frame) entries of one list file, in file order."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as error:
        raise StoreError(f"{path}: missing split list (run dustdata split again)") from error
    except (OSError, UnicodeDecodeError) as error:
        raise StoreError(f"{path}: cannot read the split list: {error}") from error
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()  # the final newline ends the last line
    entries = []
    for number, line in enumerate(lines, start=1):
        match = _LINE.fullmatch(line)
        if match is None:
            shown = line if len(line) <= 60 else line[:57] + "..."
            raise StoreError(f"{path}: line {number}: {shown!r} is not <recording>/<source frame>")
        entries.append((match["recording"], int(match["frame"])))
    return entries
