"""S3DIS export: a build as the Stanford indoor dataset's text layout, for S3DIS training code.

Layout of the output folder::

    Area_<k>/Area_<k>_alignmentAngle.txt       "<room> 0" per room
    Area_<k>/<room>/<room>.txt                 every exported point of the room: x y z r g b
    Area_<k>/<room>/Annotations/nondust_1.txt  its nondust points
    Area_<k>/<room>/Annotations/dust_1.txt     its dust points
    meta/class_names.txt                       nondust, dust (label order)
    meta/anno_paths.txt                        Area_<k>/<room>/Annotations per room
    meta/areas.tsv, meta/rooms.tsv             what each area and room holds
    meta/intensity_scale.json                  how r = g = b was made from intensity

One room per frame. ``areas="subset"``: Area_<k> is the k-th subset in config order,
rooms ``<recording>_<frame:05d>``. ``areas="split"``: Area_1, 2, 3 are the train, val
and test lists of ``splits/``, rooms ``<subset>_<recording>_<frame:05d>``. The
loaders (yanx27's PointNet++, Pointcept) take a point's class from its annotation
file's name up to the first ``_`` and read each file with ``numpy.loadtxt`` as six
columns, so class names have no ``_``, every line has six fields, and a class file is
written only with at least two points (``loadtxt`` returns a lone line as one row of
a 1-D array, which both loaders fail on). Unlabeled points (255) belong to neither
class file and are left out, as are such lone points; the summary counts both.
Pointcept reads ``Area_1`` to ``Area_6``: missing ones get an empty alignment file.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow.parquet as pq

from dustdata.dataset.config import SPLIT_NAMES
from dustdata.dataset.store import PART_NAME, POINTS_DIR, iter_frames
from dustdata.errors import InvalidNameError
from dustdata.files import replace_folder
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED
from dustdata.views.build_input import NO_SPLIT, frame_splits, open_build
from dustdata.views.reuse import (
    STATE_FILE,
    content_key,
    link_trees,
    previous_state,
    recording_fingerprints,
    write_state,
)
from dustdata.views.text import xyz_gray_lines

if TYPE_CHECKING:
    from collections.abc import Iterable
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.views.build_input import Build, BuiltRecording

KIND = "export s3dis"
META_DIR = "meta"
AREA_MODES = ("subset", "split")
#: Class names in label order (label 0 nondust, 1 dust); no ``_``: loaders split the file name there.
CLASS_NAMES = {LABEL_NONDUST: "nondust", LABEL_DUST: "dust"}
#: Decimals of the coordinates (millimetres, as S3DIS itself and the store's range_mm).
DECIMALS = 3
#: Intensity at this quantile of the whole build becomes gray level 255.
GRAY_QUANTILE = 0.99
#: Pointcept's preprocessing reads Area_1 .. Area_6 and stops at a missing alignment file.
POINTCEPT_AREAS = 6
#: Fewest points a class file needs: ``numpy.loadtxt`` of one line gives a 1-D array.
MIN_CLASS_POINTS = 2
_AREA = re.compile(r"^Area_[1-9][0-9]*$")
#: Bump when the bytes of a room change for the same inputs.
ROOM_FORMAT = 1


@dataclass(frozen=True, slots=True)
class IntensityScale:
    """Gray level from intensity: linear, ``high`` (the build's intensity quantile) and above is 255."""

    high: float
    quantile: float

    def gray(self, intensity: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
        """The gray level of each point (negative and NaN intensities are 0)."""
        clipped = np.minimum(np.where(intensity > 0, intensity, 0).astype(np.float64), self.high)
        return np.rint(clipped * (255.0 / self.high)).astype(np.uint8)

    def to_json(self) -> dict[str, Any]:
        """What ``meta/intensity_scale.json`` holds."""
        return {
            "r = g = b": "round(255 * min(max(intensity, 0), high) / high), round half to even",
            "high": self.high,
            "quantile": self.quantile,
            "of": "the intensity of every point of the build",
        }


@dataclass(frozen=True, slots=True)
class Room:
    """One exported frame."""

    area: int
    name: str
    subset: str
    recording: str
    frame: int
    source_frame: int
    points: int
    dust: int


@dataclass(frozen=True, slots=True)
class S3disSummary:
    """What :func:`write_s3dis` wrote and what it left out."""

    out: Path
    areas: str
    area_labels: tuple[str, ...]
    rooms: tuple[Room, ...]
    unlabeled: int
    lone: int
    skipped_frames: int
    scale: IntensityScale
    seconds: float

    @property
    def points(self) -> int:
        """Points written (each once, in its room file and its class file)."""
        return sum(room.points for room in self.rooms)

    def __str__(self) -> str:
        """What the build's summary prints for this export (``[exports]``)."""
        return self.describe()

    def describe(self) -> str:
        """A few lines for the terminal."""
        dust = sum(room.dust for room in self.rooms)
        share = 100.0 * dust / self.points if self.points else 0.0
        rate = self.points / self.seconds / 1e6 if self.seconds > 0 else 0.0
        areas = ", ".join(f"Area_{index} = {label}" for index, label in enumerate(self.area_labels, start=1))
        lines = [
            f"{self.out}: S3DIS by {self.areas}: {areas}",
            (
                f"  {len(self.rooms)} rooms, {self.points:,} points ({share:.2f}% dust), gray 255 at intensity "
                f"{self.scale.high:g}, in {self.seconds:.1f} s ({rate:.1f} M points/s)"
            ),
        ]
        left_out = [
            (self.unlabeled, "unlabeled points"),
            (self.lone, "points alone in their class in a frame"),
            (self.skipped_frames, "frames with nothing to write"),
        ]
        if any(count for count, _ in left_out):
            lines.append("  left out: " + ", ".join(f"{count:,} {what}" for count, what in left_out if count))
        lines.extend(self._warnings())
        return "\n".join(lines)

    def _warnings(self) -> list[str]:
        warnings = []
        if len(self.area_labels) >= 10:
            warnings.append(
                "  note: yanx27's loader finds test rooms by the text Area_<k>: Area_1 also matches Area_1x"
            )
        lone_rooms = [
            f"Area_{index}"
            for index in range(1, len(self.area_labels) + 1)
            if sum(room.area == index for room in self.rooms) == 1
        ]
        if lone_rooms:
            warnings.append(f"  note: {', '.join(lone_rooms)} hold one room; Pointcept's reader needs two per area")
        return warnings


def _owned(name: str) -> bool:
    """What an S3DIS export holds: ``meta/``, one ``Area_<k>`` folder per area, its state."""
    return name in {META_DIR, STATE_FILE} or _AREA.match(name) is not None


def _room_key(fingerprint: str, plan: _RecordingPlan, areas: str, scale: IntensityScale) -> str:
    """What a recording's rooms' bytes depend on: its build, where its frames go, the gray scale."""
    plan_document = [plan.areas.tolist(), plan.rooms]
    return content_key(
        {
            "format": ROOM_FORMAT,
            "fingerprint": fingerprint,
            "areas": areas,
            "plan": plan_document,
            "scale": scale.to_json(),
        }
    )


def write_s3dis(build: Path, out: Path, *, areas: str = "subset") -> S3disSummary:
    """Export the build at ``build`` into ``out`` in the S3DIS layout, frame by frame.

    ``out`` is replaced as a whole when the export is complete (see
    :func:`dustdata.files.replace_folder`); until then the previous export stays.

    Raises:
        StoreError: ``build`` is no build or holds no point clouds; ``areas="split"``
            and the build has no (valid) split lists.
        InvalidNameError: a room name would contain ``Area_``, which the loaders test for.
        OutputError: ``out`` is not an export of this kind.
    """
    if areas not in AREA_MODES:
        raise ValueError(f"areas must be one of {AREA_MODES}, got {areas!r}")
    started = time.monotonic()
    with open_build(build) as built:
        plan = _plan(built, areas)
        labels = built.subsets if areas == "subset" else SPLIT_NAMES
        scale = intensity_scale(built)
        previous = previous_state(out)
        fingerprints = recording_fingerprints(built.path)
        state: dict[str, Any] = {}
        with replace_folder(out, KIND, _owned) as folder:
            writer = _RoomWriter(folder, scale)
            for recording in built.recordings:
                key = _room_key(fingerprints.get(recording.name, ""), plan[recording.name], areas, scale)
                old = previous.get(recording.name)
                before = writer.mark()
                if not (isinstance(old, dict) and old.get("key") == key and writer.reuse(out, old)):
                    writer.write_recording(built.path, recording, plan[recording.name])
                state[recording.name] = {"key": key, **writer.since(before)}
            write_state(folder, state)
            rooms = tuple(sorted(writer.rooms, key=lambda room: (room.area, room.subset, room.recording, room.frame)))
            _write_meta(folder, areas, labels, rooms, scale)
    return S3disSummary(
        out=out,
        areas=areas,
        area_labels=tuple(labels),
        rooms=rooms,
        unlabeled=writer.unlabeled,
        lone=writer.lone,
        skipped_frames=writer.skipped,
        scale=scale,
        seconds=time.monotonic() - started,
    )


@dataclass(frozen=True, slots=True)
class _RecordingPlan:
    """Per frame of a recording: its area (0 = not exported) and room name."""

    areas: npt.NDArray[np.int64]
    rooms: list[str]


def _plan(build: Build, areas: str) -> dict[str, _RecordingPlan]:
    """Where every frame goes: its subset's area, or its split's (frames in no split list stay out)."""
    splits = frame_splits(build, required=True) if areas == "split" else None
    subset_area = {subset: index for index, subset in enumerate(build.subsets, start=1)}
    plans = {}
    for recording in build.recordings:
        if splits is None:
            area = np.full(len(recording.frames), subset_area[recording.subset], dtype=np.int64)
            prefix = ""
        else:
            split = splits[recording.name].astype(np.int64)
            area = np.where(split == NO_SPLIT, 0, split + 1)
            prefix = f"{recording.subset}_"
        rooms = [f"{prefix}{recording.name}_{frame:05d}" for frame in recording.frames.tolist()]
        if rooms and "Area_" in rooms[0]:  # the same for every room of the recording
            what = "subset and recording" if prefix else "recording"
            msg = (
                f"{build.path}: room {rooms[0]!r}: the {what} name contains 'Area_', which the S3DIS loaders "
                "match to find test rooms; rename it"
            )
            raise InvalidNameError(msg)
        plans[recording.name] = _RecordingPlan(area, rooms)
    return plans


def intensity_scale(build: Build, quantile: float = GRAY_QUANTILE) -> IntensityScale:
    """The intensity at ``quantile`` of every point of the build, to 0.8% (a log histogram).

    One pass over the intensity column: the top 16 bits of a non-negative float32
    (exponent and 7 mantissa bits) grow with its value, so they bin it on a log scale.
    """
    counts = np.zeros(1 << 16, dtype=np.int64)
    for recording in build.recordings:
        part = build.path / POINTS_DIR / f"recording={recording.name}" / PART_NAME
        if not len(recording.frames) or not part.is_file():
            continue  # iter_frames names a missing part file when the recording is written
        for batch in pq.ParquetFile(part).iter_batches(columns=["intensity"]):
            values = batch.column(0).to_numpy()
            positive = np.where(values > 0, values, 0).astype(np.float32)
            counts += np.bincount(positive.view(np.uint32) >> 16, minlength=1 << 16)
    total = int(counts.sum())
    cumulative = np.cumsum(counts)
    wanted = int(np.searchsorted(cumulative, quantile * total)) if total else 0
    if wanted == 0:  # at least as many zeros as the quantile: scale to the largest value instead
        wanted = int(np.flatnonzero(counts)[-1]) if total else 0
    high = float(np.array([(wanted + 1) << 16], dtype=np.uint32).view(np.float32)[0]) if wanted else 1.0
    return IntensityScale(high=high if np.isfinite(high) else 1.0, quantile=quantile)


class _RoomWriter:
    """Writes rooms into the export folder (or links unchanged ones) and counts what it leaves out."""

    def __init__(self, folder: Path, scale: IntensityScale) -> None:
        self.folder = folder
        self.scale = scale
        self.rooms: list[Room] = []
        self.unlabeled = 0
        self.lone = 0
        self.skipped = 0

    def mark(self) -> tuple[int, int, int, int]:
        """Where the counts stand, to tell what one recording added."""
        return len(self.rooms), self.unlabeled, self.lone, self.skipped

    def since(self, mark: tuple[int, int, int, int]) -> dict[str, Any]:
        """What was written since ``mark``: the rooms (as state) and the counts."""
        rooms, unlabeled, lone, skipped = mark
        return {
            "rooms": [dataclasses.astuple(room) for room in self.rooms[rooms:]],
            "unlabeled": self.unlabeled - unlabeled,
            "lone": self.lone - lone,
            "skipped": self.skipped - skipped,
        }

    def reuse(self, previous_export: Path, old: dict[str, Any]) -> bool:
        """Hard-link a recording's unchanged rooms from the previous export; False (nothing left) if one fails."""
        try:
            rooms = [Room(*values) for values in old["rooms"]]
            counts = (int(old["unlabeled"]), int(old["lone"]), int(old["skipped"]))
        except (KeyError, TypeError, ValueError):
            return False
        pairs = [
            (previous_export / f"Area_{room.area}" / room.name, self.folder / f"Area_{room.area}" / room.name)
            for room in rooms
        ]
        if not link_trees(pairs):
            return False
        self.rooms.extend(rooms)
        self.unlabeled += counts[0]
        self.lone += counts[1]
        self.skipped += counts[2]
        return True

    def write_recording(self, store: Path, recording: BuiltRecording, plan: _RecordingPlan) -> None:
        """Stream the recording's exported frames into their rooms (nothing read when none is exported)."""
        if not plan.areas.any():
            return
        for position, frame in enumerate(iter_frames(store, recording.name)):
            area = int(plan.areas[position])
            if area:
                self._write_room(area, plan.rooms[position], recording, int(recording.source_frames[position]), frame)

    def _write_room(self, area: int, name: str, recording: BuiltRecording, source_frame: int, frame: Frame) -> None:
        points = frame.points
        label = points["label"]
        self.unlabeled += int(np.count_nonzero(label == LABEL_UNLABELED))
        gray = self.scale.gray(points["intensity"])
        texts: dict[str, bytes] = {}
        counts: dict[int, int] = {}
        for value, class_name in CLASS_NAMES.items():
            chosen = np.flatnonzero(label == value)
            if len(chosen) < MIN_CLASS_POINTS:
                self.lone += len(chosen)
                continue
            x, y, z = (points[axis][chosen] for axis in ("x", "y", "z"))
            texts[class_name] = xyz_gray_lines(x, y, z, gray[chosen], DECIMALS)
            counts[value] = len(chosen)
        if not texts:
            self.skipped += 1
            return
        room = self.folder / f"Area_{area}" / name
        (room / "Annotations").mkdir(parents=True)
        for class_name, text in texts.items():
            (room / "Annotations" / f"{class_name}_1.txt").write_bytes(text)
        (room / f"{name}.txt").write_bytes(b"".join(texts.values()))
        dust = counts.get(LABEL_DUST, 0)
        self.rooms.append(
            Room(area, name, recording.subset, recording.name, frame.frame, source_frame, sum(counts.values()), dust)
        )


def _write_meta(
    folder: Path, areas: str, labels: Iterable[str], rooms: tuple[Room, ...], scale: IntensityScale
) -> None:
    """The files the loaders read beside the rooms, and the tables that say what is where."""
    labels = list(labels)
    for area in range(1, max(len(labels), POINTCEPT_AREAS) + 1):
        lines = "".join(f"{room.name} 0\n" for room in rooms if room.area == area)
        (folder / f"Area_{area}").mkdir(exist_ok=True)
        (folder / f"Area_{area}" / f"Area_{area}_alignmentAngle.txt").write_text(lines, encoding="utf-8")
    meta = folder / META_DIR
    meta.mkdir()
    (meta / "class_names.txt").write_text("".join(f"{name}\n" for name in CLASS_NAMES.values()), encoding="utf-8")
    anno = "".join(f"Area_{room.area}/{room.name}/Annotations\n" for room in rooms)
    (meta / "anno_paths.txt").write_text(anno, encoding="utf-8")
    area_rows = [f"Area_{index}\t{label}\n" for index, label in enumerate(labels, start=1)]
    (meta / "areas.tsv").write_text(f"area\t{areas}\n" + "".join(area_rows), encoding="utf-8")
    header = "area\troom\tsubset\trecording\tframe\tsource_frame\tpoints\tdust\n"
    room_rows = [
        f"Area_{room.area}\t{room.name}\t{room.subset}\t{room.recording}\t{room.frame}\t{room.source_frame}\t"
        f"{room.points}\t{room.dust}\n"
        for room in rooms
    ]
    (meta / "rooms.tsv").write_text(header + "".join(room_rows), encoding="utf-8")
    document = json.dumps(scale.to_json(), indent=2, sort_keys=True) + "\n"
    (meta / "intensity_scale.json").write_text(document, encoding="utf-8")
