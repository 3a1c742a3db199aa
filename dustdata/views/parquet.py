"""Parquet for training: a build's splits in the Hugging Face layout, one row per point cloud.

Layout of the export folder::

    data/train-00000-of-00003.parquet ...     one file per recording and split (or more, for long ones)
    data/validation-*.parquet, data/test-*.parquet
    README.md                                 dataset card: the splits' file patterns, licence
    .export-state.json                        what each file holds, for incremental rewrites

``datasets.load_dataset("parquet", data_dir=DIR)`` finds the three splits by the file
names. A row is one point cloud: the frame's keys and pose as scalars, every point column
as a list (``x``, ``y``, ``z``, ``intensity``, ..., ``label``), so that one row is one
training sample and a loader turns it into arrays without grouping points. Each row is its
own row group, so a reader fetches one point cloud by reading one row group. zstd.

A file holds point clouds of one recording in one split (in frame order), at most
``shard_points`` points; its name is its place in the split, its content depends only on
the recording's build (manifest fingerprint) and the frames listed. A file whose content
would not change is kept (renamed if its place moved), so a rebuild rewrites only the
recordings whose labels or split changed. See ``docs/formats.md``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.config import SPLIT_NAMES, canonical_json
from dustdata.dataset.integrity import changed_since
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.splits import read_assignment
from dustdata.dataset.store import PART_NAME, POINTS_DIR, iter_frames, read_frames
from dustdata.errors import StoreError
from dustdata.files import atomic_path, claim_folder, temporary_sibling
from dustdata.frame import OPTIONAL_POINT_COLUMNS

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence

    from dustdata.frame import Frame

DATA_DIR = "data"
STATE_FILE = ".export-state.json"
CARD_FILE = "README.md"
EXPORT_FORMAT = "dustdata-parquet/1"
#: Hugging Face split names, in our split order (train, val, test).
HF_SPLITS = dict(zip(SPLIT_NAMES, ("train", "validation", "test"), strict=True))
#: Points per data file at most (a file always holds at least one point cloud).
SHARD_POINTS = 1 << 24
ZSTD_LEVEL = 1
#: Recordings written at once at most.
MAX_THREADS = 4
#: How long the state's time may wait for the clock to pass the data files' change times.
SETTLE_SECONDS = 0.1
_SHARD_NAME = re.compile(r"^(train|validation|test)-[0-9]{5}-of-[0-9]{5}\.parquet$")

_POINT_TYPES: dict[str, pa.DataType] = {
    "x": pa.float32(),
    "y": pa.float32(),
    "z": pa.float32(),
    "intensity": pa.float32(),
    "reflectivity": pa.uint16(),
    "ambient": pa.uint16(),
    "range_mm": pa.uint32(),
    "echo": pa.uint8(),
    "ring": pa.uint16(),
    "column": pa.uint16(),
    "label": pa.uint8(),
    "label_source": pa.uint8(),
}
_KEY_FIELDS: list[pa.Field[Any]] = [
    pa.field("recording", pa.string(), nullable=False),
    pa.field("subset", pa.string(), nullable=False),
    pa.field("frame", pa.uint32(), nullable=False),
    pa.field("source_frame", pa.uint32(), nullable=False),
    pa.field("t_start_ns", pa.int64(), nullable=False),
    pa.field("pose", pa.list_(pa.float64(), 16), nullable=False),
    pa.field("n_points", pa.uint32(), nullable=False),
]
_LIST_FIELDS: list[pa.Field[Any]] = [
    pa.field(name, pa.list_(kind), nullable=False) for name, kind in _POINT_TYPES.items()
]
#: One row per point cloud: its keys and pose, then one list per point column.
ROW_SCHEMA = pa.schema([*_KEY_FIELDS, *_LIST_FIELDS])
#: Optional store columns an export carries when every recording has them: the temporal features
#: (``temporal = true``), which the paper's temporal models take as inputs.
CARRIED_PREFIX = "prev_"


def row_schema(carried: Sequence[str] = ()) -> pa.Schema:
    """The row schema with the optional columns ``carried`` appended as float32 lists."""
    return pa.schema([*ROW_SCHEMA, *(pa.field(name, pa.list_(pa.float32()), nullable=False) for name in carried)])


def carried_columns(build: Path) -> tuple[str, ...]:
    """The temporal columns every recording's point file holds, in the store's column order."""
    parts = sorted((build / POINTS_DIR).glob(f"recording=*/{PART_NAME}"))
    if not parts:
        return ()
    common = set.intersection(*(set(pq.read_schema(part).names) for part in parts))
    return tuple(name for name in OPTIONAL_POINT_COLUMNS if name.startswith(CARRIED_PREFIX) and name in common)


@dataclass(frozen=True, slots=True)
class Shard:
    """One data file to be: which frames of which recording, and the key of its content."""

    split: str
    recording: str
    subset: str
    frames: tuple[int, ...]
    points: int
    key: str
    name: str = ""


@dataclass(frozen=True, slots=True)
class ExportSummary:
    """What :func:`write_parquet` did; ``str()`` is its one-line summary."""

    out: Path
    files: int
    written: int
    point_clouds: dict[str, int]
    points: int

    def __str__(self) -> str:
        clouds = ", ".join(f"{HF_SPLITS[name]} {count}" for name, count in self.point_clouds.items())
        return (
            f"{self.out}: {self.files} files ({self.written} written, {self.files - self.written} unchanged), "
            f"point clouds {clouds}, {self.points:,} points"
        )


def write_parquet(
    build: Path, out: Path, *, shard_points: int = SHARD_POINTS, threads: int | None = None
) -> ExportSummary:
    """Export ``build``'s split point clouds into ``out`` (created, or an earlier export updated).

    Recordings are written ``threads`` at a time (default: the usable cores, at most 4):
    compression runs outside the GIL, and each file is written by one thread, so the bytes
    do not depend on it.

    Raises:
        OutputError: ``out`` is not an export folder of ours.
        SplitError: the build has no split lists, or they are wrong.
        StoreError: the build cannot be read.
    """
    build, out = Path(build), Path(out)
    carried = carried_columns(build)
    shards = _plan(build, shard_points, carried)
    claim_folder(out, "export parquet")
    data = out / DATA_DIR
    data.mkdir(exist_ok=True)
    for leftover in sorted([*out.glob(".*.tmp-*"), *data.glob(".*.tmp-*")]):
        leftover.unlink(missing_ok=True)
    kept = _reusable(out)
    staged: dict[str, Path] = {}
    for shard in shards:
        old = kept.pop(shard.key, None)
        if old is not None:
            staged[shard.name] = old if old.name == shard.name else _move_aside(old)
    pending = [shard for shard in shards if shard.name not in staged]
    staged.update(_write_pending(build, data, pending, threads, carried))
    for name, path in staged.items():
        if path != data / name:
            path.replace(data / name)
    for path in sorted(data.iterdir()):
        if _SHARD_NAME.match(path.name) and path.name not in staged:
            path.unlink()
    _write_state(out, shards)
    _write_card(out, build, shards)
    counts = {split: sum(len(shard.frames) for shard in shards if shard.split == split) for split in SPLIT_NAMES}
    return ExportSummary(out, len(shards), len(pending), counts, sum(shard.points for shard in shards))


def _plan(build: Path, shard_points: int, carried: Sequence[str]) -> list[Shard]:
    """Every data file of the export, named by its place in its split."""
    assignment = read_assignment(build)
    try:
        manifest = json.loads((build / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise StoreError(f"{build / MANIFEST_FILE}: cannot read the build's manifest ({error})") from error
    entries = {entry["name"]: entry for entry in manifest["recordings"]}
    table = read_frames(build).select(["recording", "frame", "n_points"])
    points = {
        (name, frame): count
        for name, frame, count in zip(*(table.column(column).to_pylist() for column in table.column_names), strict=True)
    }
    shards: list[Shard] = []
    for split in SPLIT_NAMES:
        in_split: list[Shard] = []
        for recording, frames in assignment[split].items():
            entry = entries[recording]
            for chunk in _chunks(
                [int(frame) for frame in frames], [points[recording, int(f)] for f in frames], shard_points
            ):
                key = _content_key(recording, entry["subset"], entry["fingerprint"], chunk, carried)
                total = sum(points[recording, frame] for frame in chunk)
                in_split.append(Shard(split, recording, entry["subset"], tuple(chunk), total, key))
        count = len(in_split)
        shards.extend(
            Shard(**{**_fields(shard), "name": f"{HF_SPLITS[split]}-{position:05d}-of-{count:05d}.parquet"})
            for position, shard in enumerate(in_split)
        )
    return shards


def _fields(shard: Shard) -> dict[str, Any]:
    return {name: getattr(shard, name) for name in Shard.__slots__}


def _chunks(frames: list[int], points: list[int], limit: int) -> Iterator[list[int]]:
    """Frames in order, cut where a chunk would pass ``limit`` points (at least one frame each)."""
    chunk: list[int] = []
    total = 0
    for frame, count in zip(frames, points, strict=True):
        if chunk and total + count > limit:
            yield chunk
            chunk, total = [], 0
        chunk.append(frame)
        total += count
    if chunk:
        yield chunk


def _content_key(recording: str, subset: str, fingerprint: str, frames: list[int], carried: Sequence[str]) -> str:
    """What a data file's bytes depend on: format, the recording's build, the frames it holds."""
    document = {
        "format": EXPORT_FORMAT,
        "schema": row_schema(carried).to_string(),
        "zstd": ZSTD_LEVEL,
        "recording": recording,
        "subset": subset,
        "fingerprint": fingerprint,
        "frames": frames,
    }
    return hashlib.sha256(canonical_json(document).encode()).hexdigest()


def _reusable(out: Path) -> dict[str, Path]:
    """Data files of an earlier export still as written (size, unchanged since): content key -> file."""
    state_path = out / STATE_FILE
    try:
        state = json.loads(state_path.read_text(encoding="utf-8"))
        files = state["files"] if state.get("format") == EXPORT_FORMAT else {}
        written_ns = state_path.stat().st_mtime_ns
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}
    found = {}
    for name, record in sorted(files.items()):
        path = out / DATA_DIR / name
        if path.is_file() and path.stat().st_size == record["bytes"] and not changed_since(path, written_ns):
            found[record["key"]] = path
    return found


def _move_aside(path: Path) -> Path:
    """Rename a kept file to a temporary name (its final name may still be another file's)."""
    aside = temporary_sibling(path)
    path.rename(aside)
    return aside


def _write_pending(
    build: Path, data: Path, pending: list[Shard], threads: int | None, carried: Sequence[str]
) -> dict[str, Path]:
    """Write every pending data file under a temporary name, recordings in parallel."""
    recordings = sorted({shard.recording for shard in pending})
    workers = max(1, min(threads or min(len(os.sched_getaffinity(0)), MAX_THREADS), len(recordings) or 1))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [
            pool.submit(_write_recording, build, data, [shard for shard in pending if shard.recording == name], carried)
            for name in recordings
        ]
        wait(futures)
    written: dict[str, Path] = {}
    failures = [future.exception() for future in futures if future.exception() is not None]
    for future in futures:
        if future.exception() is None:
            written.update(future.result())
    if failures:
        for path in written.values():
            path.unlink(missing_ok=True)
        raise failures[0]  # type: ignore[misc]
    return written


def _write_recording(build: Path, data: Path, shards: list[Shard], carried: Sequence[str]) -> dict[str, Path]:
    """Write one recording's pending data files from one pass over its frames (temporary names)."""
    wanted = {frame: shard for shard in shards for frame in shard.frames}
    writers: dict[str, pq.ParquetWriter] = {}
    paths: dict[str, Path] = {}
    try:
        for frame in iter_frames(build, shards[0].recording):
            shard = wanted.get(frame.frame)
            if shard is None:
                continue
            if shard.name not in writers:
                paths[shard.name] = temporary_sibling(data / shard.name)
                writers[shard.name] = pq.ParquetWriter(
                    paths[shard.name],
                    row_schema(carried),
                    compression="zstd",
                    compression_level=ZSTD_LEVEL,
                    use_dictionary=False,
                    write_statistics=["recording", "frame", "source_frame", "t_start_ns"],
                    store_schema=False,
                )
            writers[shard.name].write_batch(frame_row(frame, shard.subset, carried))
        for writer in writers.values():
            writer.close()
    except BaseException:
        for writer in writers.values():
            writer.close()
        for path in paths.values():
            path.unlink(missing_ok=True)
        raise
    missing = [shard.name for shard in shards if shard.name not in paths]
    if missing:
        raise StoreError(f"{build}: recording {shards[0].recording}: frames listed in the splits are not in the store")
    return paths


def frame_row(frame: Frame, subset: str, carried: Sequence[str] = ()) -> pa.RecordBatch:
    """A point cloud as one row: keys and pose, every point column as a list (values not copied)."""
    count = frame.n_points
    kinds = {**_POINT_TYPES, **dict.fromkeys(carried, pa.float32())}
    lists: list[pa.Array[Any]] = [
        pa.ListArray.from_arrays([0, count], pa.array(frame.points[name], type=kind), type=pa.list_(kind))
        for name, kind in kinds.items()
    ]
    pose = np.asarray(frame.pose, dtype=np.float64).reshape(16)
    scalars: list[pa.Array[Any]] = [
        pa.array([frame.recording], pa.string()),
        pa.array([subset], pa.string()),
        pa.array([frame.frame], pa.uint32()),
        pa.array([int(frame.attrs.get("source_frame", frame.frame))], pa.uint32()),
        pa.array([frame.t_start_ns], pa.int64()),
        pa.FixedSizeListArray.from_arrays(pa.array(pose), 16),
        pa.array([count], pa.uint32()),
    ]
    return pa.RecordBatch.from_arrays([*scalars, *lists], schema=row_schema(carried))


def _write_state(out: Path, shards: list[Shard]) -> None:
    """Record what each data file holds; dated after every data file's last change.

    The next export trusts a file only when it has not changed since (see :func:`_reusable`),
    so the state's time must pass the files' change times (the clock may need a tick).
    """
    paths = [out / DATA_DIR / shard.name for shard in shards]
    files = {
        path.name: {"key": shard.key, "bytes": path.stat().st_size} for shard, path in zip(shards, paths, strict=True)
    }
    state = out / STATE_FILE
    _write_if_changed(state, json.dumps({"format": EXPORT_FORMAT, "files": files}, sort_keys=True) + "\n")
    latest = max((path.stat().st_ctime_ns for path in paths), default=0)
    deadline = time.monotonic() + SETTLE_SECONDS
    while state.stat().st_mtime_ns <= latest and time.monotonic() < deadline:
        time.sleep(0.001)
        state.touch()


def _write_card(out: Path, build: Path, shards: list[Shard]) -> None:
    """``README.md``: a Hugging Face dataset card header naming each split's files."""
    manifest = json.loads((build / MANIFEST_FILE).read_text(encoding="utf-8"))
    dataset = manifest["dataset"]
    lines = ["---", "configs:", "- config_name: default", "  data_files:"]
    for split in SPLIT_NAMES:
        if any(shard.split == split for shard in shards):
            lines += [f"  - split: {HF_SPLITS[split]}", f"    path: {DATA_DIR}/{HF_SPLITS[split]}-*"]
    if dataset.get("license"):
        lines.append(f"license: {str(dataset['license']).lower()}")
    lines += ["tags:", "- lidar", "- point-cloud", "- dust", "---", ""]
    lines += [
        f"# {dataset['name']} {dataset['version']}",
        "",
        "Exported by `dustdata export parquet`: one row per point cloud, point columns as lists;",
        "the splits are the build's split manifests (`splits/`).",
        "",
    ]
    _write_if_changed(out / CARD_FILE, "\n".join(lines))


def _write_if_changed(path: Path, text: str) -> None:
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
