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
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import BagError
from dustdata.frame import LABEL_UNLABELED, POINT_COLUMNS, UNKNOWN_INDEX

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from dustdata.sources.ouster import SensorInfo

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


def cloud_dtype(fields: Sequence[Any], point_step: int, *, bigendian: bool, origin: str) -> np.dtype[np.void]:
    """Structured dtype of one point: named fields at their offsets, ``itemsize`` = ``point_step``.

    Raises:
        BagError: unknown datatype, a field outside the point, or a repeated name.
    """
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
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})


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


@dataclass(frozen=True)
class _Valid:
    """The valid points of a cloud, gathered once into contiguous records.

    One gather of whole records is cheaper than masking every field of the
    strided message view; calling it with a field name returns that field.
    """

    records: npt.NDArray[Any]
    index: npt.NDArray[np.intp]
    width: int
    organized: bool

    @classmethod
    def of(cls, array: npt.NDArray[Any], mask: npt.NDArray[np.bool_]) -> _Valid:
        """Gather the records where ``mask`` is set, in row-major order."""
        index = np.flatnonzero(mask)
        flat = array.reshape(-1)  # a copy only when rows carry padding
        return cls(np.take(flat, index), index, array.shape[1], array.shape[0] > 1)

    def subset(self, keep: npt.NDArray[np.bool_]) -> _Valid:
        """Only the gathered records where ``keep`` is set."""
        return _Valid(self.records[keep], self.index[keep], self.width, self.organized)

    def __call__(self, name: str) -> npt.NDArray[Any]:
        selected: npt.NDArray[Any] = _first(self.records, name)
        return selected


def _point_times(pick: _Valid, names: set[str], stamp_ns: int, n_points: int) -> npt.NDArray[np.int64]:
    """Absolute per-point times (ns) in the header stamp's clock."""
    if "time_sec" in names and "time_nsec" in names:
        seconds = pick("time_sec").astype(np.int64)
        absolute: npt.NDArray[np.int64] = seconds * _NS_PER_S + pick("time_nsec").astype(np.int64)
        return absolute
    for name in ("t", "time", "time_offset", "timestamp"):
        if name not in names:
            continue
        values = pick(name)
        offset: npt.NDArray[np.int64]
        if values.dtype.kind in "iu":
            offset = values.astype(np.int64)
        else:
            offset = np.rint(values.astype(np.float64) * _NS_PER_S).astype(np.int64)
        return offset if name == "timestamp" else offset + stamp_ns
    return np.full(n_points, stamp_ns, dtype=np.int64)


def _range_mm(pick: _Valid, names: set[str], x: Any, y: Any, z: Any) -> npt.NDArray[np.uint32]:
    if "range" in names:
        values = pick("range")
        if values.dtype.kind in "iu":
            ranges: npt.NDArray[np.uint32] = values.astype(np.uint32)
            return ranges
        metres = values.astype(np.float64)
    else:
        metres = np.sqrt(x.astype(np.float64) ** 2 + y.astype(np.float64) ** 2 + z.astype(np.float64) ** 2)
    millimetres: npt.NDArray[np.uint32] = np.rint(np.clip(metres * 1000.0, 0, 2**32 - 1)).astype(np.uint32)
    return millimetres


def _cast(values: npt.NDArray[Any], dtype: np.dtype[Any]) -> npt.NDArray[Any]:
    if dtype.kind in "iu" and values.dtype.kind == "f":
        info = np.iinfo(dtype)
        clipped: npt.NDArray[Any] = np.rint(np.clip(values, info.min, info.max)).astype(dtype)
        return clipped
    cast: npt.NDArray[Any] = np.ascontiguousarray(values, dtype=dtype)
    return cast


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
    array = cloud_array(message, origin=origin)
    names = set(array.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise BagError(f"{origin}: cloud has no x, y, z fields (fields: {sorted(names)})")
    stamp_ns = int(message.header.stamp.sec) * _NS_PER_S + int(message.header.stamp.nanosec)
    # Two passes: a cheap screen over the strided message view (x and range), then
    # the full test over the gathered records, which are far fewer bytes to touch.
    screen = np.isfinite(_first(array, "x"))
    if "range" in names:
        screen &= _first(array, "range") > 0
    pick = _Valid.of(array, screen)
    px, py, pz = pick("x"), pick("y"), pick("z")
    valid = np.isfinite(py) & np.isfinite(pz)
    if "range" not in names:
        valid &= (px != 0) | (py != 0) | (pz != 0)
    if not valid.all():
        pick = pick.subset(valid)
        px, py, pz = pick("x"), pick("y"), pick("z")
    n_points = len(px)
    points: dict[str, npt.NDArray[Any]] = {
        "x": px.astype(np.float32),
        "y": py.astype(np.float32),
        "z": pz.astype(np.float32),
        "t_ns": _point_times(pick, names, stamp_ns, n_points) + np.int64(time_shift_ns),
        "range_mm": _range_mm(pick, names, px, py, pz),
        "echo": np.full(n_points, echo, dtype=np.uint8),
        "label": np.full(n_points, LABEL_UNLABELED, dtype=np.uint8),
        "label_source": np.zeros(n_points, dtype=np.uint8),
    }
    for column, aliases in FIELD_ALIASES.items():
        source = next((alias for alias in aliases if alias in names), None)
        dtype = POINT_COLUMNS[column]
        points[column] = np.zeros(n_points, dtype) if source is None else _cast(pick(source), dtype)
    points["ring"], points["column"] = _ring_column(pick, names, (px, py, pz), beam_table)
    return points


def _ring_column(
    pick: _Valid,
    names: set[str],
    xyz: tuple[npt.NDArray[Any], npt.NDArray[Any], npt.NDArray[Any]],
    beam_table: BeamTable | None,
) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
    if pick.organized:
        rows, columns = np.divmod(pick.index, pick.width)
        return rows.astype(np.uint16), columns.astype(np.uint16)
    n_points = len(xyz[0])
    unknown = np.full(n_points, UNKNOWN_INDEX, dtype=np.uint16)
    ring = _cast(pick("ring"), np.dtype(np.uint16)) if "ring" in names else None
    if beam_table is not None:
        return beam_table.ring_column(*xyz, ring)
    if ring is not None:
        return ring, unknown
    return unknown, unknown.copy()
