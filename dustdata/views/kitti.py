"""SemanticKITTI layout export: scans and point labels as point-wise LiDAR tools read them.

Layout of the output folder::

    sequences/<NN>/velodyne/<scan:06d>.bin   float32 x y z intensity per point, little-endian
    sequences/<NN>/labels/<scan:06d>.label   uint32 per point: class in the low 16 bits, instance 0
    sequences/<NN>/poses.txt                 3x4 row-major pose of each scan in the first scan's frame
    sequences/<NN>/calib.txt                 P0-P3 and Tr, identity: the points are in the sensor frame
    sequences/<NN>/times.txt                 seconds since the first scan
    classes.yaml                             class map in the semantic-kitti-api style
    sequences.tsv                            sequence -> recording, subset, split, frames

A sequence is a recording, or, when the build has split lists, each run of
consecutive frames of a recording that one split list holds (a recording at
``granularity = "segment"`` gives several; frames in no list form runs of their
own, with an empty split). Every point of a frame is written, in store order, so
scan ``i`` of a sequence is its first frame plus ``i`` and line ``j`` of a scan is
point ``j`` of that frame in the store. Unlabeled points (255) get class 0,
``unlabeled``, which ``learning_map`` sends to the ignored class 0.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.dataset.config import SPLIT_NAMES
from dustdata.dataset.store import iter_frames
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

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.views.build_input import Build, BuiltRecording

KIND = "export kitti"
SEQUENCES_DIR = "sequences"
#: Bump when the bytes of a sequence change for the same inputs.
SCAN_FORMAT = 1
CLASS_MAP = "classes.yaml"
SEQUENCE_TABLE = "sequences.tsv"
#: SemanticKITTI class ids: 0 is unlabeled (ignored in training), as in SemanticKITTI itself.
KITTI_CLASSES = {0: "unlabeled", 1: "nondust", 2: "dust"}
#: Display colours, blue-green-red as semantic-kitti-api expects.
KITTI_COLORS_BGR = {0: (0, 0, 0), 1: (180, 180, 180), 2: (0, 140, 255)}
#: Store label -> SemanticKITTI class id.
KITTI_CLASS_OF_LABEL = {LABEL_UNLABELED: 0, LABEL_NONDUST: 1, LABEL_DUST: 2}
#: Our split names as SemanticKITTI's class map calls them.
KITTI_SPLIT_NAMES = {"train": "train", "val": "valid", "test": "test"}


def _label_table() -> npt.NDArray[np.uint32]:
    table = np.zeros(256, dtype=np.uint32)
    for label, kitti_class in KITTI_CLASS_OF_LABEL.items():
        table[label] = kitti_class
    table.setflags(write=False)
    return table


_LABEL_TABLE = _label_table()


@dataclass(frozen=True, slots=True)
class Sequence:
    """A run of consecutive frames of one recording: frames ``start`` to ``stop - 1`` (positions)."""

    number: int
    recording: str
    subset: str
    split: str
    start: int
    stop: int
    first_frame: int
    first_source_frame: int

    @property
    def folder(self) -> str:
        """The sequence's folder name (two digits, more when needed)."""
        return f"{self.number:02d}"


@dataclass(frozen=True, slots=True)
class KittiSummary:
    """What :func:`write_kitti` wrote."""

    out: Path
    sequences: tuple[Sequence, ...]
    points: int
    class_points: dict[int, int]
    seconds: float

    def __str__(self) -> str:
        """What the build's summary prints for this export (``[exports]``)."""
        return self.describe()

    def describe(self) -> str:
        """A few lines for the terminal."""
        scans = sum(sequence.stop - sequence.start for sequence in self.sequences)
        rate = self.points / self.seconds / 1e6 if self.seconds > 0 else 0.0
        classes = ", ".join(f"{self.class_points.get(key, 0):,} {name}" for key, name in KITTI_CLASSES.items())
        return (
            f"{self.out}: SemanticKITTI layout: {len(self.sequences)} sequences, {scans} scans, {self.points:,} points "
            f"({classes}), in {self.seconds:.1f} s ({rate:.1f} M points/s)"
        )


