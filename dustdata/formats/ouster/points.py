"""Ouster geometry: where each pixel's ray points (the XYZ look-up table), and destaggering.

A sweep arrives staggered: each beam fires at its own azimuth offset, so a
column of the sweep is one measurement id, not one image column. These tables
turn ranges into points and staggered sweeps into the vendor's image layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo


@dataclass(frozen=True)
class XYZLut:
    """Per-pixel unit directions and offsets in the sensor frame (metres).

    ``xyz = range_m * direction + offset``, following Ouster's documented
    range-to-XYZ model: beam angles, the beam origin's offset from the lidar
    origin, then the lidar-to-sensor transform. Arrays are (H, W, 3) in the
    staggered layout (column = measurement id) and, as ``*_destaggered``, in
    the image layout.
    """

    direction: npt.NDArray[np.float64]
    offset: npt.NDArray[np.float64]

    @classmethod
    def from_info(cls, info: SensorInfo) -> XYZLut:
        """Compute the table for a sensor."""
        width = info.columns_per_frame
        beam_to_lidar = info.beam_to_lidar_transform
        beam_offset_mm = math.hypot(beam_to_lidar[0, 3], beam_to_lidar[2, 3])
        encoder = 2.0 * np.pi * (1.0 - np.arange(width, dtype=np.float64) / width)
        azimuth = -np.deg2rad(info.beam_azimuth_deg)
        altitude = np.deg2rad(info.beam_altitude_deg)
        angle = encoder[None, :] + azimuth[:, None]
        cos_altitude = np.cos(altitude)[:, None]
        direction = np.stack(
            [
                np.cos(angle) * cos_altitude,
                np.sin(angle) * cos_altitude,
                np.broadcast_to(np.sin(altitude)[:, None], angle.shape),
            ],
            axis=-1,
        )
        offset = (
            np.stack(
                [
                    np.broadcast_to(beam_to_lidar[0, 3] * np.cos(encoder)[None, :], angle.shape),
                    np.broadcast_to(beam_to_lidar[0, 3] * np.sin(encoder)[None, :], angle.shape),
                    np.broadcast_to(np.full((1, width), beam_to_lidar[2, 3]), angle.shape),
                ],
                axis=-1,
            )
            - direction * beam_offset_mm
        )
        rotation = info.lidar_to_sensor_transform[:3, :3]
        translation = info.lidar_to_sensor_transform[:3, 3]
        direction = direction @ rotation.T
        offset = (offset @ rotation.T + translation) / 1000.0
        return cls(direction=direction, offset=offset)


def destagger_index(info: SensorInfo) -> npt.NDArray[np.int64]:
    """For each image pixel (row, column), the measurement id it came from."""
    width = info.columns_per_frame
    image_column = np.arange(width, dtype=np.int64)[None, :]
    return (image_column - info.pixel_shift_by_row[:, None]) % width


def destagger(info: SensorInfo, image: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Move a staggered (H, W, ...) image into the vendor's destaggered layout."""
    index = destagger_index(info)
    if image.ndim == 3:
        return np.take_along_axis(image, index[:, :, None], axis=1)
    return np.take_along_axis(image, index, axis=1)
