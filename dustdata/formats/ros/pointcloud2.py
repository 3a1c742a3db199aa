"""``sensor_msgs/PointCloud2`` to canonical point columns, whatever the field layout.

The layout is always built from the message's own field list (offsets, padding up to
``point_step``, ``row_step`` between rows, byte order, ``count`` > 1), so ouster-ros'
original, ``xyzir`` and ``native`` point types, Velodyne- and Luminar-style clouds all
read through one structured numpy view of the message bytes (no copy). Known fields map
onto the canonical columns; points with a non-finite coordinate or zero range are dropped.

Ring and column: an organized cloud (``height`` > 1, as ouster-ros publishes) gives
ring = row and column = column. An unorganized cloud takes ``ring`` from a ``ring`` field
and derives what is missing from elevation and azimuth against the sensor's beam table
when one is given (:class:`BeamTable`); otherwise the index is ``UNKNOWN_INDEX``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import BagError
from dustdata.frame import LABEL_UNLABELED, POINT_COLUMNS, UNKNOWN_INDEX

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo

#: ``sensor_msgs/PointField`` datatype codes and their numpy kinds.
POINTFIELD_KINDS: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}

#: Canonical column <- candidate cloud field names, in order of preference.
FIELD_ALIASES: dict[str, tuple[str, ...]] = {
    "intensity": ("intensity", "signal"),
    "reflectivity": ("reflectivity",),
    "ambient": ("ambient", "near_ir"),
}

_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class PointFieldSpec:
    """One entry of a cloud's field list (what ``sensor_msgs/PointField`` holds)."""

    name: str
    offset: int
    datatype: int
    count: int = 1


#: Layouts already built, by field list, point step and byte order (every cloud of a topic shares one).
_DTYPES: dict[tuple[tuple[tuple[str, int, int, int], ...], int, bool], np.dtype[np.void]] = {}


