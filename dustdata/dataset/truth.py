"""Ground truth: its Parquet schemas, their writers, and the lookup that evaluates pre-labels.

A truth file (the simulator writes one per recording) has one row per return
keyed by (``recording``, ``frame``, ``ring``, ``column``, ``echo``) with
``label`` 1 for dust; ``frame`` is the source's sweep index, before the
config's ``frames`` slice renumbered the dataset's frames, and ``column`` the
destaggered image column, as the sources lay points out. ``object`` says
which object a non-dust return hit (1-based into the names in the file's
``dustdata.objects`` metadata; 0 for dust); objects marked ``confounder`` are
solid things absent from the dust-free reference (people, carts), which a
pre-labeler must not call dust. Files written before ``object`` existed lack
it and still load. A truth trajectory
file holds the true ``world <- base_link`` poses of a moving recording. Files
are written through a temporary name and renamed when complete; the lookup
holds only the dust and confounder keys of the wanted recording, read batch by
batch, and answers for a frame's points through a table over the frame's pixel
space (a binary search where that space is too large).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Self

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.dataset.labels import FRAME_SHIFT, key_pixels, point_keys
from dustdata.errors import BuildError
from dustdata.files import atomic_path
from dustdata.frame import LABEL_DUST
from dustdata.steps.extract import source_frame

if TYPE_CHECKING:
    from pathlib import Path
    from types import TracebackType

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.poses import Trajectory

TRUTH_FIELD_DOCS: dict[str, str] = {
    "recording": "recording name (a file without this column holds one recording)",
    "frame": "0-based sweep index as the source yields it (before the config's frames slice)",
    "ring": "beam row in the vendor's order (0 = top)",
    "column": "destaggered image column",
    "echo": "0 = first return, 1 = second return",
    "label": "1 dust, 0 not dust",
    "object": "object hit, 1-based into the dustdata.objects metadata (0 = dust)",
}
_TRUTH_FIELDS: list[pa.Field[Any]] = [
    pa.field("recording", pa.string(), nullable=False),
    pa.field("frame", pa.uint32(), nullable=False),
    pa.field("ring", pa.uint16(), nullable=False),
    pa.field("column", pa.uint16(), nullable=False),
    pa.field("echo", pa.uint8(), nullable=False),
    pa.field("label", pa.uint8(), nullable=False),
    pa.field("object", pa.uint16(), nullable=False),
]
#: Columns every truth file has (``object`` came later).
TRUTH_KEY_COLUMNS = ("frame", "ring", "column", "echo", "label")
#: Schema metadata key of a truth file's object list: JSON ``[{"name": ..., "confounder": bool}, ...]``.
OBJECTS_METADATA = b"dustdata.objects"
#: Schema of a truth file (``truth/<name>.parquet`` of a simulation).
TRUTH_SCHEMA = pa.schema(_TRUTH_FIELDS)
TRAJECTORY_FIELD_DOCS: dict[str, str] = {
    "t_ns": "time on the recording's clock (the bag's), ns",
    "x": "base_link position in the world, metres",
    "y": "base_link position in the world, metres",
    "z": "base_link position in the world, metres",
    "qx": "base_link orientation in the world, unit quaternion x",
    "qy": "base_link orientation in the world, unit quaternion y",
    "qz": "base_link orientation in the world, unit quaternion z",
    "qw": "base_link orientation in the world, unit quaternion w",
}
_TRAJECTORY_FIELDS: list[pa.Field[Any]] = [
    pa.field("t_ns", pa.int64(), nullable=False),
    *(pa.field(name, pa.float64(), nullable=False) for name in ("x", "y", "z", "qx", "qy", "qz", "qw")),
]
#: Schema of a truth trajectory file (``truth/<name>_trajectory.parquet`` of a moving recording).
TRAJECTORY_SCHEMA = pa.schema(_TRAJECTORY_FIELDS)

#: Sweeps buffered per Parquet row group.
SWEEPS_PER_GROUP = 16
#: Rows per batch when the dust and confounder keys are read: a batch's columns, masks and keys
#: are the loader's transient (a few MB at this size). At 1 << 18 rows they set a 60 s build's
#: peak RSS, 10-15 MiB above a 10 s one's (``benchmarks/build.py``); the time did not change.
_BATCH_ROWS = 1 << 16


class TruthWriter:
    """Streams the true labels of a recording's sweeps into one Parquet file."""

    def __init__(self, path: Path, recording: str, objects: list[tuple[str, bool]] | None = None) -> None:
        """Open ``path`` (via a temporary name) for ``recording``; ``objects`` are (name, confounder) by id - 1."""
        self.path = path
        self.recording = recording
        self.rows = 0
        self.dust = 0
        self._atomic = atomic_path(path)
        self._tmp = self._atomic.__enter__()
        listed = [{"name": name, "confounder": confounder} for name, confounder in objects or []]
        self._schema = TRUTH_SCHEMA.with_metadata({OBJECTS_METADATA: json.dumps(listed).encode("utf-8")})
        self._writer = pq.ParquetWriter(self._tmp, self._schema, compression="zstd")
        self._pending: list[dict[str, np.ndarray[Any, Any]]] = []

    def add(
        self,
        frame: int,
        ring: npt.ArrayLike,
        column: npt.ArrayLike,
        echo: npt.ArrayLike,
        label: npt.ArrayLike,
        target: npt.ArrayLike | None = None,
    ) -> None:
        """Add the returns of one sweep: their image keys, labels and objects hit, one entry per return."""
        labels = np.asarray(label).astype(np.uint8)
        objects = np.zeros(len(labels), np.uint16) if target is None else np.asarray(target).astype(np.uint16)
        self._pending.append(
            {
                "frame": np.full(len(labels), frame, dtype=np.uint32),
                "ring": np.asarray(ring).astype(np.uint16),
                "column": np.asarray(column).astype(np.uint16),
                "echo": np.asarray(echo).astype(np.uint8),
                "label": labels,
                "object": objects,
            }
        )
        self.rows += len(labels)
        self.dust += int(np.count_nonzero(labels == LABEL_DUST))
        if len(self._pending) >= SWEEPS_PER_GROUP:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        columns = {name: np.concatenate([part[name] for part in self._pending]) for name in self._pending[0]}
        count = len(columns["frame"])
        recording = pa.DictionaryArray.from_arrays(np.zeros(count, dtype=np.int32), pa.array([self.recording])).cast(
            pa.string()
        )
        table = pa.table({"recording": recording, **columns}, schema=self._schema)
        self._writer.write_table(table)
        self._pending = []

    def close(self) -> None:
        """Write what is buffered and rename the file into place."""
        self._flush()
        self._writer.close()
        self._atomic.__exit__(None, None, None)

    def abort(self, error: BaseException) -> None:
        """Drop the temporary file after a failure."""
        self._writer.close()
        self._atomic.__exit__(type(error), error, error.__traceback__)

    def __enter__(self) -> Self:
        """Use as a context manager: closed on success, discarded on error."""
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        """Close, or abort when the block raised."""
        if error is None:
            self.close()
        else:
            self.abort(error)


