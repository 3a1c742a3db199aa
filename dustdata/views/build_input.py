"""What an export reads from a build: its subsets, recordings, frames and split lists.

Exports read the store, never the raw recordings. :func:`open_build` checks that a
folder is a build with point clouds in it (one line naming it otherwise), holds a
shared lock on the build's lock file meanwhile, so that no ``dustdata build`` changes
files while an export reads them, and returns what the exports need per recording:
frame indices, source frames, point counts, poses and start times. :func:`frame_splits`
places every frame in the split its split list names.
"""

from __future__ import annotations

import fcntl
import json
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.build.pipeline import LOCK_FILE
from dustdata.dataset.config import SPLIT_NAMES
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.splits import SPLITS_DIR, read_split_lists
from dustdata.dataset.store import read_frames
from dustdata.errors import StoreError

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

    import numpy.typing as npt
    import pyarrow as pa

#: Split index of a frame no split list names.
NO_SPLIT = -1


@dataclass(frozen=True, slots=True)
class BuiltRecording:
    """One recording of a build: its subset and, per frame in frame order, what exports need."""

    name: str
    subset: str
    frames: npt.NDArray[np.int64]
    source_frames: npt.NDArray[np.int64]
    n_points: npt.NDArray[np.int64]
    poses: npt.NDArray[np.float64]
    t_start_ns: npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class Build:
    """A build to export: subsets in config order, recordings by subset, then name."""

    path: Path
    subsets: tuple[str, ...]
    recordings: tuple[BuiltRecording, ...]

    @property
    def points(self) -> int:
        """Points in the build."""
        return sum(int(recording.n_points.sum()) for recording in self.recordings)


@contextmanager
def open_build(path: Path) -> Iterator[Build]:
    """The build at ``path``, read under a shared lock held until the block ends.

    Raises:
        StoreError: ``path`` is no build, its manifest or frames are unreadable, it holds
            no point clouds, or a build is writing to it.
    """
    if not path.is_dir():
        raise StoreError(f"{path}: no such build folder")
    with _shared_lock(path):
        yield _read_build(path)


@contextmanager
def _shared_lock(path: Path) -> Iterator[None]:
    lock = path / LOCK_FILE
    if not lock.is_file():
        yield
        return
    with lock.open("rb") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError as error:
            msg = f"{path}: a build is writing here (lock {lock} is held); export when it is done"
            raise StoreError(msg) from error
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _read_build(path: Path) -> Build:
    manifest = _read_manifest(path)
    try:
        subsets = tuple(str(subset["name"]) for subset in manifest["subsets"])
        members = {str(entry["name"]): str(entry["subset"]) for entry in manifest["recordings"]}
    except (KeyError, TypeError) as error:
        raise StoreError(f"{path / MANIFEST_FILE}: not a dustdata build manifest (no {error})") from error
    table = read_frames(path)
    order = {subset: index for index, subset in enumerate(subsets)}
    names = sorted(members, key=lambda name: (order.get(members[name], len(order)), name))
    recordings = tuple(_recording(table, name, members[name]) for name in names)
    if not any(len(recording.frames) for recording in recordings):
        raise StoreError(f"{path}: the build holds no point clouds; nothing to export")
    return Build(path, subsets, recordings)


def _read_manifest(path: Path) -> dict[str, Any]:
    manifest = path / MANIFEST_FILE
    if not manifest.is_file():
        raise StoreError(f"{path}: not a dustdata build (no {MANIFEST_FILE}); make one with dustdata build")
    try:
        document = json.loads(manifest.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise StoreError(f"{manifest}: unreadable build manifest: {error}") from error
    if not isinstance(document, dict):
        raise StoreError(f"{manifest}: not a dustdata build manifest (not a JSON object)")
    return document


def _recording(table: pa.Table, name: str, subset: str) -> BuiltRecording:
    mask = np.asarray(table.column("recording").to_numpy(zero_copy_only=False) == name)
    rows = table.filter(mask)
    frames = rows.column("frame").to_numpy().astype(np.int64)
    order = np.argsort(frames, kind="stable")
    attrs = [json.loads(str(text)) for text in rows.column("attrs").to_pylist()]
    source = np.array([int(values.get("source_frame", frame)) for values, frame in zip(attrs, frames, strict=True)])
    poses = np.asarray(rows.column("pose").to_pylist(), dtype=np.float64).reshape(-1, 4, 4)
    return BuiltRecording(
        name=name,
        subset=subset,
        frames=frames[order],
        source_frames=source.astype(np.int64)[order],
        n_points=rows.column("n_points").to_numpy().astype(np.int64)[order],
        poses=poses[order],
        t_start_ns=rows.column("t_start_ns").to_numpy().astype(np.int64)[order],
    )


def frame_splits(build: Build, *, required: bool) -> dict[str, npt.NDArray[np.int8]] | None:
    """Per recording, the split of each frame (index into ``SPLIT_NAMES``, or ``NO_SPLIT``).

    None when the build has no split lists and they are not ``required``.

    Raises:
        StoreError: the lists are required and missing, or name a subset, recording or
            frame the build does not hold, or a frame twice.
    """
    lists = read_split_lists(build.path)
    if not lists:
        if required:
            raise StoreError(f"{build.path}: no split lists ({SPLITS_DIR}/); run dustdata split {build.path} first")
        return None
    splits = {recording.name: np.full(len(recording.frames), NO_SPLIT, dtype=np.int8) for recording in build.recordings}
    for subset, by_split in lists.items():
        for index, split in enumerate(SPLIT_NAMES):
            _place(build, subset, split, by_split[split], index, splits)
    return splits


def _place(
    build: Build,
    subset: str,
    split: str,
    entries: list[tuple[str, int]],
    index: int,
    splits: dict[str, npt.NDArray[np.int8]],
) -> None:
    """Mark the frames of one split list, checking each against the build."""
    path = build.path / SPLITS_DIR / subset / f"{split}.txt"
    recordings = {recording.name: recording for recording in build.recordings}
    positions: dict[str, dict[int, int]] = {}
    for line, (name, source_frame) in enumerate(entries, start=1):
        where = f"{path}: line {line}: {name}/{source_frame}"
        recording = recordings.get(name)
        if recording is None:
            raise StoreError(f"{where}: recording {name!r} is not in the build (run dustdata split again)")
        if recording.subset != subset:
            raise StoreError(f"{where}: recording {name!r} is in subset {recording.subset!r}, not {subset!r}")
        if name not in positions:
            positions[name] = {int(frame): index for index, frame in enumerate(recording.source_frames)}
        position = positions[name].get(source_frame)
        if position is None:
            raise StoreError(f"{where}: the build holds no source frame {source_frame} of {name!r}")
        previous = splits[name][position]
        if previous != NO_SPLIT:
            raise StoreError(f"{where}: the frame is listed twice (also in {SPLIT_NAMES[previous]})")
        splits[name][position] = index
