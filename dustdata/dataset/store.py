"""The canonical on-disk store: ``frames.parquet`` plus a hive-partitioned ``points/``.

Layout of a store directory::

    frames.parquet                               one row per frame
    points/recording=<name>/part-00000.parquet   one row per return

The ``recording`` point column is the hive partition key: it is not repeated
inside the files (pyarrow refuses to merge a file column with the partition
field), and :func:`open_points` exposes it as a dictionary-encoded string.
All writes go to a temporary name and are renamed when complete, so a reader
never sees half a file and an interrupted write can simply be repeated.
"""

from __future__ import annotations

import json
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.errors import StoreError
from dustdata.files import atomic_path, replace_folder, temporary_sibling
from dustdata.frame import OPTIONAL_POINT_COLUMNS, POINT_COLUMNS, TEMPORAL_K_MAX, Frame

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Mapping, Sequence

    import pyarrow.dataset as ds


FRAMES_FILE = "frames.parquet"
POINTS_DIR = "points"
PART_NAME = "part-00000.parquet"

#: Rows per Parquet row group: large enough for fast scans, small enough to stream.
ROW_GROUP_POINTS = 1 << 20

_ARROW_TYPES: dict[str, pa.DataType] = {
    "uint8": pa.uint8(),
    "uint16": pa.uint16(),
    "uint32": pa.uint32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
}

POINT_FIELD_DOCS: dict[str, str] = {
    "recording": "recording name (hive partition key, not stored inside the files)",
    "frame": "0-based frame index within the recording",
    "ring": "beam row in the vendor's order (0 = top); 65535 = unknown",
    "column": "destaggered image column; (ring, column) indexes the vendor's destaggered range image; 65535 = unknown",
    "echo": "0 = first return, 1 = second return",
    "t_ns": "timestamp of the measurement column the point was measured in, ns",
    "x": "metres, sensor frame",
    "y": "metres, sensor frame",
    "z": "metres, sensor frame",
    "range_mm": "range as decoded, millimetres",
    "intensity": "signal photons where the profile has SIGNAL, else reflectivity",
    "reflectivity": "calibrated reflectivity as decoded",
    "ambient": "near-IR photons",
    "label": "0 nondust, 1 dust, 255 unlabeled",
    "label_source": "0 none, 1 pre-label, 2 manual, 3 simulation ground truth",
    "prelabel_score": "optional: dust score of the pre-labeler in [0, 1]",
    "prelabel_cue": (
        "optional: which cue decided the pre-label: 0 none, 1 surface, 2 unseen, 3 second return,"
        " 4 coherence, 5 map support, 6 unobserved, 7 persistence, 8 persistent component, 9 own surface,"
        " 10 steady foreground, 11 attached,"
        " 20 surface model, 21 map second return,"
        " 22 persistent surface, 23 map coherence, 24 opaque, 25 behind veil, 26 continued object"
        " (docs/prelabel.md)"
    ),
    **{
        f"prev_d{axis}": f"optional (temporal): {axis} minus that of the nearest point of the previous frame, metres"
        for axis in "xyz"
    },
    "prev_distance": "optional (temporal): distance to the nearest point of the previous frame, metres",
    **{
        f"prev_knn_{what}_{neighbour}": f"optional (temporal): {meaning} of neighbour {neighbour} "
        "in the previous frame (0 = the nearest); NaN when absent"
        for neighbour in range(TEMPORAL_K_MAX)
        for what, meaning in (
            ("distance", "distance in metres"),
            ("intensity", "intensity"),
            ("weight", "softmax interpolation weight"),
        )
    },
}


def _point_field(name: str, dtype: np.dtype[Any]) -> pa.Field[Any]:
    return pa.field(name, _ARROW_TYPES[dtype.name], nullable=False, metadata={"doc": POINT_FIELD_DOCS[name]})


#: Schema of the point files (without the ``recording`` partition key).
POINTS_SCHEMA = pa.schema([_point_field(name, dtype) for name, dtype in POINT_COLUMNS.items()])

#: Optional point fields, appended in this order when a frame carries them.
OPTIONAL_POINT_FIELDS = [_point_field(name, dtype) for name, dtype in OPTIONAL_POINT_COLUMNS.items()]