def write_trajectory(path: Path, trajectory: Trajectory) -> int:
    """Write the samples of a ``world <- base_link`` trajectory (no tail) as a truth trajectory file; rows written."""
    if not np.array_equal(trajectory.tail, np.eye(4)):
        raise ValueError(f"{trajectory.origin}: a truth trajectory holds base_link poses, without a tail")
    translations, quaternions = trajectory.translations, trajectory.quaternions
    columns: dict[str, npt.NDArray[Any]] = {"t_ns": trajectory.times_ns}
    columns |= {name: translations[:, axis] for axis, name in enumerate(("x", "y", "z"))}
    columns |= {name: quaternions[:, axis] for axis, name in enumerate(("qx", "qy", "qz", "qw"))}
    table = pa.table(columns, schema=TRAJECTORY_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return table.num_rows


@dataclass(frozen=True, slots=True)
class TruthLookup:
    """Sorted keys of the ground-truth dust points and confounder points of one recording (source frame indices).

    ``confounder_keys`` is None when the truth file does not say which object
    each return hit (written before ``object`` existed).
    """

    dust_keys: npt.NDArray[np.int64]
    confounder_keys: npt.NDArray[np.int64] | None = None

    @classmethod
    def load(cls, path: Path, recording: str) -> TruthLookup:
        """Read the dust and confounder keys of ``recording`` (all rows when the file has no ``recording`` column).

        One pass over the file, batch by batch: what it holds at a time is one batch's
        columns and the keys found so far, whatever the recording's length.
        """
        try:
            schema = pq.read_schema(path)
            file = pq.ParquetFile(path, read_dictionary=["recording"] if "recording" in schema.names else None)
        except (OSError, ValueError) as error:
            raise BuildError(f"{path}: cannot read ground truth: {error}") from error
        missing = [name for name in TRUTH_KEY_COLUMNS if name not in schema.names]
        if missing:
            raise BuildError(f"{path}: ground truth lacks columns {missing}")
        wanted: list[int] | None = None
        if "object" in schema.names:
            try:
                objects = json.loads((schema.metadata or {}).get(OBJECTS_METADATA, b"[]"))
                wanted = [number + 1 for number, entry in enumerate(objects) if entry["confounder"]]
            except (ValueError, TypeError, KeyError) as error:
                raise BuildError(f"{path}: ground truth has a malformed object list: {error}") from error
        try:
            dust, confounders = _read_keys(file, recording if "recording" in schema.names else None, wanted)
        except (OSError, ValueError, pa.ArrowException) as error:
            raise BuildError(f"{path}: cannot read ground truth: {error}") from error
        return cls(dust, confounders)

    def dust(self, frame: Frame) -> npt.NDArray[np.bool_]:
        """True for the frame's points that are dust in the ground truth (the confounders not looked up)."""
        keys = _FrameKeys(frame)
        return keys.members([keys.run(self.dust_keys)])[0]

    def confounder(self, frame: Frame) -> npt.NDArray[np.bool_] | None:
        """True for the frame's points on a confounder (None when the truth does not know objects)."""
        return self.classify(frame)[1]

    def classify(self, frame: Frame) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_] | None]:
        """:meth:`dust` and :meth:`confounder` of a frame, looked up together (one table, one pass over the points)."""
        keys = _FrameKeys(frame)
        runs = [keys.run(self.dust_keys)]
        if self.confounder_keys is not None:
            runs.append(keys.run(self.confounder_keys))
        found = keys.members(runs)
        return found[0], found[1] if len(found) > 1 else None


