"""Valid PointCloud2 points to the canonical point columns of a frame, one cloud or a pair of returns.

Known fields map onto the canonical columns (:data:`FIELD_ALIASES`, times, range); a
pair of returns becomes one set of columns in one pass: each column is allocated once
and the valid records are gathered a block at a time, so every column is read from a
block while it is still in the CPU cache. Ring and column come from the cloud's rows
when it is organized, else from a ``ring`` field and the beam table; what cannot be
known is ``UNKNOWN_INDEX``.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.formats.ros.messages import NS_PER_S
from dustdata.formats.ros.pointcloud2 import field_values, select_points
from dustdata.frame import LABEL_UNLABELED, POINT_COLUMNS, UNKNOWN_INDEX

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from dustdata.formats.ros.pointcloud2 import BeamTable, ValidPoints

#: Canonical column <- candidate cloud field names, in order of preference.
FIELD_ALIASES: dict[str, tuple[str, ...]] = {
    "intensity": ("intensity", "signal"),
    "reflectivity": ("reflectivity",),
    "ambient": ("ambient", "near_ir"),
}

#: Valid points are copied out in blocks of this many: one block's gathered records stay
#: in the CPU cache while every column is read from them.
BLOCK_POINTS = 16384


def build_columns(
    parts: Sequence[tuple[ValidPoints, int, int]], *, beam_table: BeamTable | None = None
) -> dict[str, npt.NDArray[Any]]:
    """Canonical point columns (without ``frame``) of ``(points, echo, time_shift_ns)`` parts, concatenated.

    Each column is allocated once for all parts and filled in place, so a first and a
    second return become one frame without an intermediate copy.
    """
    n_points = sum(len(valid) for valid, _, _ in parts)
    points: dict[str, npt.NDArray[Any]] = {
        "x": np.empty(n_points, np.float32),
        "y": np.empty(n_points, np.float32),
        "z": np.empty(n_points, np.float32),
        "t_ns": np.empty(n_points, np.int64),
        "range_mm": np.empty(n_points, np.uint32),
        "echo": np.empty(n_points, np.uint8),
        "label": np.full(n_points, LABEL_UNLABELED, dtype=np.uint8),
        "label_source": np.zeros(n_points, dtype=np.uint8),
    }
    for column in FIELD_ALIASES:
        points[column] = np.empty(n_points, POINT_COLUMNS[column])
    points["ring"] = np.empty(n_points, np.uint16)
    points["column"] = np.empty(n_points, np.uint16)
    start = 0
    invalid: list[npt.NDArray[np.intp]] = []
    for valid, echo, time_shift_ns in parts:
        stop = start + len(valid)
        points["echo"][start:stop] = echo
        _fill(points, valid, start, time_shift_ns, beam_table, invalid)
        start = stop
    if invalid:
        keep = np.ones(n_points, dtype=bool)
        keep[np.concatenate(invalid)] = False
        points = {name: values[keep] for name, values in points.items()}
    return points


def cloud_points(
    message: Any,
    *,
    origin: str,
    echo: int = 0,
    time_shift_ns: int = 0,
    beam_table: BeamTable | None = None,
) -> dict[str, npt.NDArray[Any]]:
    """Canonical point columns (without ``frame``) of one PointCloud2.

    ``t_ns`` is the absolute time of each point (header stamp + offset fields, or the
    absolute ``time_sec``/``time_nsec``/``timestamp`` fields) plus ``time_shift_ns``
    (the receive-minus-stamp shift when the bag's receive time is the clock).

    Raises:
        BagError: the cloud has no x, y, z or its bytes do not match its layout.
    """
    return build_columns([(select_points(message, origin=origin), echo, time_shift_ns)], beam_table=beam_table)


def _fill(
    points: dict[str, npt.NDArray[Any]],
    valid: ValidPoints,
    start: int,
    time_shift_ns: int,
    beam_table: BeamTable | None,
    invalid: list[npt.NDArray[np.intp]],
) -> None:
    """Write one cloud's columns into ``points[start : start + len(valid)]``, a block of records at a time.

    Positions (in ``points``) of screened points whose x, y or z is not finite go to ``invalid``.
    """
    names = valid.names
    sources = _sources(names)
    index = valid.index
    void = np.dtype((np.void, valid.flat.dtype.itemsize))
    packed = valid.flat.view(void)
    scratch = np.empty(min(BLOCK_POINTS, len(index)), dtype=void)
    for low in range(0, len(index), BLOCK_POINTS):
        block = index[low : low + BLOCK_POINTS]
        count = len(block)
        np.take(packed, block, out=scratch[:count], mode="clip")  # indices are in range; "clip" skips a buffer
        records = scratch[:count].view(valid.flat.dtype)
        a, b = start + low, start + low + count
        x, y, z = field_values(records, "x"), field_values(records, "y"), field_values(records, "z")
        for name, values in (("x", x), ("y", y), ("z", z)):
            np.copyto(points[name][a:b], values, casting="unsafe")
        if not valid.checked:  # on the contiguous copies when they hold the same values
            finite = np.isfinite(points["x"][a:b] if x.dtype == np.float32 else x)
            finite &= np.isfinite(points["y"][a:b] if y.dtype == np.float32 else y)
            finite &= np.isfinite(points["z"][a:b] if z.dtype == np.float32 else z)
            if not finite.all():
                invalid.append(a + np.flatnonzero(~finite))
        _times_into(points["t_ns"][a:b], records, names, valid.stamp_ns, time_shift_ns)
        _range_into(points["range_mm"][a:b], records, names, (x, y, z))
        for column, source in sources:
            if source is None:
                points[column][a:b] = 0
            else:
                _cast_into(points[column][a:b], field_values(records, source))
    stop = start + len(index)
    if valid.organized:
        rings, columns = _index_grids(valid.height, valid.width)
        np.take(rings, index, out=points["ring"][start:stop], mode="clip")
        np.take(columns, index, out=points["column"][start:stop], mode="clip")
    else:
        rings_found, columns_found = _ring_column(np.take(valid.flat, index), names, beam_table)
        points["ring"][start:stop], points["column"][start:stop] = rings_found, columns_found


@cache
def _sources(names: frozenset[str]) -> tuple[tuple[str, str | None], ...]:
    """Canonical column -> the cloud field it is read from (None: zeros), for a cloud's field names."""
    return tuple(
        (column, next((alias for alias in aliases if alias in names), None))
        for column, aliases in FIELD_ALIASES.items()
    )


def _times_into(
    out: npt.NDArray[np.int64], records: npt.NDArray[Any], names: frozenset[str], stamp_ns: int, shift_ns: int
) -> None:
    """Absolute per-point times (ns) in the header stamp's clock, plus ``shift_ns``."""
    if "time_sec" in names and "time_nsec" in names:
        np.copyto(out, field_values(records, "time_sec"), casting="unsafe")
        out *= np.int64(NS_PER_S)
        out += field_values(records, "time_nsec").astype(np.int64)
        out += np.int64(shift_ns)
        return
    for name in ("t", "time", "time_offset", "timestamp"):
        if name not in names:
            continue
        values = field_values(records, name)
        if values.dtype.kind in "iu":
            np.copyto(out, values, casting="unsafe")
        else:
            np.copyto(out, np.rint(values.astype(np.float64) * NS_PER_S), casting="unsafe")
        base = shift_ns if name == "timestamp" else stamp_ns + shift_ns
        if base:
            out += np.int64(base)
        return
    out[:] = stamp_ns + shift_ns


def _range_into(
    out: npt.NDArray[np.uint32],
    records: npt.NDArray[Any],
    names: frozenset[str],
    xyz: tuple[npt.NDArray[Any], npt.NDArray[Any], npt.NDArray[Any]],
) -> None:
    if "range" in names:
        values = field_values(records, "range")
        if values.dtype.kind in "iu":
            np.copyto(out, values, casting="unsafe")
            return
        metres = values.astype(np.float64)
    else:
        x, y, z = (values.astype(np.float64) for values in xyz)
        metres = np.sqrt(x**2 + y**2 + z**2)
    np.copyto(out, np.rint(np.clip(metres * 1000.0, 0, 2**32 - 1)), casting="unsafe")


def _cast(values: npt.NDArray[Any], dtype: np.dtype[Any]) -> npt.NDArray[Any]:
    out = np.empty(len(values), dtype)
    _cast_into(out, values)
    return out


def _cast_into(out: npt.NDArray[Any], values: npt.NDArray[Any]) -> None:
    """``values`` into ``out``; floats going to integers are rounded and clipped to the integer range."""
    if out.dtype.kind in "iu" and values.dtype.kind == "f":
        info = np.iinfo(out.dtype)
        np.copyto(out, np.rint(np.clip(values, info.min, info.max)), casting="unsafe")
    else:
        np.copyto(out, values, casting="unsafe")


_GRIDS: dict[tuple[int, int], tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]] = {}


def _index_grids(height: int, width: int) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
    """Row and column (uint16) of every flat index of a ``height`` x ``width`` cloud, built once per shape."""
    grids = _GRIDS.get((height, width))
    if grids is None:
        rows, columns = np.divmod(np.arange(height * width, dtype=np.intp), max(width, 1))
        grids = rows.astype(np.uint16), columns.astype(np.uint16)
        for grid in grids:
            grid.setflags(write=False)
        if len(_GRIDS) >= 8:
            _GRIDS.clear()
        _GRIDS[(height, width)] = grids
    return grids


def _ring_column(
    records: npt.NDArray[Any], names: frozenset[str], beam_table: BeamTable | None
) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
    """Ring and column of an unorganized cloud's valid records: ``ring`` field, beam table or unknown."""
    n_points = len(records)
    unknown = np.full(n_points, UNKNOWN_INDEX, dtype=np.uint16)
    ring = _cast(field_values(records, "ring"), np.dtype(np.uint16)) if "ring" in names else None
    if beam_table is not None:
        xyz = field_values(records, "x"), field_values(records, "y"), field_values(records, "z")
        return beam_table.ring_column(*xyz, ring)
    if ring is not None:
        return ring, unknown
    return unknown, unknown.copy()