_FRAME_FIELDS: list[pa.Field[Any]] = [
    pa.field("recording", pa.string(), nullable=False, metadata={"doc": "recording name"}),
    pa.field("frame", pa.uint32(), nullable=False, metadata={"doc": "0-based frame index within the recording"}),
    pa.field("frame_id", pa.uint32(), nullable=False, metadata={"doc": "the sensor's sweep counter"}),
    pa.field("coord_frame", pa.string(), nullable=False, metadata={"doc": "coordinate frame of the points"}),
    pa.field("t_start_ns", pa.int64(), nullable=False, metadata={"doc": "first measurement column time, ns"}),
    pa.field("t_end_ns", pa.int64(), nullable=False, metadata={"doc": "last measurement column time, ns"}),
    pa.field("n_points", pa.uint32(), nullable=False, metadata={"doc": "points of the frame in points/"}),
    pa.field("complete", pa.bool_(), nullable=False, metadata={"doc": "every column of the sweep arrived"}),
    pa.field(
        "pose",
        pa.list_(pa.float64(), 16),
        nullable=False,
        metadata={"doc": "sensor-to-world 4x4 transform, row-major, metres"},
    ),
    pa.field("attrs", pa.string(), nullable=False, metadata={"doc": "JSON object of per-frame facts"}),
]
FRAMES_SCHEMA = pa.schema(_FRAME_FIELDS)


#: zstd level of most point columns: nearly as small as higher levels at a fraction of their cost.
ZSTD_LEVEL = 1
#: zstd level of the 4-byte columns (coordinates, range, scores, frame): their low byte streams are
#: noise no level compresses, and the fast level gives up on them sooner (a third less CPU, same size).
ZSTD_LEVEL_WIDE = -1
_WIDE_BYTES = 4


def _column_encoding(schema_field: pa.Field[Any]) -> str | None:
    """Parquet encoding of a point column, ``None`` for the default (plain; 8-bit columns and ``t_ns``: zstd alone).

    Measured values (coordinates, range, intensity, reflectivity, near-IR, scores)
    are noise in their low bytes: split into byte streams, their high bytes compress
    well. Narrow integers are stored as 32-bit Parquet integers, whose zero high
    bytes the split turns into streams that vanish under zstd. No delta encoding:
    pyarrow's costs four times the CPU of zstd on ``frame``, ``column`` and ``t_ns``
    for 0.2 bytes per point (docs/performance.md).
    """
    if pa.types.is_floating(schema_field.type) or schema_field.type in {pa.uint16(), pa.uint32()}:
        return "BYTE_STREAM_SPLIT"
    return None


def _zstd_level(schema_field: pa.Field[Any]) -> int:
    """The zstd level of a point column: :data:`ZSTD_LEVEL_WIDE` for 4-byte values, else :data:`ZSTD_LEVEL`."""
    return ZSTD_LEVEL_WIDE if schema_field.type.byte_width == _WIDE_BYTES else ZSTD_LEVEL


