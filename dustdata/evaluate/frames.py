"""The build as ``dustdata evaluate`` reads it: subsets and recordings, and which frames to score.

Recordings and subsets come from ``manifest.json``; the split lists are
``BUILD/splits/<subset>/{train,val,test}.txt``, one ``<recording>/<source frame>`` a line (the
frame's index in its source, ``attrs["source_frame"]``, which does not change when the config's
``frames`` slice does).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dustdata.dataset.config import SPLIT_NAMES as SPLITS
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.splits import read_split_lists
from dustdata.errors import StoreError

if TYPE_CHECKING:
    from collections.abc import Sequence


@dataclass(frozen=True, slots=True)
class BuildRecording:
    """A recording of the build: its subset and how many of its points carry a manual label."""

    name: str
    subset: str
    manual: int


@dataclass(frozen=True, slots=True)
class BuildContents:
    """What the manifest of a build says it holds."""

    path: Path
    subsets: tuple[str, ...]
    recordings: tuple[BuildRecording, ...]
    config_file: str
    config_sha256: str

    @property
    def manual(self) -> int:
        """Points with a manual label in the whole build."""
        return sum(recording.manual for recording in self.recordings)


def read_build(build: Path) -> BuildContents:
    """The subsets (config order) and recordings (by name) of the build at ``build``.

    Raises:
        StoreError: ``build`` has no readable ``manifest.json``.
    """
    path = Path(build) / MANIFEST_FILE
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        recordings = tuple(
            BuildRecording(entry["name"], entry["subset"], int(entry.get("manual", 0)))
            for entry in document["recordings"]
        )
        subsets = tuple(subset["name"] for subset in document["subsets"])
        config = document["config"]
    except FileNotFoundError:
        raise StoreError(f"{build}: not a dustdata build (no {MANIFEST_FILE}; dustdata build writes one)") from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise StoreError(f"{path}: not a readable build manifest: {error}") from error
    return BuildContents(Path(build), subsets, recordings, str(config["file"]), str(config["sha256"]))


def _split_frames(build: Path, subsets: Sequence[str]) -> dict[str, dict[str, list[tuple[str, int]]]]:
    """The split lists of ``subsets`` (a subset the build did not split has empty lists).

    Raises:
        StoreError: the build has no splits, or a list is unreadable or malformed.
    """
    lists = read_split_lists(Path(build))
    if not lists:
        raise StoreError(f"{build}: the build has no split lists (run dustdata split {build} first)")
    return {subset: lists.get(subset, {split: [] for split in SPLITS}) for subset in subsets}


@dataclass(frozen=True, slots=True)
class FrameSelection:
    """Which frames a run scores: ``report`` (a split, or None for every frame) and, for a grid, ``search``."""

    report: str | None
    search: str | None
    lists: dict[str, dict[str, frozenset[tuple[str, int]]]] | None

    @classmethod
    def read(cls, contents: BuildContents, report: str | None, search: str | None) -> FrameSelection:
        """Read the split lists the selection needs (none when it scores every frame)."""
        if report is None and search is None:
            return cls(None, None, None)
        read = _split_frames(contents.path, contents.subsets)
        lists = {
            subset: {split: frozenset(entries) for split, entries in splits.items()} for subset, splits in read.items()
        }
        return cls(report, search, lists)

    def roles(self, subset: str, recording: str, source_frame: int) -> tuple[bool, bool]:
        """(searched, reported) for one frame."""
        if self.lists is None:
            return False, True
        key = (recording, source_frame)
        splits = self.lists[subset]
        searched = self.search is not None and key in splits[self.search]
        reported = self.report is not None and key in splits[self.report]
        return searched, reported

    def listed(self, subset: str, split: str) -> int:
        """Frames the split list of ``subset`` names."""
        return 0 if self.lists is None else len(self.lists[subset][split])

    def describe(self) -> str:
        """The reported frames, for the report's title."""
        return "all frames" if self.report is None else f"{self.report} split"
