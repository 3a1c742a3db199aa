"""Ouster sensors: metadata, lidar packet decoding, sweep batching and XYZ.

Decoding is vectorized per sweep: packets are only peeked at (frame id) while
they stream in, and a sweep's packets are decoded together with numpy once the
sweep is closed. Images are kept in the sensor's *staggered* layout (column =
measurement id) until the sweep becomes a :class:`~dustdata.frame.Frame`, where
they are destaggered and turned into points.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import MetadataError, PacketError
from dustdata.frame import LABEL_UNLABELED, POINT_COLUMNS, Frame
from dustdata.sources import kernels
from dustdata.sources.ouster_profiles import (
    FRAME_ID_MODULUS,
    LIDAR_MODES,
    PACKET_HEADER_FIELDS,
    PROFILES,
    PixelField,
    Profile,
    header_field,
    packet_size,
)

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Mapping

    import numpy.typing as npt

#: One lidar packet's bytes: a copy, or a view of a mapped capture.
Packet = bytes | memoryview


@dataclass(frozen=True)
class SensorInfo:
    """What the metadata JSON says about a sensor, normalised over both JSON forms."""

    origin: str
    prod_line: str
    prod_sn: str
    firmware: str
    initialization_id: int | None
    lidar_mode: str
    columns_per_frame: int
    frequency_hz: int
    columns_per_packet: int
    pixels_per_column: int
    column_window: tuple[int, int]
    pixel_shift_by_row: npt.NDArray[np.int64]
    profile: Profile
    beam_altitude_deg: npt.NDArray[np.float64]
    beam_azimuth_deg: npt.NDArray[np.float64]
    beam_to_lidar_transform: npt.NDArray[np.float64]
    lidar_to_sensor_transform: npt.NDArray[np.float64]
    udp_port_lidar: int | None
    udp_port_imu: int | None
    header_type: str
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @property
    def packet_size(self) -> int:
        """Bytes of one lidar packet."""
        return packet_size(self.profile, self.pixels_per_column, self.columns_per_packet)

    @property
    def window_columns(self) -> npt.NDArray[np.int64]:
        """Measurement ids inside the column window (the window may wrap)."""
        first, last = self.column_window
        width = self.columns_per_frame
        count = (last - first) % width + 1
        return (first + np.arange(count, dtype=np.int64)) % width

    @property
    def packets_per_frame(self) -> int:
        """Lidar packets that make a whole sweep."""
        return math.ceil(len(self.window_columns) / self.columns_per_packet)

    def describe(self) -> str:
        """One line naming sensor, firmware, profile and mode."""
        return (
            f"{self.prod_line} sn {self.prod_sn}, firmware {self.firmware}, profile {self.profile.name}, "
            f"mode {self.lidar_mode} ({self.pixels_per_column} x {self.columns_per_frame})"
        )


def _require(mapping: Mapping[str, Any], key: str, origin: str, where: str = "") -> Any:
    if not isinstance(mapping, dict) or key not in mapping:
        raise MetadataError(f"{origin}: malformed metadata: missing key {where}{key}")
    return mapping[key]


def _matrix(values: Any, origin: str, key: str) -> npt.NDArray[np.float64]:
    try:
        matrix = np.asarray(values, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError) as error:
        raise MetadataError(f"{origin}: malformed metadata: {key} is not a 4x4 matrix") from error
    return matrix


def parse_metadata(path: Path) -> SensorInfo:
    """Read an Ouster metadata JSON file (legacy flat or current nested form)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MetadataError(f"{path}: metadata file not found") from None
    except (OSError, UnicodeDecodeError) as error:
        raise MetadataError(f"{path}: cannot read metadata: {error}") from None
    return parse_metadata_text(text, str(path))


def parse_metadata_text(text: str, origin: str) -> SensorInfo:
    """Parse metadata JSON text; ``origin`` names it in errors."""
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise MetadataError(f"{origin}: metadata is not JSON: {error.msg} at line {error.lineno}") from None
    if not isinstance(document, dict):
        raise MetadataError(f"{origin}: metadata is not a JSON object")
    try:
        if "sensor_info" in document or "lidar_data_format" in document:
            return _parse_nested(document, origin)
        return _parse_legacy(document, origin)
    except (TypeError, ValueError, AttributeError, IndexError, KeyError, OverflowError) as error:
        # A value of the wrong type somewhere the checks below do not name: still one line.
        raise MetadataError(f"{origin}: malformed metadata: {error}") from None


