"""What ouster-sdk 1.0.1 assumes for the metadata keys old and reduced metadata leave out.

FW 1.x sensors wrote no ``data_format``; the reduced sensor config some tools
save holds only the beam angle tables and ``lidar_mode``. The vendor reads
both with the values below (found by reading such files with its
``SensorInfo``; ``tests/test_ouster_profiles.py`` compares them), and so does
:mod:`dustdata.formats.ouster.metadata`, naming each value it assumed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

#: The profile of sensors that predate UDP profiles (FW < 2.2).
PROFILE = "LEGACY"
#: Columns per lidar packet before the sensor made it configurable.
COLUMNS_PER_PACKET = 16
#: ``lidar_origin_to_beam_origin_mm`` by product line (``prod_line`` prefix).
BEAM_ORIGIN_MM_BY_PRODUCT: dict[str, float] = {"OS-0-": 27.67, "OS-1-": 15.806, "OS-2-": 13.762}
#: ... and for any other product line (OS-DOME, unknown or none).
BEAM_ORIGIN_MM = 12.163
#: ``lidar_to_sensor_transform``: the lidar frame turned half a turn about z, 36.18 mm below the sensor's origin.
LIDAR_TO_SENSOR: tuple[tuple[float, ...], ...] = (
    (-1.0, 0.0, 0.0, 0.0),
    (0.0, -1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 36.18),
    (0.0, 0.0, 0.0, 1.0),
)
#: Rows of the FW 1.x stagger table; rows below it are not shifted.
SHIFT_TABLE_ROWS = 64


def beam_origin_mm(prod_line: str) -> float:
    """The beam origin's offset from the lidar origin of a product line, in millimetres."""
    for prefix, offset_mm in BEAM_ORIGIN_MM_BY_PRODUCT.items():
        if prod_line.startswith(prefix):
            return offset_mm
    return BEAM_ORIGIN_MM


def pixel_shift_by_row(pixels: int, columns: int) -> npt.NDArray[np.int64]:
    """The FW 1.x stagger: rows shifted by 18, 12, 6 and 0 columns of 1024, in turn, for the first 64 rows."""
    row = np.arange(pixels, dtype=np.int64)
    shift = 3 * (3 - row % 4) * columns // 512
    shift[row >= SHIFT_TABLE_ROWS] = 0
    return shift


def beam_to_lidar(origin_mm: float) -> npt.NDArray[np.float64]:
    """The beam-to-lidar transform of a beam origin ``origin_mm`` along x from the lidar origin."""
    transform = np.eye(4)
    transform[0, 3] = origin_mm
    return transform