#: Most cells a frame's membership table may have (ring x column x echo, each up to the frame's
#: largest): a larger pixel space (an unorganized cloud's sentinel ring and column) is searched.
TABLE_CELLS_MAX = 1 << 22


class _FrameKeys:
    """A frame's points looked up in runs of sorted keys, through a table over its pixel space or a search.

    A key's top bits are its frame, so the frame's keys are one run of a sorted key array,
    found by two scalar searches. Below the frame bits a key is exactly a (ring, column, echo)
    triple, so a table over the frame's own (ring, column, echo) space, with the run's keys
    inside it set, answers for every point with one look-up; a key outside it matches no point.
    """

    def __init__(self, frame: Frame) -> None:
        self.frame = frame
        self.base = source_frame(frame) << FRAME_SHIFT

    def run(self, sorted_keys: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        """The keys of this frame in ``sorted_keys``, below the frame bits (sorted)."""
        first, end = np.searchsorted(sorted_keys, [self.base, self.base + (1 << FRAME_SHIFT)])
        run: npt.NDArray[np.int64] = sorted_keys[first:end] - self.base
        return run

    def members(self, runs: list[npt.NDArray[np.int64]]) -> list[npt.NDArray[np.bool_]]:
        """Per run, True for the frame's points whose key is in it."""
        count = self.frame.n_points
        if count == 0 or not any(len(run) for run in runs):
            return [np.zeros(count, dtype=bool) for _ in runs]
        points = self.frame.points
        shape = (int(points["ring"].max()) + 1, int(points["column"].max()) + 1, int(points["echo"].max()) + 1)
        if shape[0] * shape[1] * shape[2] > TABLE_CELLS_MAX:
            local = point_keys(np.zeros(1, dtype=np.int64), points["ring"], points["column"], points["echo"])
            return [_searched(run, local) for run in runs]
        return self._tabled(runs, shape)

    def _tabled(self, runs: list[npt.NDArray[np.int64]], shape: tuple[int, int, int]) -> list[npt.NDArray[np.bool_]]:
        """:meth:`members` by a table over ``shape`` (rings, columns, echoes), bit ``i`` for run ``i``."""
        rings, columns, echoes = shape
        table = np.zeros(rings * columns * echoes, dtype=np.uint8)
        for bit, run in enumerate(runs):
            if not len(run):
                continue
            ring, column, echo = key_pixels(run)
            inside = (ring < rings) & (column < columns) & (echo < echoes)
            table[((ring * columns + column) * echoes + echo)[inside]] |= 1 << bit
        points = self.frame.points
        # below TABLE_CELLS_MAX int32 holds every cell; uint16 when there are at most 65,536 (half the bytes)
        cell_type = np.uint16 if len(table) <= 1 << 16 and columns < 1 << 16 else np.int32
        cells = np.multiply(points["ring"], cell_type(columns), dtype=cell_type)
        cells += points["column"]
        if echoes > 1:  # else every point is a first return (echo 0)
            cells *= cell_type(echoes)
            cells += points["echo"]
        looked = table.take(cells)
        used = [bit for bit, run in enumerate(runs) if len(run)]
        found = []
        for bit, run in enumerate(runs):
            if not len(run):  # no key: no point found, and no bit of the table to read
                found.append(np.zeros(len(looked), dtype=bool))
                continue
            shifted = looked >> bit if bit else looked
            # The top bit set needs no mask: no bit is set above it.
            found.append((shifted if bit == used[-1] else shifted & 1).view(np.bool_))
        return found


def _searched(run: npt.NDArray[np.int64], local: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """True where ``local`` (point keys below the frame bits) is in the sorted ``run``: a binary search each."""
    if len(run) == 0:
        return np.zeros(len(local), dtype=bool)
    slot = np.minimum(np.searchsorted(run, local), len(run) - 1)
    hit: npt.NDArray[np.bool_] = run[slot] == local
    return hit


def _read_keys(
    file: pq.ParquetFile, recording: str | None, confounder_objects: list[int] | None
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64] | None]:
    """Sorted point keys of ``recording``'s dust rows and of its rows on ``confounder_objects``.

    ``recording`` None takes every row; ``confounder_objects`` None: the file has no ``object``
    column (no confounder keys). Row groups whose statistics show only other recordings, or neither
    a dust label nor a confounder object (the reference frames before the dust), are skipped; the
    ``recording`` column is read only when some kept group may hold another recording, and the
    ``object`` column only when some object is a confounder.
    """
    groups, mixed = _row_groups_of(file, recording)
    groups = [group for group in groups if _may_hold_keys(file, group, confounder_objects)]
    needed = ["frame", "ring", "column", "echo", "label"]
    if mixed:
        needed.append("recording")
    if confounder_objects:
        needed.append("object")
    dust_parts: list[npt.NDArray[np.int64]] = []
    confounder_parts: list[npt.NDArray[np.int64]] = []
    batches = file.iter_batches(batch_size=_BATCH_ROWS, row_groups=groups, columns=needed, use_threads=False)
    for batch in batches if groups else ():
        columns = {name: _numpy(batch.column(name)) for name in needed if name != "recording"}
        mine = _is_recording(batch.column("recording"), recording) if mixed and recording is not None else None
        dust = columns["label"] == LABEL_DUST
        dust_parts.append(_masked_keys(columns, dust if mine is None else dust & mine))
        if confounder_objects:
            on_confounder = _on_objects(columns["object"], confounder_objects)
            confounder_parts.append(_masked_keys(columns, on_confounder if mine is None else on_confounder & mine))
    confounders = None if confounder_objects is None else _sorted(confounder_parts)
    return _sorted(dust_parts), confounders


def _row_groups_of(file: pq.ParquetFile, recording: str | None) -> tuple[list[int], bool]:
    """Row groups that may hold ``recording`` (by their ``recording`` min and max), and whether some hold others.

    A group holds only ``recording`` when its statistics say so: min and max the name, no nulls.
    """
    metadata = file.metadata
    groups = list(range(metadata.num_row_groups))
    if recording is None:
        return groups, False
    index = file.schema_arrow.get_field_index("recording")
    kept, mixed = [], False
    for group in groups:
        statistics = metadata.row_group(group).column(index).statistics
        if statistics is not None and statistics.has_min_max:
            low, high = statistics.min, statistics.max
            if isinstance(low, str) and isinstance(high, str) and not low <= recording <= high:
                continue
            alone = low == high == recording and statistics.null_count == 0  # None when not counted
        else:
            alone = False
        kept.append(group)
        mixed = mixed or not alone
    return kept, mixed


def _may_hold_keys(file: pq.ParquetFile, group: int, confounder_objects: list[int] | None) -> bool:
    """Whether a row group may hold a dust row or a confounder row, by its ``label`` and ``object`` statistics.

    A group without statistics may hold anything.
    """
    columns = file.metadata.row_group(group)
    schema = file.schema_arrow

    def span(name: str) -> tuple[Any, Any] | None:
        statistics = columns.column(schema.get_field_index(name)).statistics
        if statistics is None or not statistics.has_min_max:
            return None
        low, high = statistics.min, statistics.max
        return (low, high) if type(low) is int and type(high) is int else None  # other types: read it

    label = span("label")
    if label is None or label[0] <= LABEL_DUST <= label[1]:
        return True
    if not confounder_objects:
        return False
    objects = span("object")
    return objects is None or any(objects[0] <= wanted <= objects[1] for wanted in confounder_objects)


def _on_objects(objects: npt.NDArray[Any], wanted: list[int]) -> npt.NDArray[np.bool_]:
    """True where ``objects`` is one of ``wanted``: a look-up in a table over every value of an unsigned column.

    ``np.isin`` for other dtypes (a null read as NaN).
    """
    if objects.dtype.kind != "u" or objects.dtype.itemsize > 2:
        return np.isin(objects, wanted)
    values = sorted({value for value in wanted if 0 <= value < 1 << (8 * objects.dtype.itemsize)})
    spans = _spans(values)
    if len(spans) <= ONE_PASS_SPANS:  # a few comparisons cost less than a look-up per row
        found = np.zeros(len(objects), dtype=bool)
        for low, high in spans:
            found |= objects == low if low == high else (objects >= low) & (objects <= high)
        return found
    table = np.zeros(1 << (8 * objects.dtype.itemsize), dtype=bool)
    table[values] = True
    looked: npt.NDArray[np.bool_] = table.take(objects)
    return looked


#: Most runs of consecutive wanted objects compared row by row (a truth file numbers its confounders in a row).
ONE_PASS_SPANS = 2


def _spans(values: list[int]) -> list[tuple[int, int]]:
    """Sorted distinct ``values`` as runs of consecutive ones: (first, last) each."""
    spans: list[tuple[int, int]] = []
    for value in values:
        if spans and value == spans[-1][1] + 1:
            spans[-1] = (spans[-1][0], value)
        else:
            spans.append((value, value))
    return spans


def _numpy(column: pa.Array[Any]) -> npt.NDArray[Any]:
    """A column as numpy (a null becomes NaN, which equals no label, object or key)."""
    values: npt.NDArray[Any] = column.to_numpy(zero_copy_only=False)
    return values


def _is_recording(column: pa.Array[Any], recording: str) -> npt.NDArray[np.bool_] | None:
    """True for the rows of ``recording`` (read as a dictionary: each distinct name compared once).

    None when every row is the recording's (a truth file of one recording): no mask to apply.
    """
    if isinstance(column, pa.DictionaryArray):
        dictionary = column.dictionary.to_pylist()
        if dictionary == [recording] and column.null_count == 0:
            return None
        names = np.array([name == recording for name in dictionary] + [False], dtype=bool)
        hit: npt.NDArray[np.bool_] = names[column.indices.fill_null(len(names) - 1).to_numpy()]
        return hit
    return np.array([name == recording for name in column.to_pylist()], dtype=bool)


def _masked_keys(columns: dict[str, npt.NDArray[Any]], mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.int64]:
    """Point keys of the rows where ``mask`` is true (few: the mask is turned into indices once)."""
    rows = np.flatnonzero(mask)
    chosen = {name: columns[name][rows] for name in ("frame", "ring", "column", "echo")}
    return point_keys(chosen["frame"], chosen["ring"], chosen["column"], chosen["echo"])


def _sorted(parts: list[npt.NDArray[np.int64]]) -> npt.NDArray[np.int64]:
    """The keys of ``parts`` in order (a merge sort: the sorted runs a simulator writes make it cheap)."""
    keys = np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)
    return np.sort(keys, kind="stable")