def _positive_int(mapping: Mapping[str, Any], key: str, origin: str, where: str) -> int:
    value = _require(mapping, key, origin, where)
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise MetadataError(f"{origin}: malformed metadata: {where}{key} must be a positive integer, not {value!r}")
    return value


def _parse_nested(document: dict[str, Any], origin: str) -> SensorInfo:
    sensor = _require(document, "sensor_info", origin)
    data_format = _require(document, "lidar_data_format", origin)
    beams = _require(document, "beam_intrinsics", origin)
    config = document.get("config_params", {})
    intrinsics = document.get("lidar_intrinsics", {})
    mode = config.get("lidar_mode") or _mode_from_format(data_format, origin)
    return _build(
        origin=origin,
        raw=document,
        prod_line=str(sensor.get("prod_line", "unknown")),
        prod_sn=str(sensor.get("prod_sn", "")),
        firmware=str(sensor.get("image_rev") or sensor.get("build_rev", "unknown")),
        initialization_id=sensor.get("initialization_id"),
        lidar_mode=mode,
        data_format=data_format,
        format_where="lidar_data_format.",
        profile_name=data_format.get("udp_profile_lidar") or config.get("udp_profile_lidar") or "LEGACY",
        altitude=_require(beams, "beam_altitude_angles", origin, "beam_intrinsics."),
        azimuth=_require(beams, "beam_azimuth_angles", origin, "beam_intrinsics."),
        beam_to_lidar=beams.get("beam_to_lidar_transform"),
        beam_origin_mm=beams.get("lidar_origin_to_beam_origin_mm"),
        lidar_to_sensor=intrinsics.get("lidar_to_sensor_transform"),
        udp_port_lidar=config.get("udp_port_lidar"),
        udp_port_imu=config.get("udp_port_imu"),
        header_type=data_format.get("header_type"),
    )


def _parse_legacy(document: dict[str, Any], origin: str) -> SensorInfo:
    mode = _require(document, "lidar_mode", origin)
    altitude = _require(document, "beam_altitude_angles", origin)
    data_format = document.get("data_format")
    if data_format is None:
        # FW 1.x: no data_format; geometry follows from the mode and the beam table.
        columns = LIDAR_MODES.get(str(mode), (0, 0))[0]
        data_format = {
            "pixels_per_column": len(altitude),
            "columns_per_frame": columns,
            "columns_per_packet": 16,
            "column_window": [0, max(columns - 1, 0)],
        }
    return _build(
        origin=origin,
        raw=document,
        prod_line=str(document.get("prod_line", "unknown")),
        prod_sn=str(document.get("prod_sn", "")),
        firmware=str(document.get("build_rev") or document.get("image_rev", "unknown")),
        initialization_id=document.get("initialization_id"),
        lidar_mode=mode,
        data_format=data_format,
        format_where="data_format.",
        profile_name=data_format.get("udp_profile_lidar", "LEGACY"),
        altitude=altitude,
        azimuth=_require(document, "beam_azimuth_angles", origin),
        beam_to_lidar=document.get("beam_to_lidar_transform"),
        beam_origin_mm=document.get("lidar_origin_to_beam_origin_mm"),
        lidar_to_sensor=document.get("lidar_to_sensor_transform"),
        udp_port_lidar=document.get("udp_port_lidar"),
        udp_port_imu=document.get("udp_port_imu"),
        header_type=data_format.get("header_type"),
    )


def _mode_from_format(data_format: Mapping[str, Any], origin: str) -> str:
    columns = _require(data_format, "columns_per_frame", origin, "lidar_data_format.")
    return f"{columns}x10"


