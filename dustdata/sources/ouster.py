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
from dustdata.frame import LABEL_UNLABELED, Frame
from dustdata.sources.ouster_profiles import (
    FRAME_ID_MODULUS,
    LIDAR_MODES,
    PACKET_HEADER_FIELDS,
    PROFILES,
    Profile,
    header_field,
    packet_size,
)

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Mapping

    import numpy.typing as npt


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
    if "sensor_info" in document or "lidar_data_format" in document:
        return _parse_nested(document, origin)
    return _parse_legacy(document, origin)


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
    pixels = int(_require(data_format, "pixels_per_column", origin, format_where))
    columns = int(_require(data_format, "columns_per_frame", origin, format_where))
    per_packet = int(_require(data_format, "columns_per_packet", origin, format_where))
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
    except (TypeError, ValueError, IndexError):
        raise MetadataError(f"{origin}: {format_where}column_window must be [first, last]") from None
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

    def frame_id(self, packet: bytes | memoryview) -> int:
        """The sweep counter of a packet, read without decoding the rest."""
        if self.profile.header == "legacy":
            return int.from_bytes(packet[10:12], "little")
        offset, width = PACKET_HEADER_FIELDS[self.info.header_type]["frame_id"]  # type: ignore[index]
        return header_field(packet, offset, width)

    def packet_header(self, packet: bytes | memoryview) -> dict[str, int]:
        """Packet header fields (empty for LEGACY packets, which have none)."""
        if self.profile.header == "legacy":
            return {}
        fields = PACKET_HEADER_FIELDS[self.info.header_type]  # type: ignore[index]
        return {name: header_field(packet, offset, width) for name, (offset, width) in fields.items()}

    def _columns(self, packets: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        start = self.profile.packet_header_bytes()
        stop = start + self.info.columns_per_packet * self.column_bytes
        return packets[:, start:stop].reshape(len(packets), self.info.columns_per_packet, self.column_bytes)

    def column_headers(self, packets: npt.NDArray[np.uint8]) -> dict[str, npt.NDArray[Any]]:
        """Per-column header fields, each shaped (packets, columns_per_packet)."""
        columns = self._columns(packets)
        timestamp = np.ascontiguousarray(columns[:, :, 0:8]).view("<u8")[..., 0]
        measurement_id = np.ascontiguousarray(columns[:, :, 8:10]).view("<u2")[..., 0]
        if self.profile.header == "legacy":
            frame_id = np.ascontiguousarray(columns[:, :, 10:12]).view("<u2")[..., 0].astype(np.uint32)
            encoder = np.ascontiguousarray(columns[:, :, 12:16]).view("<u4")[..., 0]
            status = np.ascontiguousarray(columns[:, :, -4:]).view("<u4")[..., 0]
        else:
            # Non-legacy columns carry no frame id (it is in the packet header): zero, as the vendor reports.
            frame_id = np.zeros(measurement_id.shape, dtype=np.uint32)
            encoder = np.zeros(measurement_id.shape, dtype=np.uint32)
            status = np.ascontiguousarray(columns[:, :, 10:12]).view("<u2")[..., 0].astype(np.uint32)
        return {
            "TIMESTAMP": timestamp,
            "ENCODER_COUNT": encoder,
            "MEASUREMENT_ID": measurement_id,
            "STATUS": status,
            "FRAME_ID": frame_id,
        }

    def pixel_fields(
        self, packets: npt.NDArray[np.uint8], names: Iterable[str] | None = None
    ) -> dict[str, npt.NDArray[Any]]:
        """Pixel fields, each shaped (packets, columns_per_packet, pixels_per_column)."""
        profile = self.profile
        header = profile.column_header_bytes()
        pixels = self._columns(packets)[:, :, header : header + self.info.pixels_per_column * profile.pixel_bytes]
        pixels = pixels.reshape(len(packets), self.info.columns_per_packet, self.info.pixels_per_column, -1)
        wanted = profile.field_names if names is None else tuple(names)
        decoded: dict[str, npt.NDArray[Any]] = {}
        for name in wanted:
            pixel_field = profile.field(name)
            if pixel_field is None:
                continue
            decoded[name] = _extract(pixels, pixel_field.offset, pixel_field.width, pixel_field.shift).astype(
                pixel_field.dtype
            )
        return decoded


def _extract(pixels: npt.NDArray[np.uint8], offset: int, width: int, shift: int) -> npt.NDArray[np.uint64]:
    """Bit field ``offset``/``width`` of little-endian pixel words, vectorized."""
    first = offset // 8
    count = (offset % 8 + width + 7) // 8
    chunk = pixels[..., first : first + count].astype(np.uint64)
    word = chunk[..., 0].copy()
    for index in range(1, count):
        word |= chunk[..., index] << np.uint64(8 * index)
    value = (word >> np.uint64(offset % 8)) & np.uint64((1 << width) - 1)
    if shift:
        value <<= np.uint64(shift)
    return value


# --------------------------------------------------------------------------- sweeps


@dataclass
class RawSweep:
    """One sweep in the sensor's staggered layout (rows = beams, columns = measurement id)."""

    frame_id: int
    timestamp: npt.NDArray[np.uint64]  # (W,)
    measurement_id: npt.NDArray[np.uint16]  # (W,)
    status: npt.NDArray[np.uint32]  # (W,)
    received: npt.NDArray[np.bool_]  # (W,) a packet carried this column
    fields: dict[str, npt.NDArray[Any]]  # name -> (H, W)
    packets: int
    duplicates: int
    complete: bool

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        """Columns that arrived and whose status marks them valid."""
        return self.received & ((self.status & 1) == 1)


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
    foreign: int = 0


class SweepAssembler:
    """Groups lidar packets into sweeps by frame id.

    Handles 16/32-bit frame-id wrap-around, packets out of order across one
    sweep boundary, duplicates (the first copy wins) and dropped packets (their
    columns stay not received and carry no returns).
    """

    def __init__(self, info: SensorInfo, *, keep_partial: bool = False, stats: SweepStats | None = None) -> None:
        """Prepare batching for ``info``'s packets."""
        self.info = info
        self.format = PacketFormat(info)
        self.keep_partial = keep_partial
        self.stats = stats if stats is not None else SweepStats()
        self._modulus = FRAME_ID_MODULUS[info.header_type]  # type: ignore[index]
        self._open: dict[int, list[bytes]] = {}
        self._newest: int | None = None
        self._emitted_any = False
        self._held: RawSweep | None = None
        self._closed_below: int | None = None

    def _unwrap(self, frame_id: int) -> int:
        if self._newest is None:
            return frame_id
        half = self._modulus // 2
        delta = (frame_id - self._newest + half) % self._modulus - half
        return self._newest + delta

    def push(self, packet: bytes) -> Iterator[RawSweep]:
        """Add one lidar packet; yield sweeps that can no longer receive packets."""
        if len(packet) != self.format.size:
            self.stats.wrong_size += 1
            return
        self.stats.packets += 1
        sequence = self._unwrap(self.format.frame_id(packet))
        if self._closed_below is not None and sequence < self._closed_below:
            self.stats.late += 1
            return
        self._open.setdefault(sequence, []).append(packet)
        if self._newest is None or sequence > self._newest:
            self._newest = sequence
            # Keep the previous sweep open for stragglers; close anything older.
            for closed in sorted(key for key in self._open if key < sequence - 1):
                yield from self._emit(closed)

    def finish(self) -> Iterator[RawSweep]:
        """Close every open sweep (end of capture)."""
        for closed in sorted(self._open):
            yield from self._emit(closed)
        if self._held is not None:
            held, self._held = self._held, None
            if held.complete or self.keep_partial:
                self.stats.sweeps += 1
                self.stats.incomplete += int(not held.complete)
                yield held
            else:
                self.stats.dropped_partial += 1

    def _emit(self, sequence: int) -> Iterator[RawSweep]:
        packets = self._open.pop(sequence)
        self._closed_below = sequence + 1
        sweep = self._assemble(sequence % self._modulus, packets)
        # The newest finished sweep is held back: only at the end do we know it was the last.
        previous, self._held = self._held, sweep
        if previous is None:
            return
        first = not self._emitted_any
        self._emitted_any = True
        if first and not previous.complete and not self.keep_partial:
            self.stats.dropped_partial += 1
            return
        self.stats.sweeps += 1
        self.stats.incomplete += int(not previous.complete)
        yield previous

    def _assemble(self, frame_id: int, packets: list[bytes]) -> RawSweep:
        info = self.info
        width, height = info.columns_per_frame, info.pixels_per_column
        buffer = np.frombuffer(b"".join(packets), dtype=np.uint8).reshape(len(packets), self.format.size)
        headers = self.format.column_headers(buffer)
        measurement = headers["MEASUREMENT_ID"].astype(np.int64)
        in_range = measurement < width
        if not in_range.all():
            raise PacketError(
                f"{info.origin}: measurement id {int(measurement.max())} >= columns_per_frame {width}: "
                "metadata of another sensor or mode"
            )
        flat_measurement = measurement.reshape(-1)
        _, first_index = np.unique(flat_measurement, return_index=True)
        duplicates = len(flat_measurement) - len(first_index)
        self.stats.duplicates += duplicates
        keep = np.zeros(len(flat_measurement), dtype=bool)
        keep[first_index] = True
        columns = flat_measurement[keep]
        timestamp = np.zeros(width, dtype=np.uint64)
        status = np.zeros(width, dtype=np.uint32)
        received = np.zeros(width, dtype=bool)
        timestamp[columns] = headers["TIMESTAMP"].reshape(-1)[keep]
        status[columns] = headers["STATUS"].reshape(-1)[keep]
        received[columns] = True
        fields: dict[str, npt.NDArray[Any]] = {}
        for name, values in self.format.pixel_fields(buffer).items():
            if name.startswith("RAW32") or name.startswith("FLAGS"):
                continue
            image = np.zeros((height, width), dtype=values.dtype)
            image[:, columns] = values.reshape(-1, height)[keep].T
            fields[name] = image
        complete = bool(received[info.window_columns].all())
        return RawSweep(
            frame_id=frame_id,
            timestamp=timestamp,
            measurement_id=np.arange(width, dtype=np.uint16),
            status=status,
            received=received,
            fields=fields,
            packets=len(packets),
            duplicates=duplicates,
            complete=complete,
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
        offset = np.stack(
            [
                np.broadcast_to(beam_to_lidar[0, 3] * np.cos(encoder)[None, :], angle.shape),
                np.broadcast_to(beam_to_lidar[0, 3] * np.sin(encoder)[None, :], angle.shape),
                np.broadcast_to(np.full((1, width), beam_to_lidar[2, 3]), angle.shape),
            ],
            axis=-1,
        ) - direction * beam_offset_mm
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
class FrameBuilder:
    """Turns staggered sweeps into Frames: destagger, mask zero ranges, XYZ."""

    info: SensorInfo
    index: npt.NDArray[np.int64]
    direction: npt.NDArray[np.float32]
    offset: npt.NDArray[np.float32]

    @classmethod
    def from_info(cls, info: SensorInfo) -> FrameBuilder:
        """Precompute the destaggered look-up tables of a sensor."""
        lut = XYZLut.from_info(info)
        index = destagger_index(info)
        direction = np.take_along_axis(lut.direction, index[:, :, None], axis=1).astype(np.float32)
        offset = np.take_along_axis(lut.offset, index[:, :, None], axis=1).astype(np.float32)
        return cls(info=info, index=index, direction=direction, offset=offset)

    def build(self, sweep: RawSweep, recording: str, frame: int) -> Frame:
        """The Frame of one sweep: every return with range > 0 of both echoes."""
        info = self.info
        index = self.index
        valid = sweep.valid[index]
        timestamp = sweep.timestamp[index]
        echoes = [("RANGE", "REFLECTIVITY", "SIGNAL")]
        if info.profile.dual:
            echoes.append(("RANGE2", "REFLECTIVITY2", "SIGNAL2"))
        near_ir = np.take_along_axis(sweep.fields["NEAR_IR"], index, axis=1)
        rings = np.broadcast_to(np.arange(info.pixels_per_column, dtype=np.uint16)[:, None], index.shape)
        image_columns = np.broadcast_to(np.arange(info.columns_per_frame, dtype=np.uint16)[None, :], index.shape)
        parts: list[dict[str, npt.NDArray[Any]]] = []
        for echo, (range_name, reflectivity_name, signal_name) in enumerate(echoes):
            range_mm = np.take_along_axis(sweep.fields[range_name], index, axis=1)
            mask = valid & (range_mm > 0)
            selected_range = range_mm[mask]
            reflectivity = np.take_along_axis(sweep.fields[reflectivity_name], index, axis=1)[mask].astype(np.uint16)
            if signal_name in sweep.fields:
                intensity = np.take_along_axis(sweep.fields[signal_name], index, axis=1)[mask].astype(np.float32)
            else:
                intensity = reflectivity.astype(np.float32)
            range_m = selected_range.astype(np.float32) * np.float32(0.001)
            xyz = range_m[:, None] * self.direction[mask] + self.offset[mask]
            count = len(selected_range)
            parts.append(
                {
                    "ring": rings[mask],
                    "column": image_columns[mask],
                    "echo": np.full(count, echo, dtype=np.uint8),
                    "t_ns": timestamp[mask].astype(np.int64),
                    "x": np.ascontiguousarray(xyz[:, 0]),
                    "y": np.ascontiguousarray(xyz[:, 1]),
                    "z": np.ascontiguousarray(xyz[:, 2]),
                    "range_mm": selected_range.astype(np.uint32),
                    "intensity": intensity,
                    "reflectivity": reflectivity,
                    "ambient": near_ir[mask].astype(np.uint16),
                }
            )
        points = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
        count = len(points["range_mm"])
        points["label"] = np.full(count, LABEL_UNLABELED, dtype=np.uint8)
        points["label_source"] = np.zeros(count, dtype=np.uint8)
        times = sweep.timestamp[sweep.valid]
        start = int(times.min()) if len(times) else 0
        end = int(times.max()) if len(times) else 0
        return Frame(
            recording=recording,
            frame=frame,
            frame_id=sweep.frame_id,
            t_start_ns=start,
            t_end_ns=end,
            points=points,
            complete=sweep.complete,
            coord_frame="os_sensor",
        )


def frames_from_packets(
    info: SensorInfo,
    packets: Iterable[tuple[int, bytes]],
    recording: str,
    *,
    keep_partial: bool = False,
    stats: SweepStats | None = None,
) -> Iterator[Frame]:
    """Decode (receive time, lidar packet) pairs into Frames, sweep by sweep."""
    assembler = SweepAssembler(info, keep_partial=keep_partial, stats=stats)
    builder = FrameBuilder.from_info(info)
    index = 0
    for _, packet in packets:
        for sweep in assembler.push(packet):
            yield builder.build(sweep, recording, index)
            index += 1
    for sweep in assembler.finish():
        yield builder.build(sweep, recording, index)
        index += 1


def sweeps_from_packets(
    info: SensorInfo, packets: Iterable[bytes], *, keep_partial: bool = False, stats: SweepStats | None = None
) -> Iterator[RawSweep]:
    """Staggered sweeps of a packet stream (what the vendor digests hash)."""
    assembler = SweepAssembler(info, keep_partial=keep_partial, stats=stats)
    for packet in packets:
        yield from assembler.push(packet)
    yield from assembler.finish()
