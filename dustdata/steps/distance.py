"""Distance filtering: the range window and the robot-body crop box.

Returns nearer than ``min_range_m`` are the sensor window and mount, beyond
``max_range_m`` they are too sparse to label; a crop box in the sensor frame
removes the vehicle carrying a moving sensor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame


@dataclass(frozen=True, slots=True)
class CropBox:
    """Axis-aligned box in the sensor frame whose points are dropped (the robot body)."""

    min_xyz: tuple[float, float, float]
    max_xyz: tuple[float, float, float]


def distance_mask(
    frame: Frame, min_range_m: float, max_range_m: float, crop_box: CropBox | None
) -> npt.NDArray[np.bool_]:
    """True for points inside the range window and outside the crop box."""
    range_mm = frame.points["range_mm"]
    keep = (range_mm >= round(min_range_m * 1000.0)) & (range_mm <= round(max_range_m * 1000.0))
    if crop_box is not None:
        inside = np.ones(frame.n_points, dtype=bool)
        for axis, low, high in zip("xyz", crop_box.min_xyz, crop_box.max_xyz, strict=True):
            values = frame.points[axis]
            inside &= (values >= low) & (values <= high)
        keep &= ~inside
    return keep


def filter_distance(
    frame: Frame,
    min_range_m: float,
    max_range_m: float,
    crop_box: CropBox | None,
    chosen: npt.NDArray[np.bool_] | None = None,
) -> Frame:
    """Drop points outside ``[min_range_m, max_range_m]`` or inside ``crop_box``.

    ``chosen``: only these points are candidates (an earlier step's mask, such as the
    echo merge's), so that the frame is copied once for both steps.
    """
    keep = distance_mask(frame, min_range_m, max_range_m, crop_box)
    return frame.select(keep if chosen is None else keep & chosen)