def _build(
    *,
    origin: str,
    raw: Mapping[str, Any],
    prod_line: str,
    prod_sn: str,
    firmware: str,
    initialization_id: Any,
    lidar_mode: Any,
    data_format: Mapping[str, Any],
    format_where: str,
    profile_name: Any,
    altitude: Any,
    azimuth: Any,
    beam_to_lidar: Any,
    beam_origin_mm: Any,
    lidar_to_sensor: Any,
    udp_port_lidar: Any,
    udp_port_imu: Any,
    header_type: Any,
) -> SensorInfo:
    if str(lidar_mode) not in LIDAR_MODES:
        raise MetadataError(f"{origin}: unknown lidar_mode {lidar_mode!r} (known: {', '.join(LIDAR_MODES)})")
    mode_columns, frequency = LIDAR_MODES[str(lidar_mode)]
    profile = PROFILES.get(str(profile_name))
    if profile is None:
        raise MetadataError(f"{origin}: unsupported udp_profile_lidar {profile_name!r} (known: {', '.join(PROFILES)})")
    if not isinstance(data_format, dict):
        raise MetadataError(f"{origin}: malformed metadata: {format_where.rstrip('.')} is not an object")
    pixels = _positive_int(data_format, "pixels_per_column", origin, format_where)
    columns = _positive_int(data_format, "columns_per_frame", origin, format_where)
    per_packet = _positive_int(data_format, "columns_per_packet", origin, format_where)
    window = data_format.get("column_window", [0, columns - 1])
    if columns != mode_columns:
        raise MetadataError(f"{origin}: columns_per_frame {columns} disagrees with lidar_mode {lidar_mode}")
    altitude_deg = np.asarray(altitude, dtype=np.float64)
    azimuth_deg = np.asarray(azimuth, dtype=np.float64)
    if altitude_deg.shape != (pixels,) or azimuth_deg.shape != (pixels,):
        raise MetadataError(f"{origin}: beam angle tables must have pixels_per_column = {pixels} entries")
    shift = data_format.get("pixel_shift_by_row")
    if shift is None:
        # FW 1.x leaves the stagger implicit in the azimuth offsets.
        shift_by_row = np.rint(-azimuth_deg / 360.0 * columns).astype(np.int64)
    else:
        shift_by_row = np.asarray(shift, dtype=np.int64)
    if shift_by_row.shape != (pixels,):
        raise MetadataError(f"{origin}: {format_where}pixel_shift_by_row must have {pixels} entries")
    if beam_to_lidar is None:
        if beam_origin_mm is None:
            raise MetadataError(f"{origin}: malformed metadata: missing key lidar_origin_to_beam_origin_mm")
        beam_to_lidar_matrix = np.eye(4)
        beam_to_lidar_matrix[0, 3] = float(beam_origin_mm)
    else:
        beam_to_lidar_matrix = _matrix(beam_to_lidar, origin, "beam_to_lidar_transform")
    lidar_to_sensor_matrix = (
        np.eye(4) if lidar_to_sensor is None else _matrix(lidar_to_sensor, origin, "lidar_to_sensor_transform")
    )
    if header_type is None:
        header = "fusa" if profile.name.startswith("FUSA") else profile.header
    else:
        header = "fusa" if str(header_type).upper() == "FUSA" else profile.header
    if header == "fusa" and profile.header != "fusa":
        profile = Profile(profile.name, profile.pixel_bytes, profile.fields, "fusa", profile.dual)
    try:
        window_pair = (int(window[0]), int(window[1]))
    except (TypeError, ValueError, IndexError, KeyError):
        raise MetadataError(f"{origin}: {format_where}column_window must be [first, last]") from None
    if not (0 <= window_pair[0] < columns and 0 <= window_pair[1] < columns):
        raise MetadataError(f"{origin}: {format_where}column_window {list(window_pair)} outside 0..{columns - 1}")
    if not np.all(np.isfinite(altitude_deg)) or not np.all(np.isfinite(azimuth_deg)):
        raise MetadataError(f"{origin}: beam angle tables hold non-finite values")
    return SensorInfo(
        origin=origin,
        prod_line=prod_line,
        prod_sn=prod_sn,
        firmware=firmware,
        initialization_id=None if initialization_id is None else int(initialization_id),
        lidar_mode=str(lidar_mode),
        columns_per_frame=columns,
        frequency_hz=frequency,
        columns_per_packet=per_packet,
        pixels_per_column=pixels,
        column_window=window_pair,
        pixel_shift_by_row=shift_by_row,
        profile=profile,
        beam_altitude_deg=altitude_deg,
        beam_azimuth_deg=azimuth_deg,
        beam_to_lidar_transform=beam_to_lidar_matrix,
        lidar_to_sensor_transform=lidar_to_sensor_matrix,
        udp_port_lidar=None if udp_port_lidar in (None, 0) else int(udp_port_lidar),
        udp_port_imu=None if udp_port_imu in (None, 0) else int(udp_port_imu),
        header_type=header,
        raw=raw,
    )


# --------------------------------------------------------------------------- packets


