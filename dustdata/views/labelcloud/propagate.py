"""``dustdata labelcloud propagate``: a static sensor's corrections onto the same pixels of other frames.

A static sensor sees a standing object through the same (ring, column) pixels in every
frame, so a correction made on one frame holds for the others wherever that pixel returns
from the same range. A *correction* is a manual label that differs from what the point
showed before (a label file's optional ``previous`` column; rows of files without it all
count; propagated labels never do). Each point of the target frames that has no manual label takes the label of the
nearest frame's correction at its pixel and echo, if its range is within the tolerance of
that correction's range. The changed points are written as one label set of their own
(``dustdata labels revert`` takes it back); a second run finds them manual and changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.label_keys import store_source_frames
from dustdata.dataset.label_log import LabelSet, write_label_set
from dustdata.dataset.labels import (
    LABEL_KEY_COLUMNS,
    frame_point_keys,
    label_files,
    read_label_file,
    read_provenance,
)
from dustdata.frame import LABEL_UNLABELED, SOURCE_MANUAL, UNKNOWN_INDEX
from dustdata.steps.extract import source_frame
from dustdata.views.labelcloud.frames import BuildView
from dustdata.views.labelcloud.project import PROPAGATE_KIND, ProjectError

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame

#: Bits of the frame index in a combined (pixel rank, frame) search key.
_FRAME_BITS = 24
DEFAULT_TOLERANCE_M = 0.05


@dataclass(slots=True)
class PropagateReport:
    """What a propagation changed, per target frame."""

    recording: str
    corrections: int
    changed: list[tuple[int, int, int]] = field(default_factory=list)  # (frame, source frame, points)
    label_set: LabelSet | None = None
    written: bool = False

    def describe(self) -> str:
        """Per-frame lines and the total."""
        lines = [
            f"{self.recording} frame {frame} (source frame {source}): {count} points changed"
            for frame, source, count in self.changed
            if count
        ]
        total = sum(count for _, _, count in self.changed)
        lines.append(
            f"{self.recording}: {total} points changed in {sum(1 for *_, c in self.changed if c)} of "
            f"{len(self.changed)} frames, from {self.corrections} corrected points"
        )
        if self.written and self.label_set is not None:
            lines.append(f"wrote manual label set {self.label_set.id}; run dustdata build to apply it")
        elif total == 0:
            lines.append("nothing to propagate: nothing written")
        return "\n".join(lines)


@dataclass(frozen=True, slots=True)
class _Sources:
    """Corrected points sorted by (pixel rank, frame): their range and label."""

    pixels: npt.NDArray[np.int64]  # unique pixel keys (ring, column, echo), sorted
    combined: npt.NDArray[np.int64]  # pixel rank << _FRAME_BITS | frame, sorted
    range_mm: npt.NDArray[np.int64]
    labels: npt.NDArray[np.uint8]

    def match(self, pixel: npt.NDArray[np.int64], frame: int) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        """For each pixel, the index of the correction at the nearest frame, and whether there is one."""
        if len(self.pixels) == 0:
            return np.zeros(len(pixel), dtype=np.intp), np.zeros(len(pixel), dtype=bool)
        rank = np.minimum(np.searchsorted(self.pixels, pixel), len(self.pixels) - 1)
        found = self.pixels[rank] == pixel
        key = (rank.astype(np.int64) << _FRAME_BITS) | frame
        after = np.minimum(np.searchsorted(self.combined, key), len(self.combined) - 1)
        before = np.maximum(after - 1, 0)
        best = np.full(len(pixel), -1, dtype=np.intp)
        distance = np.full(len(pixel), np.iinfo(np.int64).max)
        for candidate in (before, after):
            same = (self.combined[candidate] >> _FRAME_BITS) == rank
            gap = np.abs((self.combined[candidate] & ((1 << _FRAME_BITS) - 1)) - frame)
            better = found & same & (gap < distance)
            best = np.where(better, candidate, best)
            distance = np.where(better, gap, distance)
        return np.maximum(best, 0), best >= 0


def propagate_labels(
    build: Path, recording: str, *, frames: str | None = None, tolerance_m: float = DEFAULT_TOLERANCE_M
) -> PropagateReport:
    """Propagate the corrections of ``recording`` onto its frames ``frames`` (all when None).

    Raises:
        ProjectError: the recording is not in the build, not static, or the tolerance is not positive.
    """
    if not tolerance_m > 0:
        raise ProjectError(f"--tolerance-m {tolerance_m}: give a positive distance in metres")
    view = BuildView.open(build)
    view.recordings([recording])
    if view.kinds[recording] != "static":
        raise ProjectError(
            f"{build}: recording {recording} is {view.kinds[recording]}: propagation needs a static sensor "
            "(the same pixel sees the same place only when the sensor does not move)"
        )
    view.check_labels_built(recording)
    targets = view.frame_indices(recording, frames)
    corrected = _corrections(build, recording)
    sources = _collect_sources(view, recording, corrected)
    report = PropagateReport(recording, corrections=len(corrected[0]))
    parts: list[pa.Table] = []
    tolerance_mm = tolerance_m * 1000.0
    for frame in view.frames(recording, targets):
        table = _propagate_frame(frame, sources, tolerance_mm)
        report.changed.append((frame.frame, source_frame(frame), table.num_rows))
        if table.num_rows:
            parts.append(table)
    if parts:
        provenance = {"tolerance_m": tolerance_m, "frames": frames, "corrections": report.corrections}
        report.label_set, report.written = write_label_set(
            build, PROPAGATE_KIND, {recording: pa.concat_tables(parts)}, provenance
        )
    return report


def _corrections(build: Path, recording: str) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8]]:
    """Sorted keys and labels of the recording's corrections (the last file's row for each key)."""
    mapping = store_source_frames(build).get(recording)
    keys_parts, label_parts, flag_parts = [], [], []
    for path in label_files(build, recording):
        if (read_provenance(path) or {}).get("kind") == PROPAGATE_KIND:
            continue  # propagated labels are not corrections: chaining them would drift with the range
        keys, labels = read_label_file(path, mapping, recording=recording)
        names = pq.read_schema(path).names
        if "previous" in names:
            previous = pq.read_table(path, columns=["previous"]).column("previous").to_numpy()
            flags = labels != previous
        else:
            flags = np.ones(len(keys), dtype=bool)
        keys_parts.append(keys)
        label_parts.append(labels)
        flag_parts.append(flags)
    if not keys_parts:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.uint8)
    all_keys: npt.NDArray[np.int64] = np.concatenate(keys_parts)[::-1]
    all_labels: npt.NDArray[np.uint8] = np.concatenate(label_parts)[::-1]
    all_flags: npt.NDArray[np.bool_] = np.concatenate(flag_parts)[::-1]
    unique, last = np.unique(all_keys, return_index=True)
    keep = all_flags[last] & (all_labels[last] != LABEL_UNLABELED)
    return unique[keep], all_labels[last][keep].astype(np.uint8)


def _collect_sources(
    view: BuildView, recording: str, corrected: tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8]]
) -> _Sources:
    """Find the corrected points in the recording's frames: pixel, frame, range, label."""
    keys, labels = corrected
    pixel_parts, frame_parts, range_parts, label_parts = [], [], [], []
    if len(keys):
        for frame in view.frames(recording):
            point_keys = frame_point_keys(frame)
            slot = np.minimum(np.searchsorted(keys, point_keys), len(keys) - 1)
            hit = (keys[slot] == point_keys) & _organized(frame)
            if hit.any():
                pixel_parts.append(_pixels(frame)[hit])
                frame_parts.append(np.full(int(hit.sum()), frame.frame, dtype=np.int64))
                range_parts.append(frame.points["range_mm"][hit].astype(np.int64))
                label_parts.append(labels[slot[hit]])
    if not pixel_parts:
        empty = np.zeros(0, dtype=np.int64)
        return _Sources(empty, empty, empty, np.zeros(0, dtype=np.uint8))
    pixel, frame_index = np.concatenate(pixel_parts), np.concatenate(frame_parts)
    unique = np.unique(pixel)
    combined = (np.searchsorted(unique, pixel).astype(np.int64) << _FRAME_BITS) | frame_index
    order = np.argsort(combined, kind="stable")
    return _Sources(unique, combined[order], np.concatenate(range_parts)[order], np.concatenate(label_parts)[order])


