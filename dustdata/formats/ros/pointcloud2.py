"""``sensor_msgs/PointCloud2`` layouts: a structured view of the points, the valid ones, beam indices.

The layout is always built from the message's own field list (offsets, padding up to
``point_step``, ``row_step`` between rows, byte order, ``count`` > 1), so ouster-ros'
original, ``xyzir`` and ``native`` point types, Velodyne- and Luminar-style clouds all
read through one structured numpy view of the message bytes (no copy). Points with a
non-finite coordinate or zero range are not valid (:func:`select_points`).

Ring and column: an organized cloud (``height`` > 1, as ouster-ros publishes) gives
ring = row and column = column. An unorganized cloud takes ``ring`` from a ``ring`` field
and derives what is missing from elevation and azimuth against the sensor's beam table
when one is given (:class:`BeamTable`). Mapping the fields onto point columns is the
bag source's (:mod:`dustdata.sources.rosbag.columns`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import BagError
from dustdata.formats.ros.messages import POINTFIELD_KINDS, stamp_ns

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo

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


def field_values(array: npt.NDArray[Any], name: str) -> npt.NDArray[Any]:
    """The values of field ``name`` of structured points (its first element when ``count`` > 1)."""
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
class ValidPoints:
    """The valid points of one cloud, found but not copied: the message's points and their flat indices.

    ``flat`` views the message bytes (a copy only when rows carry padding); the point
    columns are built from it later, for one cloud or for a pair of returns.
    Unless ``checked``, the index was screened on the range only (one pass over the
    message bytes instead of four) and x, y and z are tested on the gathered records.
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
    if "range" in names:  # a NaN point has a zero range: x, y and z are left to the gathered records
        valid = field_values(array, "range") > 0
    else:
        x, y, z = field_values(array, "x"), field_values(array, "y"), field_values(array, "z")
        valid = np.isfinite(x)
        valid &= np.isfinite(y)
        valid &= np.isfinite(z)
        valid &= (x != 0) | (y != 0) | (z != 0)
    height, width = array.shape
    flat = array.reshape(-1)
    stamp = stamp_ns(message.header.stamp)
    return ValidPoints(flat, np.flatnonzero(valid), height, width, stamp, names, checked="range" not in names)
