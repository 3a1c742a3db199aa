"""What the split search needs of a build: every frame's keys, time, points and dust.

Frames come from ``frames.parquet`` (sorted by recording and frame, with the source frame
from ``attrs.source_frame``), each recording's subset and fingerprint from
``manifest.json``, and dust points per frame from the point files, through a cache that
keeps them for recordings whose build did not change. A build hands in the counts of the
recordings it has just built (its workers counted them as they wrote): those point files
are not read back either.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow.parquet as pq

from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.store import PART_NAME, POINTS_DIR, read_frames
from dustdata.errors import StoreError
from dustdata.frame import LABEL_DUST

if TYPE_CHECKING:
    from collections.abc import Mapping

    import numpy.typing as npt

    IntArray = npt.NDArray[np.int64]
    #: Dust points per frame of recordings a build has just written, by recording name:
    #: (the fingerprint of that build, frame index -> dust points of the frame).
    CountedDust = Mapping[str, tuple[str, Mapping[int, int]]]


@dataclass(frozen=True, slots=True)
class FrameIndex:
    """Every frame of a build, sorted by (recording, frame): what the split search needs of it."""

    recording: npt.NDArray[np.str_]
    frame: IntArray
    source_frame: IntArray
    t_start_ns: IntArray
    points: IntArray
    dust: IntArray
    dust_cache: dict[str, Any]

    def rows(self, recording: str) -> IntArray:
        """Positions of one recording's frames (in frame order)."""
        return np.flatnonzero(self.recording == recording)


def frame_index(
    build: Path, *, dust_cache: Path | None = None, counted: CountedDust | None = None
) -> tuple[FrameIndex, dict[str, str]]:
    """The frames of a build and each recording's subset (from ``manifest.json``).

    Without ``dust_cache`` every frame's dust count is 0 (no point file is read); with it,
    counts are taken from ``counted`` (:data:`CountedDust`) or that cache file where still
    valid (same fingerprint, every frame), else counted in the point file.

    Raises:
        StoreError: ``build`` has no frames.parquet or manifest, or they disagree.
    """
    build = Path(build)
    try:
        manifest = json.loads((build / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise StoreError(f"{build / MANIFEST_FILE}: cannot read the build's manifest ({error})") from error
    subset_of = {entry["name"]: entry["subset"] for entry in manifest.get("recordings", [])}
    fingerprints = {entry["name"]: entry["fingerprint"] for entry in manifest.get("recordings", [])}
    table = read_frames(build).select(["recording", "frame", "t_start_ns", "n_points", "attrs"])
    recording = np.asarray(table.column("recording").to_pylist(), dtype=np.str_)
    frame = table.column("frame").to_numpy().astype(np.int64)
    # sorted in numpy, stable as Arrow's sort_by, which would import pyarrow.compute (0.1 s)
    order = np.lexsort((frame, recording))
    recording, frame = recording[order], frame[order]
    unknown = sorted(set(recording.tolist()) - set(subset_of))
    if unknown:
        raise StoreError(f"{build}: frames.parquet holds recording {unknown[0]!r}, which {MANIFEST_FILE} does not list")
    texts = table.column("attrs").to_pylist()
    attrs = [json.loads(str(texts[row])) for row in order.tolist()]
    source = np.asarray(
        [int(values.get("source_frame", index)) for values, index in zip(attrs, frame.tolist(), strict=True)],
        dtype=np.int64,
    )
    dust, cache = (
        (np.zeros_like(frame), {})
        if dust_cache is None
        else _dust_per_frame(build, dust_cache, recording, frame, fingerprints, counted or {})
    )
    index = FrameIndex(
        recording=recording,
        frame=frame,
        source_frame=source,
        t_start_ns=table.column("t_start_ns").to_numpy().astype(np.int64)[order],
        points=table.column("n_points").to_numpy().astype(np.int64)[order],
        dust=dust,
        dust_cache=cache,
    )
    return index, subset_of


def _dust_per_frame(
    build: Path,
    cache_path: Path,
    recording: npt.NDArray[np.str_],
    frame: IntArray,
    fingerprints: dict[str, str],
    counted: CountedDust,
) -> tuple[IntArray, dict[str, Any]]:
    """Dust points of every frame: handed in by the build, taken from the cache, or counted in the point files.

    The cache keeps each recording's counts with the fingerprint of the build that wrote
    its point file (``manifest.json``), so that a build which rebuilt nothing reads no
    point file. Returns the counts and the cache's new content (the caller writes it).
    """
    try:
        cached = json.loads(cache_path.read_text(encoding="utf-8"))["recordings"]
    except (OSError, ValueError, KeyError, TypeError):
        cached = {}
    dust = np.zeros(len(frame), dtype=np.int64)
    fresh = {}
    for name in sorted(set(recording.tolist())):
        rows = np.flatnonzero(recording == name)
        entry = cached.get(name) if isinstance(cached, dict) else None
        handed = _handed_in(counted.get(name), fingerprints[name], frame[rows])
        if handed is not None:
            counts = handed
        elif (
            isinstance(entry, dict)
            and entry.get("fingerprint") == fingerprints[name]
            and len(entry["dust"]) == len(rows)
        ):
            counts = np.asarray(entry["dust"], dtype=np.int64)
        else:
            counts = _count_dust(build, name, frame[rows])
        dust[rows] = counts
        fresh[name] = {"fingerprint": fingerprints[name], "dust": counts.tolist()}
    return dust, {"recordings": fresh}


def _handed_in(entry: tuple[str, Mapping[int, int]] | None, fingerprint: str, frames: IntArray) -> IntArray | None:
    """A recording's counts as the build handed them in, when of this build and for every one of ``frames``."""
    if entry is None or entry[0] != fingerprint:
        return None
    per_frame = entry[1]
    try:
        return np.asarray([per_frame[number] for number in frames.tolist()], dtype=np.int64)
    except KeyError:
        return None


def _count_dust(build: Path, name: str, frames: IntArray) -> IntArray:
    """One recording's dust points per frame (in the order of ``frames``), from its point file.

    Read batch by batch: memory does not grow with the recording's length.
    """
    part = build / POINTS_DIR / f"recording={name}" / PART_NAME
    last = int(frames.max())
    counts = np.zeros(last + 1, dtype=np.int64)
    try:
        with pq.ParquetFile(part) as points:
            for batch in points.iter_batches(batch_size=1 << 18, columns=["frame", "label"]):
                dusty = batch.column("frame").to_numpy()[batch.column("label").to_numpy() == LABEL_DUST]
                counts += np.bincount(dusty[dusty <= last], minlength=last + 1)
    except (OSError, ValueError) as error:
        raise StoreError(f"{part}: cannot read the point file ({error})") from error
    return counts[frames]
