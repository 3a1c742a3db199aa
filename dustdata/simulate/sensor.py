"""The simulated Ouster sensor: real OS0 beam intrinsics, a chosen mode and profile, and its rays.

The metadata JSON written next to a simulated capture is the real OS0
metadata from ``../shared/data/ouster/`` with only the lidar mode, UDP profile
and column stagger changed, so the simulated beams are the real sensor's. The
rays come from the decoder's own :class:`~dustdata.formats.ouster.points.XYZLut`, so
a simulated range decodes to exactly the point that was ray traced.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import DustdataError
from dustdata.formats.ouster.metadata import parse_metadata_text
from dustdata.formats.ouster.points import XYZLut, destagger_index
from dustdata.formats.ouster.profiles import LIDAR_MODES, PROFILES

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo

#: Real OS0 metadata files the simulator takes beam intrinsics from, by beam count.
REAL_METADATA = {
    32: "OS-0-32-U1_v2.2.0_1024x10.json",
    128: "OS-0-128-U1_v2.3.0_1024x10.json",
}


def default_data_dir() -> Path:
    """``<project root>/../shared/data/ouster``, where the real OS0 metadata lives."""
    return Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ouster"


@dataclass(frozen=True)
class SensorModel:
    """A simulated sensor: its metadata document, decoded info and destaggered rays (metres)."""

    metadata: dict[str, Any]
    info: SensorInfo
    direction: npt.NDArray[np.float64]  # (H, W, 3) unit vectors, sensor frame, destaggered
    offset: npt.NDArray[np.float64]  # (H, W, 3) ray origins, sensor frame, destaggered
    measurement_id: npt.NDArray[np.int64]  # (H, W) measurement column of each image pixel

    @property
    def beams(self) -> int:
        """Pixels per column (rings)."""
        return self.info.pixels_per_column

    @property
    def columns(self) -> int:
        """Columns per sweep."""
        return self.info.columns_per_frame

    @property
    def dual(self) -> bool:
        """Whether the profile carries a second return."""
        return self.info.profile.dual

    @property
    def echoes(self) -> int:
        """Number of returns per pixel the profile carries."""
        return 2 if self.dual else 1

    @property
    def period_ns(self) -> int:
        """Nominal sweep period."""
        return 1_000_000_000 // self.info.frequency_hz

    def metadata_text(self) -> str:
        """The metadata JSON as written next to the capture."""
        return json.dumps(self.metadata, indent=2, sort_keys=True) + "\n"


def make_sensor(
    beams: int,
    mode: str = "1024x10",
    profile: str = "RNG19_RFL8_SIG16_NIR16_DUAL",
    *,
    data_dir: Path | None = None,
    serial: str | None = None,
) -> SensorModel:
    """Build an OS0 with ``beams`` (32 or 128) in ``mode`` with the UDP ``profile``."""
    if beams not in REAL_METADATA:
        raise DustdataError(f"no real OS0 metadata for {beams} beams (have {sorted(REAL_METADATA)})")
    if mode not in LIDAR_MODES:
        raise DustdataError(f"unknown lidar mode {mode!r}")
    if profile not in PROFILES:
        raise DustdataError(f"unknown UDP profile {profile!r}")
    source = (data_dir or default_data_dir()) / REAL_METADATA[beams]
    try:
        real = json.loads(source.read_text(encoding="utf-8"))
    except OSError as error:
        raise DustdataError(f"{source}: cannot read the real OS0 metadata the simulator needs: {error}") from None
    metadata = adapt_metadata(real, mode, profile)
    if serial is not None:
        metadata["prod_sn"] = serial
    info = parse_metadata_text(json.dumps(metadata), f"simulated {REAL_METADATA[beams]}")
    lut = XYZLut.from_info(info)
    index = destagger_index(info)
    direction = np.take_along_axis(lut.direction, index[:, :, None], axis=1)
    offset = np.take_along_axis(lut.offset, index[:, :, None], axis=1)
    return SensorModel(metadata=metadata, info=info, direction=direction, offset=offset, measurement_id=index)


def adapt_metadata(real: dict[str, Any], mode: str, profile: str) -> dict[str, Any]:
    """Real legacy-form metadata changed to ``mode`` and ``profile``; the stagger scales with the width."""
    metadata = copy.deepcopy(real)
    data_format = metadata["data_format"]
    columns, _ = LIDAR_MODES[mode]
    real_columns = int(data_format["columns_per_frame"])
    shift = np.asarray(data_format["pixel_shift_by_row"], dtype=np.float64) * columns / real_columns
    data_format["columns_per_frame"] = columns
    data_format["column_window"] = [0, columns - 1]
    data_format["pixel_shift_by_row"] = [int(value) for value in np.floor(shift)]
    data_format["udp_profile_lidar"] = profile
    metadata["lidar_mode"] = mode
    return metadata