def schema_to_json(schema: pa.Schema, docs: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Describe an Arrow schema as a JSON document (what ``schemas/`` holds).

    A field's doc is its ``doc`` metadata, or its entry in ``docs`` for schemas
    written without metadata (whose files must not change).
    """
    fields = []
    for schema_field in schema:
        meta = schema_field.metadata or {}
        doc = docs[schema_field.name] if docs is not None else meta.get(b"doc", b"").decode()
        fields.append(
            {
                "name": schema_field.name,
                "type": str(schema_field.type),
                "nullable": schema_field.nullable,
                "doc": doc,
            }
        )
    return {"fields": fields}


def points_schema_json() -> dict[str, Any]:
    """The point schema as documented: partition key first, then file fields."""
    described = schema_to_json(pa.schema([*POINTS_SCHEMA, *OPTIONAL_POINT_FIELDS]))
    key = {
        "name": "recording",
        "type": "dictionary<values=string, indices=int32, ordered=0>",
        "nullable": False,
        "doc": POINT_FIELD_DOCS["recording"],
        "partition_key": True,
    }
    fields = {point_field.name: point_field for point_field in [*POINTS_SCHEMA, *OPTIONAL_POINT_FIELDS]}
    for described_field in described["fields"]:
        point_field = fields[described_field["name"]]
        if point_field.name in OPTIONAL_POINT_COLUMNS:
            described_field["optional"] = True
        encoding = _column_encoding(point_field) or "PLAIN"
        described_field["encoding"] = f"{encoding}, zstd level {_zstd_level(point_field)}"
    described["fields"].insert(0, key)
    return described


def frame_row(frame: Frame) -> dict[str, Any]:
    """The ``frames.parquet`` row of a frame."""
    return {
        "recording": frame.recording,
        "frame": frame.frame,
        "frame_id": frame.frame_id,
        "coord_frame": frame.coord_frame,
        "t_start_ns": frame.t_start_ns,
        "t_end_ns": frame.t_end_ns,
        "n_points": frame.n_points,
        "complete": frame.complete,
        "pose": [float(value) for value in np.asarray(frame.pose, dtype=np.float64).reshape(16)],
        "attrs": json.dumps(dict(frame.attrs), sort_keys=True),
    }


def _write_options(schema: pa.Schema) -> dict[str, Any]:
    """Parquet settings for point files (statistics only where readers filter); every value exact."""
    encodings = {schema_field.name: _column_encoding(schema_field) for schema_field in schema}
    return {
        "compression": "zstd",
        "compression_level": {schema_field.name: _zstd_level(schema_field) for schema_field in schema},
        "column_encoding": {name: encoding for name, encoding in encodings.items() if encoding is not None},
        "use_dictionary": False,
        "write_statistics": ["frame", "echo", "label"],
        "write_batch_size": 1 << 16,
        "store_schema": False,
    }


def _frame_batch(frame: Frame, schema: pa.Schema, columns: Sequence[tuple[str, pa.DataType]]) -> pa.RecordBatch:
    """The frame's points as one record batch in file order (zero-copy from its columns).

    ``columns``: the schema's (name, type) pairs, looked up once per file, not per frame and column.
    """
    points = frame.points
    arrays = [
        pa.array(np.full(frame.n_points, frame.frame, dtype=np.uint32) if name == "frame" else points[name], type=kind)
        for name, kind in columns
    ]
    return pa.RecordBatch.from_arrays(arrays, schema=schema)


def points_schema_for(frame: Frame) -> pa.Schema:
    """The file schema for frames shaped like ``frame`` (optional columns it carries)."""
    extra = [opt for opt in OPTIONAL_POINT_FIELDS if opt.name in frame.points]
    return pa.schema([*POINTS_SCHEMA, *extra])


@dataclass
class RecordingWriter:
    """Streams the frames of one recording into its partition file.

    Frames are buffered until a row group is full; a full row group is encoded
    and written on a second thread while the caller decodes the next (Parquet
    encoding releases the GIL), one at a time and in order, so memory stays
    bounded by two row groups whatever the recording's length. :meth:`close` renames the
    finished file into place and returns the frame rows for ``frames.parquet``;
    :meth:`finish` leaves it under its temporary name for the caller to rename.
    A file that fails to write is dropped and names itself in the error.
    """

    store: Path
    recording: str
    row_group_points: int = ROW_GROUP_POINTS
    rows: list[dict[str, Any]] = field(default_factory=list)
    _writer: pq.ParquetWriter | None = None
    _schema: pa.Schema | None = None
    _columns: list[tuple[str, pa.DataType]] = field(default_factory=list)
    _tmp: Path | None = None
    _pending: list[pa.RecordBatch] = field(default_factory=list)
    _pending_points: int = 0
    _thread: ThreadPoolExecutor | None = None
    _written: Future[None] | None = None

    @property
    def partition(self) -> Path:
        """Directory of this recording's point files."""
        return self.store / POINTS_DIR / f"recording={self.recording}"

    def add(self, frame: Frame) -> None:
        """Append one frame (its ``recording`` must match)."""
        if frame.recording != self.recording:
            msg = f"{self.store}: frame of {frame.recording!r} written into recording {self.recording!r}"
            raise StoreError(msg)
        if self._schema is None:
            self._schema = points_schema_for(frame)
            self._columns = [(schema_field.name, schema_field.type) for schema_field in self._schema]
        self._pending.append(_frame_batch(frame, self._schema, self._columns))
        self._pending_points += frame.n_points
        self.rows.append(frame_row(frame))
        if self._pending_points >= self.row_group_points:
            self._flush()

    def _open(self) -> pq.ParquetWriter:
        if self._writer is None:
            assert self._schema is not None
            self.partition.mkdir(parents=True, exist_ok=True)
            self._tmp = temporary_sibling(self.partition / PART_NAME)
            self._writer = pq.ParquetWriter(self._tmp, self._schema, **_write_options(self._schema))
        return self._writer

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Name the point file in a failed write (a full disk says only "No space left on device")."""
        try:
            yield
        except OSError as error:
            reason = error.strerror or str(error)
            raise StoreError(f"{self.partition / PART_NAME}: cannot write the point file: {reason}") from error

    def _flush(self) -> None:
        if not self._pending:
            return
        # One row group from the buffered frames' batches; no concatenating copy.
        table = pa.Table.from_batches(self._pending)
        self._pending = []
        self._pending_points = 0
        self._wait()
        with self._writing():
            writer = self._open()
        if self._thread is None:
            self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dustdata-store")
        self._written = self._thread.submit(writer.write_table, table, row_group_size=max(table.num_rows, 1))

    def _wait(self) -> None:
        """Wait for the row group being written; its error is raised here."""
        written, self._written = self._written, None
        if written is not None:
            with self._writing():
                written.result()

    def _stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.shutdown(wait=True)

    def finish(self) -> Path:
        """Finish the file under its temporary name and return that name (the caller renames it)."""
        if self._schema is None:
            self._schema = POINTS_SCHEMA
        self._flush()
        try:
            self._wait()
        finally:
            self._stop()
        with self._writing():
            self._open().close()
        self._writer = None
        assert self._tmp is not None
        return self._tmp

    def close(self) -> list[dict[str, Any]]:
        """Finish the file, rename it into place, return the frame rows."""
        self.finish().replace(self.partition / PART_NAME)
        return self.rows

    def abort(self) -> None:
        """Drop the unfinished (or finished, not renamed) file."""
        with suppress(Exception):
            self._wait()
        self._stop()
        if self._writer is not None:
            with suppress(Exception):
                self._writer.close()
            self._writer = None
        if self._tmp is not None:
            with suppress(FileNotFoundError):
                self._tmp.unlink()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is not None:
            self.abort()


def frames_table(rows: Sequence[dict[str, Any]]) -> pa.Table:
    """The ``frames.parquet`` table of rows, sorted by (recording, frame)."""
    ordered = sorted(rows, key=lambda row: (row["recording"], row["frame"]))
    return pa.Table.from_pylist(ordered, schema=FRAMES_SCHEMA)


def write_frames(store: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write ``frames.parquet`` atomically."""
    target = store / FRAMES_FILE
    with atomic_path(target) as tmp:
        pq.write_table(frames_table(rows), tmp, compression="zstd", store_schema=False)


def write_recording(store: Path, recording: str, frames: Iterable[Frame]) -> list[dict[str, Any]]:
    """Stream ``frames`` into the partition of ``recording``; return its frame rows."""
    with RecordingWriter(store, recording) as writer:
        for frame in frames:
            writer.add(frame)
        return writer.close()


#: What an ingest store holds; replacing one never deletes anything else.
STORE_ENTRIES = (FRAMES_FILE, POINTS_DIR)


@contextmanager
def new_store(out: Path, kind: str = "ingest") -> Iterator[Path]:
    """Build a store in a temporary folder beside ``out``, swapped in by rename when done.

    ``out`` must be new, empty or a store this command made (see
    :func:`dustdata.files.replace_folder`); on any error nothing changes at ``out``.
    """
    with replace_folder(Path(out), kind, STORE_ENTRIES) as tmp:
        (tmp / POINTS_DIR).mkdir()
        yield tmp


def read_frames(store: Path) -> pa.Table:
    """The ``frames.parquet`` table of a store."""
    path = Path(store) / FRAMES_FILE
    if not path.is_file():
        msg = f"{store}: not a dustdata store (no {FRAMES_FILE})"
        raise StoreError(msg)
    with pq.ParquetFile(path) as frames:  # not pq.read_table: that imports pyarrow.dataset (0.15 s)
        return frames.read()


def open_points(store: Path) -> ds.Dataset:
    """The point dataset with ``recording`` as a dictionary-encoded partition column."""
    import pyarrow.dataset as ds  # noqa: PLC0415 - a writer (dustdata ingest) does not need it

    points = Path(store) / POINTS_DIR
    if not points.is_dir():
        msg = f"{store}: not a dustdata store (no {POINTS_DIR}/)"
        raise StoreError(msg)
    return ds.dataset(points, format="parquet", partitioning=ds.HivePartitioning.discover(infer_dictionary=True))


def iter_frames(store: Path, recording: str) -> Iterator[Frame]:
    """Read one recording back as Frames in frame order, one row group at a time."""
    import pyarrow.compute as pc  # noqa: PLC0415 - a writer (dustdata ingest) does not need it

    store = Path(store)
    frames = read_frames(store).filter(pc.field("recording") == recording)
    rows = sorted(frames.to_pylist(), key=lambda row: row["frame"])
    part = store / POINTS_DIR / f"recording={recording}" / PART_NAME
    if not part.is_file():
        msg = f"{part}: missing point file of recording {recording!r}"
        raise StoreError(msg)
    chunks = _frame_chunks(pq.ParquetFile(part))
    pending = next(chunks, None)
    for row in rows:
        if pending is not None and pending[0] == row["frame"]:
            yield _frame_from(row, pending[1])
            pending = next(chunks, None)
        else:
            yield _frame_from(row, None)


def _frame_chunks(parquet: pq.ParquetFile) -> Iterator[tuple[int, dict[str, np.ndarray[Any, Any]]]]:
    """Split a point file into per-frame column dicts, in file order (views, no copies).

    A frame's rows may continue into the next row group (files written by other tools); only
    then are the two pieces joined, so the usual case (row groups of whole frames) copies nothing.
    """
    carry: dict[str, np.ndarray[Any, Any]] | None = None
    for group in range(parquet.num_row_groups):
        table = parquet.read_row_group(group)
        columns = {name: table.column(name).to_numpy() for name in table.column_names}
        frame_index = columns["frame"]
        if not len(frame_index):
            continue
        bounds = np.flatnonzero(np.diff(frame_index)) + 1
        pieces = list(zip([0, *bounds.tolist()], [*bounds.tolist(), len(frame_index)], strict=True))
        if carry is not None and int(carry["frame"][0]) == int(frame_index[0]):
            first_end = pieces[0][1]
            carry = {name: np.concatenate([carry[name], columns[name][:first_end]]) for name in columns}
            if len(pieces) == 1:
                continue
            yield int(carry["frame"][0]), carry
            pieces = pieces[1:]
        elif carry is not None:
            yield int(carry["frame"][0]), carry
        for start, end in pieces[:-1]:
            yield int(frame_index[start]), {name: values[start:end] for name, values in columns.items()}
        start, end = pieces[-1]
        carry = {name: values[start:end] for name, values in columns.items()}
    if carry is not None and len(carry["frame"]):
        yield int(carry["frame"][0]), carry


def _frame_from(row: dict[str, Any], columns: dict[str, np.ndarray[Any, Any]] | None) -> Frame:
    if columns is None:
        points = {name: np.zeros(0, dtype=dtype) for name, dtype in POINT_COLUMNS.items() if name != "frame"}
    else:
        points = {name: values for name, values in columns.items() if name != "frame"}
    return Frame(
        recording=row["recording"],
        frame=row["frame"],
        frame_id=row["frame_id"],
        t_start_ns=row["t_start_ns"],
        t_end_ns=row["t_end_ns"],
        points=points,
        pose=np.asarray(row["pose"], dtype=np.float64).reshape(4, 4),
        complete=row["complete"],
        coord_frame=row["coord_frame"],
        attrs=json.loads(row["attrs"]),
    )


def schema_documents() -> dict[str, dict[str, Any]]:
    """The JSON documents kept in ``schemas/``, generated from their one source (checked by a test).

    The store's and the ground truth's from their Arrow schemas, the config's and the
    split manifest's from the JSON schemas shipped in the package (``dustdata/schemas/``).
    """
    # imported here: the config pulls in every step's parameters, which writing a store does not need
    from dustdata.dataset.config import config_schema, shipped_schema  # noqa: PLC0415
    from dustdata.dataset.truth import (  # noqa: PLC0415
        TRAJECTORY_FIELD_DOCS,
        TRAJECTORY_SCHEMA,
        TRUTH_FIELD_DOCS,
        TRUTH_SCHEMA,
    )

    return {
        "points.schema.json": {
            "title": "dustdata point files: points/recording=<name>/part-*.parquet",
            **points_schema_json(),
        },
        "frames.schema.json": {"title": "dustdata frames.parquet", **schema_to_json(FRAMES_SCHEMA)},
        "truth.schema.json": {
            "title": "dustdata ground truth: truth/<name>.parquet, one row per return",
            **schema_to_json(TRUTH_SCHEMA, TRUTH_FIELD_DOCS),
        },
        "truth_trajectory.schema.json": {
            "title": "dustdata true trajectory of a moving recording: truth/<name>_trajectory.parquet",
            **schema_to_json(TRAJECTORY_SCHEMA, TRAJECTORY_FIELD_DOCS),
        },
        "config.schema.json": config_schema(),
        "splits.schema.json": shipped_schema("splits.schema.json"),
    }


def write_schema_documents(directory: Path) -> None:
    """Regenerate the schema documents (``python -m dustdata.dataset.store schemas``)."""
    for name, document in schema_documents().items():
        with atomic_path(Path(directory) / name) as tmp:
            tmp.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    import sys

    write_schema_documents(Path(sys.argv[1] if len(sys.argv) > 1 else "schemas"))
