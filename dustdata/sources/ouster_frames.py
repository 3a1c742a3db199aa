"""Ouster sweeps as Frames: zero ranges dropped, XYZ, destaggered indices.

Every profile's returns fill the same point columns: ``intensity`` is SIGNAL
where the profile has it, else reflectivity; ``ambient`` is NEAR_IR, zero in
profiles without it. The window, zone and colour fields some profiles carry
have no point column and are dropped (they stay readable in a
:class:`~dustdata.formats.ouster.sweeps.RawSweep`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dustdata.errors import MetadataError
from dustdata.formats.ouster import returns
from dustdata.formats.ouster.points import XYZLut
from dustdata.formats.ouster.profiles import PixelField
from dustdata.formats.ouster.sweeps import PacketGrouper, SweepAssembler, SweepStats
from dustdata.frame import LABEL_UNLABELED, POINT_COLUMNS, Frame

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.formats.ouster.packets import Packet
    from dustdata.formats.ouster.profiles import Profile
    from dustdata.formats.ouster.sweeps import RawSweep


#: What a field a profile lacks reads as: no bits, zero.
_ABSENT = PixelField("ABSENT", 0, 0, np.dtype(np.uint16))


@dataclass(frozen=True)
class _EchoFields:
    """The pixel fields one return is read from."""

    range: PixelField
    reflectivity: PixelField
    intensity: PixelField  # SIGNAL where the profile has it, else reflectivity


@dataclass(frozen=True)
class FrameBuilder:
    """Turns staggered sweeps into Frames: drop zero ranges, XYZ, destaggered indices.

    Per-pixel tables give each return its destaggered image column and its
    XYZ ray (the sweep's layout gives its pixel words); the field specs say
    where each field sits in the pixel words. Points are ordered by echo,
    then as measured (column by column, beams top to bottom).
    """

    info: SensorInfo
    spec: npt.NDArray[np.int64]  # (echo, range/reflectivity/intensity/near-IR, word/bit/mask/shift)
    column: npt.NDArray[np.uint16]  # pixel -> destaggered image column
    beam: npt.NDArray[np.uint16]  # pixel -> ring
    geometry: npt.NDArray[np.float32]  # (W * H, 8): unit direction x, y, z (per mm), offset x, y, z (metres), 0, 0
    geometry_columns: npt.NDArray[np.float32]  # (6, W * H): the same, a column each

    @classmethod
    def from_info(cls, info: SensorInfo) -> FrameBuilder:
        """Precompute the per-pixel look-up tables of a sensor."""
        profile = info.profile
        echoes = [("RANGE", "REFLECTIVITY", "SIGNAL")]
        if profile.dual:
            echoes.append(("RANGE2", "REFLECTIVITY2", "SIGNAL2"))
        echo_fields = tuple(
            _EchoFields(
                range=_field(profile, range_name),
                reflectivity=_field(profile, reflectivity_name),
                intensity=profile.field(signal_name) or _field(profile, reflectivity_name),
            )
            for range_name, reflectivity_name, signal_name in echoes
        )
        lut = XYZLut.from_info(info)
        height, width = info.pixels_per_column, info.columns_per_frame
        # (W, H): measurement id by beam, the arrival layout.
        column = (np.arange(width)[:, None] + info.pixel_shift_by_row[None, :]) % width
        ring = np.broadcast_to(np.arange(height, dtype=np.uint16), (width, height))
        # The LUT is (H, W, 3) staggered: written transposed into the arrival layout, in float32 (computed in
        # float64, then rounded, as ever).
        geometry = np.zeros((width * height, 8), dtype=np.float32)
        pixels = geometry.reshape(width, height, 8)
        np.divide(lut.direction.transpose(1, 0, 2), 1000.0, out=pixels[:, :, :3])
        pixels[:, :, 3:6] = lut.offset.transpose(1, 0, 2)
        near_ir = profile.field("NEAR_IR") or _ABSENT
        spec = [
            [
                returns.field_spec(pixel_field)
                for pixel_field in (fields.range, fields.reflectivity, fields.intensity, near_ir)
            ]
            for fields in echo_fields
        ]
        return cls(
            info=info,
            spec=np.array(spec, dtype=np.int64),
            column=column.astype(np.uint16).reshape(-1),
            beam=ring.reshape(-1),
            geometry=geometry,
            geometry_columns=np.ascontiguousarray(geometry[:, :6].T),
        )

    def build(self, sweep: RawSweep, recording: str, frame: int) -> Frame:
        """The Frame of one sweep: every return with range > 0 of both echoes.

        Returns are taken in the order (echo, measurement id, beam), which is
        the order they were measured in (:mod:`dustdata.formats.ouster.returns`).
        """
        valid = sweep.valid
        words = returns.SweepWords(
            pixels=sweep.layout.pixel_words(sweep.data),
            valid=valid,
            timestamp=sweep.timestamp.astype(np.int64),
            height=self.info.pixels_per_column,
            geometry=self.geometry,
            geometry_columns=self.geometry_columns,
            image_column=self.column,
            beam=self.beam,
        )
        points = returns.decode_points(words, self.spec, POINT_COLUMNS)
        count = len(points["x"])
        points |= {
            "label": np.full(count, LABEL_UNLABELED, dtype=np.uint8),
            "label_source": np.zeros(count, dtype=np.uint8),
        }
        times = sweep.timestamp[valid]
        return Frame(
            recording=recording,
            frame=frame,
            frame_id=sweep.frame_id,
            t_start_ns=int(times.min()) if len(times) else 0,
            t_end_ns=int(times.max()) if len(times) else 0,
            points={name: points[name] for name in POINT_COLUMNS if name != "frame"},
            complete=sweep.complete,
            coord_frame="os_sensor",
        )


def _field(profile: Profile, name: str) -> PixelField:
    pixel_field = profile.field(name)
    if pixel_field is None:
        msg = f"profile {profile.name} has no {name} field"
        raise MetadataError(msg)
    return pixel_field


def frames_from_packets(
    info: SensorInfo,
    packets: Iterable[Packet],
    recording: str,
    *,
    keep_partial: bool = False,
    stats: SweepStats | None = None,
) -> Iterator[Frame]:
    """Decode a stream of lidar packets into Frames, sweep by sweep."""
    stats = stats if stats is not None else SweepStats()
    groups = PacketGrouper(info, stats).groups(packets)
    return frames_from_groups(info, groups, recording, keep_partial=keep_partial, stats=stats)


def frames_from_groups(
    info: SensorInfo,
    groups: Iterable[tuple[int, list[Packet]]],
    recording: str,
    *,
    keep_partial: bool = False,
    stats: SweepStats | None = None,
) -> Iterator[Frame]:
    """Decode sweeps' packet groups (from :class:`PacketGrouper`) into Frames."""
    builder = FrameBuilder.from_info(info)
    sweeps = SweepAssembler(info, keep_partial=keep_partial, stats=stats).sweeps(groups)
    for index, sweep in enumerate(sweeps):
        yield builder.build(sweep, recording, index)


def sweeps_from_packets(
    info: SensorInfo, packets: Iterable[Packet], *, keep_partial: bool = False, stats: SweepStats | None = None
) -> Iterator[RawSweep]:
    """Staggered sweeps of a packet stream (what the vendor digests hash)."""
    stats = stats if stats is not None else SweepStats()
    groups = PacketGrouper(info, stats).groups(packets)
    return SweepAssembler(info, keep_partial=keep_partial, stats=stats).sweeps(groups)