def write_kitti(build: Path, out: Path) -> KittiSummary:
    """Export the build at ``build`` into ``out`` in the SemanticKITTI layout, frame by frame.

    ``out`` is replaced as a whole when the export is complete (see
    :func:`dustdata.files.replace_folder`); until then the previous export stays.

    Raises:
        StoreError: ``build`` is no build or holds no point clouds, or its split lists are invalid.
        OutputError: ``out`` is not an export of this kind.
    """
    started = time.monotonic()
    class_points = dict.fromkeys(KITTI_CLASSES, 0)
    with open_build(build) as built:
        sequences = plan_sequences(built)
        previous = previous_state(out)
        fingerprints = recording_fingerprints(built.path)
        state: dict[str, Any] = {}
        with replace_folder(out, KIND, [SEQUENCES_DIR, CLASS_MAP, SEQUENCE_TABLE, STATE_FILE]) as folder:
            for recording in built.recordings:
                runs = [sequence for sequence in sequences if sequence.recording == recording.name]
                key = content_key(
                    {
                        "format": SCAN_FORMAT,
                        "fingerprint": fingerprints.get(recording.name, ""),
                        "runs": [dataclasses.astuple(run) for run in runs],
                    }
                )
                counts = _reused(out, folder, runs, previous.get(recording.name), key)
                if counts is None:
                    counts = dict.fromkeys(KITTI_CLASSES, 0)
                    _write_recording(folder / SEQUENCES_DIR, built.path, recording, runs, counts)
                for class_id, count in counts.items():
                    class_points[class_id] += count
                state[recording.name] = {"key": key, "classes": {str(k): v for k, v in counts.items()}}
            write_state(folder, state)
            (folder / CLASS_MAP).write_text(class_map_yaml(sequences, class_points), encoding="utf-8")
            (folder / SEQUENCE_TABLE).write_text(_sequence_table(sequences), encoding="utf-8")
    return KittiSummary(out, tuple(sequences), sum(class_points.values()), class_points, time.monotonic() - started)


def _reused(previous_export: Path, folder: Path, runs: list[Sequence], old: object, key: str) -> dict[int, int] | None:
    """Link a recording's unchanged sequences from the previous export; its class counts, or None."""
    if not (isinstance(old, dict) and old.get("key") == key and runs):
        return None
    try:
        counts = {int(class_id): int(count) for class_id, count in old["classes"].items()}
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    pairs = [(previous_export / SEQUENCES_DIR / run.folder, folder / SEQUENCES_DIR / run.folder) for run in runs]
    return counts if link_trees(pairs) else None


def plan_sequences(build: Build) -> list[Sequence]:
    """The sequences of the build, numbered from 0 in build order (subset, recording, frame)."""
    splits = frame_splits(build, required=False)
    sequences: list[Sequence] = []
    for recording in build.recordings:
        count = len(recording.frames)
        if not count:
            continue
        split = np.full(count, NO_SPLIT, dtype=np.int8) if splits is None else splits[recording.name]
        bounds = [0, *(np.flatnonzero(np.diff(split)) + 1).tolist(), count]
        for start, stop in itertools.pairwise(bounds):
            index = int(split[start])
            sequences.append(
                Sequence(
                    number=len(sequences),
                    recording=recording.name,
                    subset=recording.subset,
                    split="" if index == NO_SPLIT else SPLIT_NAMES[index],
                    start=start,
                    stop=stop,
                    first_frame=int(recording.frames[start]),
                    first_source_frame=int(recording.source_frames[start]),
                )
            )
    return sequences


def _write_recording(
    root: Path, store: Path, recording: BuiltRecording, runs: list[Sequence], class_points: dict[int, int]
) -> None:
    """Stream one recording's frames into the scans of its sequences."""
    if not runs:
        return
    by_position = {position: run for run in runs for position in range(run.start, run.stop)}
    for run in runs:
        folder = root / run.folder
        (folder / "velodyne").mkdir(parents=True)
        (folder / "labels").mkdir()
        frames = slice(run.start, run.stop)
        (folder / "poses.txt").write_text(poses_text(recording.poses[frames]), encoding="utf-8")
        (folder / "times.txt").write_text(_times_text(recording.t_start_ns[frames]), encoding="utf-8")
        (folder / "calib.txt").write_text(_calib_text(), encoding="utf-8")
    for position, frame in enumerate(iter_frames(store, recording.name)):
        run = by_position[position]
        scan = f"{position - run.start:06d}"
        classes = _write_scan(root / run.folder, scan, frame)
        for key, count in zip(*np.unique(classes, return_counts=True), strict=True):
            class_points[int(key)] += int(count)