def cloud_dtype(fields: Sequence[Any], point_step: int, *, bigendian: bool, origin: str) -> np.dtype[np.void]:
    """Structured dtype of one point: named fields at their offsets, ``itemsize`` = ``point_step``.

    Raises:
        BagError: unknown datatype, a field outside the point, or a repeated name.
    """
    key = (tuple((str(e.name), int(e.offset), int(e.datatype), int(e.count)) for e in fields), point_step, bigendian)
    cached = _DTYPES.get(key)
    if cached is not None:
        return cached
    order = ">" if bigendian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    for entry in fields:
        kind = POINTFIELD_KINDS.get(int(entry.datatype))
        if kind is None:
            raise BagError(f"{origin}: field {entry.name!r} has unknown PointField datatype {entry.datatype}")
        count = max(int(entry.count), 1)
        base = np.dtype(order + kind)
        if int(entry.offset) + base.itemsize * count > point_step:
            raise BagError(
                f"{origin}: field {entry.name!r} at offset {entry.offset} does not fit in point_step {point_step}"
            )
        if entry.name in names:
            raise BagError(f"{origin}: field {entry.name!r} appears twice")
        names.append(entry.name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(int(entry.offset))
    dtype: np.dtype[np.void] = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    if len(_DTYPES) >= 64:
        _DTYPES.clear()
    _DTYPES[key] = dtype
    return dtype


def cloud_array(message: Any, *, origin: str) -> npt.NDArray[np.void]:
    """Zero-copy (height, width) structured view of a PointCloud2's bytes.

    Rows are ``row_step`` bytes apart, so row padding is skipped, not copied.

    Raises:
        BagError: the byte count does not match height, width, point_step and row_step.
    """
    height, width = int(message.height), int(message.width)
    point_step, row_step = int(message.point_step), int(message.row_step)
    dtype = cloud_dtype(message.fields, point_step, bigendian=bool(message.is_bigendian), origin=origin)
    data = np.asarray(message.data, dtype=np.uint8) if not isinstance(message.data, bytes) else message.data
    if height == 0 or width == 0:
        return np.zeros((0, 0), dtype=dtype)
    row_step = row_step or width * point_step
    if row_step < width * point_step:
        raise BagError(f"{origin}: row_step {row_step} is shorter than width {width} x point_step {point_step}")
    needed = (height - 1) * row_step + width * point_step
    if len(data) < needed:
        raise BagError(f"{origin}: cloud of {height}x{width} points needs {needed} bytes, message has {len(data)}")
    view: npt.NDArray[np.void] = np.ndarray(
        shape=(height, width), dtype=dtype, buffer=data, offset=0, strides=(row_step, point_step)
    )
    return view


def _first(array: npt.NDArray[Any], name: str) -> npt.NDArray[Any]:
    values = array[name]
    return values[..., 0] if values.ndim > array.ndim else values


@dataclass(frozen=True)
class BeamTable:
    """What is needed to find a point's (ring, destaggered column) from its coordinates.

    Angles follow the Ouster convention: ``altitude_deg`` per row (0 = top),
    ``azimuth_deg`` per row, ``pixel_shift_by_row`` for destaggering, ``lidar_to_sensor``
    4x4 in metres and the radial beam-origin offset in metres.
    """

    altitude_deg: npt.NDArray[np.float64]
    azimuth_deg: npt.NDArray[np.float64]
    pixel_shift_by_row: npt.NDArray[np.int64]
    columns_per_frame: int
    lidar_to_sensor: npt.NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    beam_origin_offset_m: float = 0.0

    @classmethod
    def from_sensor_info(cls, info: SensorInfo) -> BeamTable:
        """The beam table of an Ouster sensor's metadata (transforms converted to metres)."""
        lidar_to_sensor = np.array(info.lidar_to_sensor_transform, dtype=np.float64)
        lidar_to_sensor[:3, 3] /= 1000.0
        return cls(
            altitude_deg=np.asarray(info.beam_altitude_deg, dtype=np.float64),
            azimuth_deg=np.asarray(info.beam_azimuth_deg, dtype=np.float64),
            pixel_shift_by_row=np.asarray(info.pixel_shift_by_row, dtype=np.int64),
            columns_per_frame=int(info.columns_per_frame),
            lidar_to_sensor=lidar_to_sensor,
            beam_origin_offset_m=float(info.beam_to_lidar_transform[0, 3]) / 1000.0,
        )

    def ring_column(
        self,
        x: npt.NDArray[Any],
        y: npt.NDArray[Any],
        z: npt.NDArray[Any],
        ring: npt.NDArray[Any] | None = None,
    ) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
        """Beam row (nearest altitude unless ``ring`` is given) and destaggered column of sensor-frame points."""
        xyz = np.stack([x, y, z], axis=1).astype(np.float64)
        sensor_to_lidar = np.linalg.inv(self.lidar_to_sensor)
        lidar = xyz @ sensor_to_lidar[:3, :3].T + sensor_to_lidar[:3, 3]
        encoder = np.arctan2(lidar[:, 1], lidar[:, 0])
        azimuth_rad = np.deg2rad(self.azimuth_deg)
        known = None if ring is None else np.minimum(ring.astype(np.intp), len(self.altitude_deg) - 1)
        rows = np.zeros(len(xyz), dtype=np.intp) if known is None else known
        for _ in range(2):  # the beam origin offset points along the encoder angle: refine once
            bx = lidar[:, 0] - self.beam_origin_offset_m * np.cos(encoder)
            by = lidar[:, 1] - self.beam_origin_offset_m * np.sin(encoder)
            if known is None:
                elevation = np.rad2deg(np.arctan2(lidar[:, 2], np.hypot(bx, by)))
                rows = np.argmin(np.abs(elevation[:, None] - self.altitude_deg[None, :]), axis=1)
            encoder = np.arctan2(by, bx) + azimuth_rad[rows]
        width = self.columns_per_frame
        measurement = np.rint(width * (1.0 - encoder / (2 * np.pi))).astype(np.int64) % width
        column = (measurement + self.pixel_shift_by_row[rows]) % width
        return rows.astype(np.uint16), column.astype(np.uint16)


#: Valid points are copied out in blocks of this many: one block's gathered records stay
#: in the CPU cache while every column is read from them.
BLOCK_POINTS = 16384


@dataclass(frozen=True)
class ValidPoints:
    """The valid points of one cloud, found but not copied: the message's points and their flat indices.

    ``flat`` views the message bytes (a copy only when rows carry padding); the canonical
    columns are built by :func:`build_columns`, for one cloud or for a pair of returns.
    Unless ``checked``, the index was screened on x and range only (two passes over the
    message bytes instead of four) and y and z are tested on the gathered records.
    """

    flat: npt.NDArray[np.void]
    index: npt.NDArray[np.intp]
    height: int
    width: int
    stamp_ns: int
    names: frozenset[str]
    checked: bool = True

    def __len__(self) -> int:
        return len(self.index)

    @property
    def organized(self) -> bool:
        """Rows are beams (``height`` > 1): ring and column come from the point's position."""
        return self.height > 1


def select_points(message: Any, *, origin: str) -> ValidPoints:
    """The points of a PointCloud2 with finite coordinates and a return (range > 0, or not at the origin).

    Raises:
        BagError: the cloud has no x, y, z or its bytes do not match its layout.
    """
    array = cloud_array(message, origin=origin)
    names = frozenset(array.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise BagError(f"{origin}: cloud has no x, y, z fields (fields: {sorted(names)})")
    stamp_ns = int(message.header.stamp.sec) * _NS_PER_S + int(message.header.stamp.nanosec)
    x = _first(array, "x")
    valid = np.isfinite(x)
    if "range" in names:  # a NaN point has a zero range: y and z are left to the gathered records
        valid &= _first(array, "range") > 0
    else:
        y, z = _first(array, "y"), _first(array, "z")
        valid &= np.isfinite(y)
        valid &= np.isfinite(z)
        valid &= (x != 0) | (y != 0) | (z != 0)
    height, width = array.shape
    flat = array.reshape(-1)
    return ValidPoints(flat, np.flatnonzero(valid), height, width, stamp_ns, names, checked="range" not in names)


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

    Positions (in ``points``) of screened points whose y or z is not finite go to ``invalid``.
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
        x, y, z = _first(records, "x"), _first(records, "y"), _first(records, "z")
        for name, values in (("x", x), ("y", y), ("z", z)):
            np.copyto(points[name][a:b], values, casting="unsafe")
        if not valid.checked:  # on the contiguous copies when they hold the same values
            finite = np.isfinite(points["y"][a:b] if y.dtype == np.float32 else y)
            finite &= np.isfinite(points["z"][a:b] if z.dtype == np.float32 else z)
            if not finite.all():
                invalid.append(a + np.flatnonzero(~finite))
        _times_into(points["t_ns"][a:b], records, names, valid.stamp_ns, time_shift_ns)
        _range_into(points["range_mm"][a:b], records, names, (x, y, z))
        for column, source in sources:
            if source is None:
                points[column][a:b] = 0
            else:
                _cast_into(points[column][a:b], _first(records, source))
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
        np.copyto(out, _first(records, "time_sec"), casting="unsafe")
        out *= np.int64(_NS_PER_S)
        out += _first(records, "time_nsec").astype(np.int64)
        out += np.int64(shift_ns)
        return
    for name in ("t", "time", "time_offset", "timestamp"):
        if name not in names:
            continue
        values = _first(records, name)
        if values.dtype.kind in "iu":
            np.copyto(out, values, casting="unsafe")
        else:
            np.copyto(out, np.rint(values.astype(np.float64) * _NS_PER_S), casting="unsafe")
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
        values = _first(records, "range")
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
    ring = _cast(_first(records, "ring"), np.dtype(np.uint16)) if "ring" in names else None
    if beam_table is not None:
        xyz = _first(records, "x"), _first(records, "y"), _first(records, "z")
        return beam_table.ring_column(*xyz, ring)
    if ring is not None:
        return ring, unknown
    return unknown, unknown.copy()