#: Column header fields: (byte offset in the column, negative from its end; bytes), per header kind.
COLUMN_HEADER_FIELDS: dict[str, dict[str, tuple[int, int]]] = {
    "legacy": {
        "TIMESTAMP": (0, 8),
        "MEASUREMENT_ID": (8, 2),
        "FRAME_ID": (10, 2),
        "ENCODER_COUNT": (12, 4),
        "STATUS": (-4, 4),
    },
    "standard": {"TIMESTAMP": (0, 8), "MEASUREMENT_ID": (8, 2), "STATUS": (10, 2)},
}
#: Decoded dtype of each column header field.
COLUMN_HEADER_DTYPES: dict[str, np.dtype[Any]] = {
    "TIMESTAMP": np.dtype(np.uint64),
    "ENCODER_COUNT": np.dtype(np.uint32),
    "MEASUREMENT_ID": np.dtype(np.uint16),
    "STATUS": np.dtype(np.uint32),
    "FRAME_ID": np.dtype(np.uint32),
}


@dataclass(frozen=True)
class PacketFormat:
    """Byte layout of one sensor's lidar packets; decodes batches of them with numpy."""

    info: SensorInfo

    @property
    def profile(self) -> Profile:
        """The UDP profile."""
        return self.info.profile

    @property
    def size(self) -> int:
        """Bytes of one lidar packet."""
        return self.info.packet_size

    @property
    def column_bytes(self) -> int:
        """Bytes of one column (header, pixels, footer)."""
        profile = self.profile
        return (
            profile.column_header_bytes()
            + self.info.pixels_per_column * profile.pixel_bytes
            + profile.column_footer_bytes()
        )

    @property
    def frame_id_bytes(self) -> slice:
        """Where a packet keeps its sweep counter (byte-aligned in every header type)."""
        if self.profile.header == "legacy":
            return slice(10, 12)  # first column header's frame id
        offset, width = PACKET_HEADER_FIELDS[self.info.header_type]["frame_id"]  # type: ignore[index]
        return slice(offset // 8, (offset + width) // 8)

    def frame_id(self, packet: Packet) -> int:
        """The sweep counter of a packet, read without decoding the rest."""
        return int.from_bytes(packet[self.frame_id_bytes], "little")

    def packet_header(self, packet: Packet) -> dict[str, int]:
        """Packet header fields (empty for LEGACY packets, which have none)."""
        if self.profile.header == "legacy":
            return {}
        fields = PACKET_HEADER_FIELDS[self.info.header_type]  # type: ignore[index]
        return {name: header_field(packet, offset, width) for name, (offset, width) in fields.items()}

    def column_offsets(self, packets: int) -> npt.NDArray[np.intp]:
        """Where the columns of ``packets`` packets start in their bytes joined back to back."""
        packet, slot = np.divmod(
            np.arange(packets * self.info.columns_per_packet, dtype=np.intp), self.info.columns_per_packet
        )
        offsets: npt.NDArray[np.intp] = (
            packet * self.size + self.profile.packet_header_bytes() + slot * self.column_bytes
        )
        return offsets

    def column_header(
        self, data: npt.NDArray[np.uint8], column_offset: npt.NDArray[np.intp], name: str
    ) -> npt.NDArray[Any]:
        """One column header field of the columns starting at ``column_offset`` in ``data`` (whole 32-bit words).

        Non-legacy columns carry no frame id or encoder count: zeros, as the vendor reports.
        """
        dtype = COLUMN_HEADER_DTYPES[name]
        place = COLUMN_HEADER_FIELDS["legacy" if self.profile.header == "legacy" else "standard"].get(name)
        if place is None:
            return np.zeros(len(column_offset), dtype=dtype)
        at, width = place
        start = column_offset + (at if at >= 0 else self.column_bytes + at)
        if width == 2:
            values = data.view("<u2").take(start >> 1)
        else:  # 4 or 8 bytes at a 4-byte boundary: whole words
            words = data.view("<u4")
            values = words.take(start >> 2).astype(dtype)
            if width == 8:
                values |= words.take((start >> 2) + 1).astype(dtype) << dtype.type(32)
        return values.astype(dtype, copy=False)

    def column_headers(self, packets: npt.NDArray[np.uint8]) -> dict[str, npt.NDArray[Any]]:
        """Per-column header fields of a (packets, size) array, each shaped (packets, columns_per_packet)."""
        data = np.ascontiguousarray(packets).reshape(-1)
        offsets = self.column_offsets(len(packets))
        return {
            name: self.column_header(data, offsets, name).reshape(len(packets), -1) for name in COLUMN_HEADER_DTYPES
        }

    def pixel_fields(
        self, packets: npt.NDArray[np.uint8], names: Iterable[str] | None = None
    ) -> dict[str, npt.NDArray[Any]]:
        """Pixel fields of a (packets, size) array, each shaped (packets, columns_per_packet, pixels_per_column)."""
        profile = self.profile
        data = np.ascontiguousarray(packets).reshape(-1)
        beam_offset = profile.column_header_bytes() + np.arange(self.info.pixels_per_column) * profile.pixel_bytes
        pixel_offset = (self.column_offsets(len(packets))[:, None] + beam_offset).reshape(-1)
        shape = (len(packets), self.info.columns_per_packet, self.info.pixels_per_column)
        decoded: dict[str, npt.NDArray[Any]] = {}
        for name in profile.field_names if names is None else tuple(names):
            pixel_field = profile.field(name)
            if pixel_field is not None:
                decoded[name] = gather_field(data, pixel_offset, pixel_field).reshape(shape)
        return decoded


# --------------------------------------------------------------------------- sweeps


@dataclass(frozen=True)
class PixelLayout:
    """Where a sweep buffer keeps each column and each pixel, in bytes.

    ``packets`` is a sweep's packets back to back as they arrived; when every
    column came once and in order (nearly always) it is decoded in place.
    ``columns`` holds one column record per measurement id, zeros where none
    arrived; any other sweep is scattered into it. Pixels are numbered in
    arrival order, ``measurement id * beams + beam``.
    """

    name: str
    column_offset: npt.NDArray[np.intp]  # (W,) where each column's header starts
    pixel_offset: npt.NDArray[np.intp]  # (W * H,) where each pixel starts

    @classmethod
    def of(cls, info: SensorInfo, name: str) -> PixelLayout:
        """The ``packets`` or ``columns`` layout of a sensor's sweeps."""
        packet_format = PacketFormat(info)
        profile = info.profile
        width = info.columns_per_frame
        if name == "packets":
            column_offset = packet_format.column_offsets(-(-width // info.columns_per_packet))[:width]
        else:
            column_offset = np.arange(width, dtype=np.intp) * packet_format.column_bytes
        beam_offset = profile.column_header_bytes() + np.arange(info.pixels_per_column) * profile.pixel_bytes
        pixel_offset = (column_offset[:, None] + beam_offset[None, :]).reshape(-1)
        return cls(name=name, column_offset=column_offset, pixel_offset=pixel_offset.astype(np.intp))


def gather_field(
    data: npt.NDArray[np.uint8], pixel_offset: npt.NDArray[np.intp], pixel_field: PixelField
) -> npt.NDArray[Any]:
    """One pixel field of the pixels that start ``pixel_offset`` bytes into ``data``.

    A gather reads only the pixels asked for (second returns are sparse).
    Byte-aligned 8/16-bit fields are read as such, others as their 32-bit word
    shifted and masked: every field of every profile lies inside one
    little-endian 32-bit word. ``data`` must hold whole 32-bit words.
    """
    byte = pixel_field.offset // 8
    raw: npt.NDArray[Any]
    if pixel_field.offset % 8 == 0 and pixel_field.width == 8:
        raw = data.take(pixel_offset + byte)
    elif pixel_field.offset % 8 == 0 and pixel_field.width == 16:
        raw = data.view("<u2").take((pixel_offset + byte) >> 1)
    else:
        raw = data.view("<u4").take((pixel_offset + 4 * (pixel_field.offset // 32)) >> 2)
        _bits(raw, pixel_field)
        return raw.astype(pixel_field.dtype, copy=False)
    values = raw.astype(pixel_field.dtype, copy=False)
    if pixel_field.shift:
        values <<= pixel_field.shift
    return values


def _bits(word: npt.NDArray[np.uint32], pixel_field: PixelField) -> None:
    """Turn 32-bit pixel words into one field's values, in place."""
    bit = pixel_field.offset % 32
    if bit:
        word >>= np.uint32(bit)
    if bit + pixel_field.width < 32:
        word &= np.uint32(pixel_field.mask)
    if pixel_field.shift:
        word <<= np.uint32(pixel_field.shift)


@dataclass
class RawSweep:
    """One sweep in the sensor's staggered layout: its bytes, decoded on demand.

    :attr:`columns` gives each pixel field as it arrives, (W, H): measurement
    id by beam; :meth:`image` the vendor's (H, W) staggered image.
    """

    frame_id: int
    timestamp: npt.NDArray[np.uint64]  # (W,)
    measurement_id: npt.NDArray[np.uint16]  # (W,)
    status: npt.NDArray[np.uint32]  # (W,)
    received: npt.NDArray[np.bool_]  # (W,) a packet carried this column
    data: npt.NDArray[np.uint8]  # the sweep's bytes, laid out as ``layout`` says
    layout: PixelLayout
    profile: Profile
    packets: int
    duplicates: int
    complete: bool

    @property
    def field_names(self) -> tuple[str, ...]:
        """Decodable pixel fields (raw words and flags left out)."""
        return tuple(name for name in self.profile.field_names if not name.startswith(("RAW32", "FLAGS")))

    def field(self, name: str) -> npt.NDArray[Any]:
        """One pixel field, (W, H) in arrival order; zeros where no packet came."""
        pixel_field = self.profile.field(name)
        if pixel_field is None:
            msg = f"profile {self.profile.name} has no field {name}"
            raise KeyError(msg)
        return gather_field(self.data, self.layout.pixel_offset, pixel_field).reshape(len(self.timestamp), -1)

    @property
    def columns(self) -> dict[str, npt.NDArray[Any]]:
        """Every decodable field, (W, H) each."""
        return {name: self.field(name) for name in self.field_names}

    def image(self, name: str) -> npt.NDArray[Any]:
        """The (H, W) staggered image of a field, as the vendor lays it out."""
        return np.ascontiguousarray(self.field(name).T)

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        """Columns that arrived and whose status marks them valid."""
        valid: npt.NDArray[np.bool_] = self.received & ((self.status & 1) == 1)
        return valid


@dataclass
class SweepStats:
    """Counts gathered while batching packets into sweeps."""

    packets: int = 0
    wrong_size: int = 0
    duplicates: int = 0
    late: int = 0
    sweeps: int = 0
    incomplete: int = 0
    dropped_partial: int = 0


class PacketGrouper:
    """Groups lidar packets into sweeps by frame id (cheap: packets are only peeked at).

    Handles 16/32-bit frame-id wrap-around, packets out of order across one
    sweep boundary and late packets of sweeps already closed (counted, dropped).
    """

    def __init__(self, info: SensorInfo, stats: SweepStats) -> None:
        """Prepare grouping for ``info``'s packets."""
        packet_format = PacketFormat(info)
        self.stats = stats
        self._size = packet_format.size
        self._frame_id_bytes = packet_format.frame_id_bytes
        self._modulus = FRAME_ID_MODULUS[info.header_type]  # type: ignore[index]
        self._open: dict[int, list[Packet]] = {}
        self._newest: int | None = None
        self._closed_below: int | None = None

    def _unwrap(self, frame_id: int) -> int:
        if self._newest is None:
            return frame_id
        half = self._modulus // 2
        delta = (frame_id - self._newest + half) % self._modulus - half
        return self._newest + delta

    def push(self, packet: Packet) -> Iterator[tuple[int, list[Packet]]]:
        """Add one packet; yield (frame id, packets) of sweeps that can no longer grow."""
        if len(packet) != self._size:
            self.stats.wrong_size += 1
            return
        yield from self.push_run(packet, 1)

    def push_run(self, run: Packet, count: int) -> Iterator[tuple[int, list[Packet]]]:
        """Add ``count`` packets of one sweep, back to back in ``run``; as :meth:`push` for each.

        A sweep's packet list then holds such runs; the assembler joins them.
        """
        self.stats.packets += count
        sequence = self._unwrap(int.from_bytes(run[self._frame_id_bytes], "little"))
        if self._closed_below is not None and sequence < self._closed_below:
            self.stats.late += count
            return
        self._open.setdefault(sequence, []).append(run)
        if self._newest is None or sequence > self._newest:
            self._newest = sequence
            # Keep the previous sweep open for stragglers; close anything older.
            for closed in sorted(key for key in self._open if key < sequence - 1):
                yield self._close(closed)

    def finish(self) -> Iterator[tuple[int, list[Packet]]]:
        """Close every open sweep (end of stream)."""
        for closed in sorted(self._open):
            yield self._close(closed)

    def _close(self, sequence: int) -> tuple[int, list[Packet]]:
        self._closed_below = sequence + 1
        return sequence % self._modulus, self._open.pop(sequence)

    def groups(self, packets: Iterable[Packet]) -> Iterator[tuple[int, list[Packet]]]:
        """All sweeps' packet groups of a stream, in order.

        :meth:`push` inlined for the common case, a packet of the newest
        sweep: a generator per packet would cost more than the rest.
        """
        size, frame_id_bytes, stats = self._size, self._frame_id_bytes, self.stats
        current: list[Packet] | None = None
        current_id = -1
        from_bytes = int.from_bytes
        for packet in packets:
            if (
                current is not None
                and len(packet) == size
                and from_bytes(packet[frame_id_bytes], "little") == current_id
            ):
                stats.packets += 1
                current.append(packet)
                continue
            yield from self.push(packet)
            newest = self._newest
            current = self._open.get(newest) if newest is not None else None
            current_id = newest % self._modulus if newest is not None else -1
        yield from self.finish()

    def groups_of_runs(self, runs: Iterable[tuple[Packet, int]]) -> Iterator[tuple[int, list[Packet]]]:
        """All sweeps' packet groups of a stream of runs: (packets of one sweep back to back, how many)."""
        for run, count in runs:
            yield from self.push_run(run, count)
        yield from self.finish()


class SweepAssembler:
    """Decodes packet groups into staggered sweeps and applies the partial-sweep policy.

    Duplicates (the first copy wins) and dropped packets (their columns stay
    not received and carry no returns) are handled here; the first and last
    sweeps of a stream are dropped when partial unless ``keep_partial``.
    """

    def __init__(self, info: SensorInfo, *, keep_partial: bool = False, stats: SweepStats | None = None) -> None:
        """Prepare decoding for ``info``'s packets."""
        self.info = info
        self.format = PacketFormat(info)
        self.keep_partial = keep_partial
        self.stats = stats if stats is not None else SweepStats()
        self._packets_layout = PixelLayout.of(info, "packets")
        self._columns_layout = PixelLayout.of(info, "columns")
        self._in_order = np.arange(info.columns_per_frame, dtype=np.intp)

    def sweeps(self, groups: Iterable[tuple[int, list[Packet]]]) -> Iterator[RawSweep]:
        """Sweeps of a stream of packet groups; the newest is held back until the next arrives."""
        held: RawSweep | None = None
        first = True
        for frame_id, packets in groups:
            sweep = self._assemble(frame_id, packets)
            if held is not None:
                if not (first and not held.complete and not self.keep_partial):
                    yield self._count(held)
                else:
                    self.stats.dropped_partial += 1
                first = False
            held = sweep
        if held is not None:
            if held.complete or self.keep_partial:
                yield self._count(held)
            else:
                self.stats.dropped_partial += 1

    def _count(self, sweep: RawSweep) -> RawSweep:
        self.stats.sweeps += 1
        self.stats.incomplete += int(not sweep.complete)
        return sweep

    def _assemble(self, frame_id: int, packets: list[Packet]) -> RawSweep:
        info = self.info
        width = info.columns_per_frame
        # One run of packets (all of a sweep, copied together by the reader) needs no join.
        data = np.frombuffer(packets[0] if len(packets) == 1 else b"".join(packets), dtype=np.uint8)
        count = len(data) // self.format.size
        arrival = self.format.column_offsets(count)
        measurement = self.format.column_header(data, arrival, "MEASUREMENT_ID").astype(np.intp)
        if len(measurement) and int(measurement.max()) >= width:
            raise PacketError(
                f"{info.origin}: measurement id {int(measurement.max())} >= columns_per_frame {width}: "
                "metadata of another sensor or mode"
            )
        timestamp = self.format.column_header(data, arrival, "TIMESTAMP")
        status = self.format.column_header(data, arrival, "STATUS")
        if len(measurement) == width and np.array_equal(measurement, self._in_order):
            # The common case: every column once, in order. Decoded in place.
            layout, duplicates = self._packets_layout, 0
            received = np.ones(width, dtype=bool)
        else:
            layout = self._columns_layout
            _, first_index = np.unique(measurement, return_index=True)
            duplicates = len(measurement) - len(first_index)
            present = measurement[first_index]
            column_bytes = self.format.column_bytes
            columns = np.zeros((width, column_bytes), dtype=np.uint8)
            arrived = np.ndarray(
                (count, info.columns_per_packet, column_bytes),
                dtype=np.uint8,
                buffer=data,
                offset=info.profile.packet_header_bytes(),
                strides=(self.format.size, column_bytes, 1),
            )
            columns[present] = arrived[np.divmod(first_index, info.columns_per_packet)]
            data = columns.reshape(-1)
            received = np.zeros(width, dtype=bool)
            received[present] = True
            scattered_time = np.zeros(width, dtype=np.uint64)
            scattered_time[present] = timestamp[first_index]
            scattered_status = np.zeros(width, dtype=np.uint32)
            scattered_status[present] = status[first_index]
            timestamp, status = scattered_time, scattered_status
        self.stats.duplicates += duplicates
        return RawSweep(
            frame_id=frame_id,
            timestamp=timestamp,
            measurement_id=np.arange(width, dtype=np.uint16),
            status=status.astype(np.uint32, copy=False),
            received=received,
            data=data,
            layout=layout,
            profile=info.profile,
            packets=count,
            duplicates=duplicates,
            complete=bool(received[info.window_columns].all()),
        )


# --------------------------------------------------------------------------- geometry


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


@dataclass(frozen=True)
class _EchoFields:
    """The pixel fields one return is read from."""

    range: PixelField
    reflectivity: PixelField
    intensity: PixelField  # SIGNAL where the profile has it, else reflectivity


@dataclass(frozen=True)
class FrameBuilder:
    """Turns staggered sweeps into Frames: drop zero ranges, XYZ, destaggered indices.

    Per-pixel tables give each return its destaggered image column, its XYZ
    ray and where its bytes are in either sweep layout; the field specs say
    where each field sits in the pixel words. Points are ordered by echo,
    then as measured (column by column, beams top to bottom).
    """

    info: SensorInfo
    spec: npt.NDArray[np.int64]  # (echo, range/reflectivity/intensity/near-IR, word/bit/mask/shift)
    column: npt.NDArray[np.uint16]  # pixel -> destaggered image column
    geometry: npt.NDArray[np.float32]  # (W * H, 8): unit direction x, y, z (per mm), offset x, y, z (metres), 0, 0
    pixel_word: Mapping[str, npt.NDArray[np.intp]]  # per layout: pixel -> its first 32-bit word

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
        measurement = np.repeat(np.arange(width, dtype=np.intp), height)
        ring = np.tile(np.arange(height), width)
        column = (measurement + info.pixel_shift_by_row[ring]) % width
        # The LUT is (H, W, 3) staggered: transpose to the (W, H) arrival layout.
        direction = lut.direction.transpose(1, 0, 2).reshape(-1, 3) / 1000.0
        offset = lut.offset.transpose(1, 0, 2).reshape(-1, 3)
        near_ir = _field(profile, "NEAR_IR")
        spec = [
            [
                _field_spec(fields.range),
                _field_spec(fields.reflectivity),
                _field_spec(fields.intensity),
                _field_spec(near_ir),
            ]
            for fields in echo_fields
        ]
        return cls(
            info=info,
            spec=np.array(spec, dtype=np.int64),
            column=column.astype(np.uint16),
            geometry=np.concatenate([direction, offset, np.zeros((len(direction), 2))], axis=1, dtype=np.float32),
            pixel_word={name: PixelLayout.of(info, name).pixel_offset >> 2 for name in ("packets", "columns")},
        )

    def build(self, sweep: RawSweep, recording: str, frame: int) -> Frame:
        """The Frame of one sweep: every return with range > 0 of both echoes.

        Returns are taken in the order (echo, measurement id, beam), which is
        the order they were measured in; two compiled passes
        (:mod:`dustdata.sources.kernels`) list the returns kept, then write their points.
        """
        height = self.info.pixels_per_column
        words = sweep.data.view("<u4")
        pixel_word = self.pixel_word[sweep.layout.name]
        selected = np.empty(len(self.spec) * len(pixel_word) + 1, dtype=np.intp)
        counts = np.zeros(len(self.spec), dtype=np.intp)
        count = kernels.select_returns(words, pixel_word, sweep.valid, self.spec, height, selected, counts)
        xyz = np.empty((3, count), dtype=np.float32)
        points: dict[str, npt.NDArray[Any]] = {
            name: np.empty(count, dtype=POINT_COLUMNS[name])
            for name in ("ring", "column", "echo", "t_ns", "range_mm", "intensity", "reflectivity", "ambient")
        }
        kernels.fill_points(
            words,
            pixel_word,
            selected,
            counts,
            self.spec,
            height,
            height.bit_length() - 1 if height & (height - 1) == 0 else -1,
            self.geometry,
            self.column,
            sweep.timestamp.astype(np.int64),
            points["ring"],
            points["column"],
            points["echo"],
            points["t_ns"],
            xyz,
            points["range_mm"],
            points["intensity"],
            points["reflectivity"],
            points["ambient"],
        )
        points |= {
            "x": xyz[0],
            "y": xyz[1],
            "z": xyz[2],
            "label": np.full(count, LABEL_UNLABELED, dtype=np.uint8),
            "label_source": np.zeros(count, dtype=np.uint8),
        }
        times = sweep.timestamp[sweep.valid]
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


def _field_spec(pixel_field: PixelField) -> tuple[int, int, int, int]:
    """A field as the kernels read it: 32-bit word within the pixel, bit offset, mask, left shift."""
    return pixel_field.offset // 32, pixel_field.offset % 32, pixel_field.mask, pixel_field.shift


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