def _write_scan(folder: Path, scan: str, frame: Frame) -> npt.NDArray[np.uint32]:
    """Write one frame's scan and label files; return its class ids."""
    points = frame.points
    cloud = np.empty((frame.n_points, 4), dtype="<f4")
    for index, column in enumerate(("x", "y", "z", "intensity")):
        cloud[:, index] = points[column]
    classes: npt.NDArray[np.uint32] = _LABEL_TABLE[points["label"]]
    (folder / "velodyne" / f"{scan}.bin").write_bytes(cloud.tobytes())
    (folder / "labels" / f"{scan}.label").write_bytes(classes.astype("<u4").tobytes())
    return classes


def _number(value: float) -> str:
    """A matrix entry as KITTI writes them (scientific), never ``-0``."""
    return f"{float(value) + 0.0:.12e}"


def poses_text(poses: npt.NDArray[np.float64]) -> str:
    """``poses.txt``: each pose in the first one's frame, its top three rows, row-major, one line per scan."""
    first = poses[0]
    rotation, translation = first[:3, :3], first[:3, 3]
    inverse = np.eye(4)
    inverse[:3, :3] = rotation.T
    inverse[:3, 3] = -rotation.T @ translation
    relative = inverse @ poses
    return "".join(" ".join(_number(value) for value in pose[:3].reshape(12)) + "\n" for pose in relative)


def _times_text(t_start_ns: npt.NDArray[np.int64]) -> str:
    """``times.txt``: seconds since the first scan, exact to the nanosecond."""
    deltas = (t_start_ns - t_start_ns[0]).tolist()
    return "".join(f"{'-' if delta < 0 else ''}{abs(delta) // 10**9}.{abs(delta) % 10**9:09d}\n" for delta in deltas)


def _calib_text() -> str:
    """``calib.txt``: no camera, so projections and the lidar-to-camera transform are identity."""
    identity = " ".join(_number(value) for value in np.eye(4)[:3].reshape(12))
    return "".join(f"{name}: {identity}\n" for name in ("P0", "P1", "P2", "P3", "Tr"))


def class_map_yaml(sequences: list[Sequence], class_points: dict[int, int]) -> str:
    """The class map in the semantic-kitti-api style, written by hand so that its bytes are fixed."""
    total = sum(class_points.values())
    lines = [
        "# dustdata: SemanticKITTI class map (semantic-kitti-api style).",
        "# labels/*.label hold these ids in the low 16 bits; the store's 255 (unlabeled) is 0.",
        "labels:",
        *(f'  {key}: "{name}"' for key, name in KITTI_CLASSES.items()),
        "color_map: # bgr",
        *(f"  {key}: [{blue}, {green}, {red}]" for key, (blue, green, red) in KITTI_COLORS_BGR.items()),
        "content: # share of the exported points",
        *(f"  {key}: {class_points.get(key, 0) / total if total else 0.0:.9f}" for key in KITTI_CLASSES),
        "learning_map: # unlabeled is ignored in training",
        *(f"  {key}: {key}" for key in KITTI_CLASSES),
        "learning_map_inv: # inverse of learning_map",
        *(f"  {key}: {key}" for key in KITTI_CLASSES),
        "learning_ignore:",
        *(f"  {key}: {'True' if key == 0 else 'False'}" for key in KITTI_CLASSES),
        "split: # sequence numbers, from the build's split lists (empty without them)",
    ]
    for split, kitti_name in KITTI_SPLIT_NAMES.items():
        numbers = ", ".join(str(sequence.number) for sequence in sequences if sequence.split == split)
        lines.append(f"  {kitti_name}: [{numbers}]")
    return "\n".join(lines) + "\n"


def _sequence_table(sequences: list[Sequence]) -> str:
    header = "sequence\trecording\tsubset\tsplit\tscans\tfirst_frame\tfirst_source_frame\n"
    rows = [
        f"{sequence.folder}\t{sequence.recording}\t{sequence.subset}\t{sequence.split}\t"
        f"{sequence.stop - sequence.start}\t{sequence.first_frame}\t{sequence.first_source_frame}\n"
        for sequence in sequences
    ]
    return header + "".join(rows)