def _organized(frame: Frame) -> npt.NDArray[np.bool_]:
    points = frame.points
    known: npt.NDArray[np.bool_] = (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
    return known


def _pixels(frame: Frame) -> npt.NDArray[np.int64]:
    points = frame.points
    pixel: npt.NDArray[np.int64] = (
        (points["ring"].astype(np.int64) << 24) | (points["column"].astype(np.int64) << 8) | points["echo"]
    )
    return pixel


def _propagate_frame(frame: Frame, sources: _Sources, tolerance_mm: float) -> pa.Table:
    """The label rows propagation changes in one frame (points without a manual label only)."""
    points = frame.points
    if len(sources.pixels) == 0:
        return pa.table({name: pa.array([], type=pa.uint32()) for name in (*LABEL_KEY_COLUMNS, "label", "previous")})
    eligible = (points["label_source"] != SOURCE_MANUAL) & _organized(frame)
    index, found = sources.match(_pixels(frame), frame.frame)
    near = np.abs(points["range_mm"].astype(np.int64) - sources.range_mm[index]) <= tolerance_mm
    label = sources.labels[index]
    changed = eligible & found & near & (label != points["label"])
    count = int(changed.sum())
    key_columns = (
        np.full(count, source_frame(frame), dtype=np.uint32),
        points["ring"][changed],
        points["column"][changed],
        points["echo"][changed],
    )
    return pa.table(
        dict(zip(LABEL_KEY_COLUMNS, key_columns, strict=True))
        | {"label": label[changed].astype(np.uint8), "previous": points["label"][changed].astype(np.uint8)}
    )
