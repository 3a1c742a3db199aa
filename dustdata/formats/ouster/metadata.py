"""Ouster sensor metadata JSON (nested and legacy layouts) as a typed SensorInfo.

Keys that old (FW 1.x) and reduced metadata leave out take the values
ouster-sdk assumes (:mod:`dustdata.formats.ouster.defaults`); the SensorInfo
names each one in :attr:`SensorInfo.assumed`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import MetadataError
from dustdata.formats.ouster import defaults
from dustdata.formats.ouster.profiles import LIDAR_MODES, PROFILES, Profile, packet_size

if TYPE_CHECKING:
    from collections.abc import Mapping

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
    #: The keys the metadata leaves out, each with the value assumed for it (``"udp_profile_lidar = LEGACY"``).
    assumed: tuple[str, ...] = ()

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


@dataclass(frozen=True)
class _Document:
    """What a metadata document says, found in either JSON layout, before any of it is checked."""

    origin: str
    raw: Mapping[str, Any]
    # the sensor, passed through
    prod_line: str
    prod_sn: str
    firmware: str
    initialization_id: Any
    udp_port_lidar: Any
    udp_port_imu: Any
    # the packets: mode, profile and the data-format object (``format_where`` names it in errors)
    lidar_mode: Any
    profile_name: Any
    header_type: Any
    data_format: Mapping[str, Any]
    format_where: str
    # the beams
    altitude: Any
    azimuth: Any
    beam_to_lidar: Any
    beam_origin_mm: Any
    lidar_to_sensor: Any


def _parse_nested(document: dict[str, Any], origin: str) -> SensorInfo:
    sensor = _require(document, "sensor_info", origin)
    data_format = _require(document, "lidar_data_format", origin)
    beams = _require(document, "beam_intrinsics", origin)
    config = document.get("config_params", {})
    intrinsics = document.get("lidar_intrinsics", {})
    mode = config.get("lidar_mode")
    return _build(
        _Document(
            origin=origin,
            raw=document,
            prod_line=str(sensor.get("prod_line") or "unknown"),
            prod_sn=str(sensor.get("prod_sn") or ""),
            firmware=str(sensor.get("image_rev") or sensor.get("build_rev") or "unknown"),
            initialization_id=sensor.get("initialization_id"),
            udp_port_lidar=config.get("udp_port_lidar"),
            udp_port_imu=config.get("udp_port_imu"),
            lidar_mode=mode,
            profile_name=data_format.get("udp_profile_lidar") or config.get("udp_profile_lidar"),
            header_type=data_format.get("header_type"),
            data_format=data_format,
            format_where="lidar_data_format.",
            altitude=_require(beams, "beam_altitude_angles", origin, "beam_intrinsics."),
            azimuth=_require(beams, "beam_azimuth_angles", origin, "beam_intrinsics."),
            beam_to_lidar=beams.get("beam_to_lidar_transform"),
            beam_origin_mm=beams.get("lidar_origin_to_beam_origin_mm"),
            lidar_to_sensor=intrinsics.get("lidar_to_sensor_transform"),
        )
    )


def _parse_legacy(document: dict[str, Any], origin: str) -> SensorInfo:
    data_format = document.get("data_format")
    found = data_format if isinstance(data_format, dict) else {}
    return _build(
        _Document(
            origin=origin,
            raw=document,
            prod_line=str(document.get("prod_line") or "unknown"),
            prod_sn=str(document.get("prod_sn") or ""),
            firmware=str(document.get("build_rev") or document.get("image_rev") or "unknown"),
            initialization_id=document.get("initialization_id"),
            udp_port_lidar=document.get("udp_port_lidar"),
            udp_port_imu=document.get("udp_port_imu"),
            lidar_mode=_require(document, "lidar_mode", origin),
            profile_name=found.get("udp_profile_lidar"),
            header_type=found.get("header_type"),
            data_format={} if data_format is None else data_format,  # FW 1.x wrote none: all of it is assumed
            format_where="data_format.",
            altitude=_require(document, "beam_altitude_angles", origin),
            azimuth=_require(document, "beam_azimuth_angles", origin),
            beam_to_lidar=document.get("beam_to_lidar_transform"),
            beam_origin_mm=document.get("lidar_origin_to_beam_origin_mm"),
            lidar_to_sensor=document.get("lidar_to_sensor_transform"),
        )
    )


class _Assumed(list[str]):
    """The defaults a document needed, in the order they were taken."""

    def take(self, key: str, value: Any, why: str = "") -> Any:
        """Note that ``key`` was assumed to be ``value``, and return it."""
        self.append(f"{key} = {value}{f' ({why})' if why else ''}")
        return value


def _build(document: _Document) -> SensorInfo:
    """Check what a document says, in a fixed order (the first problem found is the one reported)."""
    origin = document.origin
    assumed = _Assumed()
    if not isinstance(document.data_format, dict):
        raise MetadataError(f"{origin}: malformed metadata: {document.format_where.rstrip('.')} is not an object")
    lidar_mode = document.lidar_mode
    if lidar_mode is None:  # nested metadata may leave the mode out; the frame width is then given
        columns = _positive_int(document.data_format, "columns_per_frame", origin, document.format_where)
        lidar_mode = assumed.take("lidar_mode", f"{columns}x10", "from columns_per_frame")
    frequency, profile = _mode_and_profile(document, str(lidar_mode), assumed)
    pixels, columns, per_packet = _sizes(document, str(lidar_mode), assumed)
    altitude_deg, azimuth_deg, shift_by_row = _beam_tables(document, pixels, columns, assumed)
    beam_to_lidar, lidar_to_sensor = _transforms(document, assumed)
    profile = _with_header_type(profile, document.header_type)
    window = _column_window(document, columns)
    if document.data_format.get("column_window") is None:
        assumed.take(f"{document.format_where}column_window", list(window), "the whole sweep")
    if not np.all(np.isfinite(altitude_deg)) or not np.all(np.isfinite(azimuth_deg)):
        raise MetadataError(f"{origin}: beam angle tables hold non-finite values")
    return SensorInfo(
        origin=origin,
        prod_line=document.prod_line,
        prod_sn=document.prod_sn,
        firmware=document.firmware,
        initialization_id=None if document.initialization_id is None else int(document.initialization_id),
        lidar_mode=str(lidar_mode),
        columns_per_frame=columns,
        frequency_hz=frequency,
        columns_per_packet=per_packet,
        pixels_per_column=pixels,
        column_window=window,
        pixel_shift_by_row=shift_by_row,
        profile=profile,
        beam_altitude_deg=altitude_deg,
        beam_azimuth_deg=azimuth_deg,
        beam_to_lidar_transform=beam_to_lidar,
        lidar_to_sensor_transform=lidar_to_sensor,
        udp_port_lidar=_port(document.udp_port_lidar),
        udp_port_imu=_port(document.udp_port_imu),
        header_type=profile.header,
        raw=document.raw,
        assumed=tuple(assumed),
    )


def _mode_and_profile(document: _Document, lidar_mode: str, assumed: _Assumed) -> tuple[int, Profile]:
    """The rotation rate of the lidar mode, and the UDP profile (LEGACY when none is named)."""
    origin = document.origin
    if lidar_mode not in LIDAR_MODES:
        raise MetadataError(f"{origin}: unknown lidar_mode {lidar_mode!r} (known: {', '.join(LIDAR_MODES)})")
    profile_name = document.profile_name
    if profile_name is None:
        profile_name = assumed.take("udp_profile_lidar", defaults.PROFILE)
    profile = PROFILES.get(str(profile_name))
    if profile is None:
        raise MetadataError(f"{origin}: unsupported udp_profile_lidar {profile_name!r} (known: {', '.join(PROFILES)})")
    return LIDAR_MODES[lidar_mode][1], profile


def _sizes(document: _Document, lidar_mode: str, assumed: _Assumed) -> tuple[int, int, int]:
    """Pixels per column (the beam tables' length by default), columns per frame (as the mode says), per packet."""
    origin, data_format, where = document.origin, document.data_format, document.format_where
    mode_columns = LIDAR_MODES[lidar_mode][0]
    if data_format.get("pixels_per_column") is None and isinstance(document.altitude, list):
        pixels = assumed.take(f"{where}pixels_per_column", len(document.altitude), "the beam angle tables")
    else:
        pixels = _positive_int(data_format, "pixels_per_column", origin, where)
    if data_format.get("columns_per_frame") is None:
        columns = assumed.take(f"{where}columns_per_frame", mode_columns, f"lidar_mode {lidar_mode}")
    else:
        columns = _positive_int(data_format, "columns_per_frame", origin, where)
    if data_format.get("columns_per_packet") is None:
        per_packet = assumed.take(f"{where}columns_per_packet", defaults.COLUMNS_PER_PACKET)
    else:
        per_packet = _positive_int(data_format, "columns_per_packet", origin, where)
    if columns != mode_columns:
        raise MetadataError(f"{origin}: columns_per_frame {columns} disagrees with lidar_mode {lidar_mode}")
    return pixels, columns, per_packet


def _beam_tables(
    document: _Document, pixels: int, columns: int, assumed: _Assumed
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Beam altitude and azimuth angles (degrees) and each row's pixel shift, one entry per beam."""
    origin = document.origin
    altitude_deg = np.asarray(document.altitude, dtype=np.float64)
    azimuth_deg = np.asarray(document.azimuth, dtype=np.float64)
    if altitude_deg.shape != (pixels,) or azimuth_deg.shape != (pixels,):
        raise MetadataError(f"{origin}: beam angle tables must have pixels_per_column = {pixels} entries")
    shift = document.data_format.get("pixel_shift_by_row")
    if shift is None:
        shift_by_row = defaults.pixel_shift_by_row(pixels, columns)
        assumed.take(f"{document.format_where}pixel_shift_by_row", "the FW 1.x stagger")
    else:
        shift_by_row = np.asarray(shift, dtype=np.int64)
    if shift_by_row.shape != (pixels,):
        raise MetadataError(f"{origin}: {document.format_where}pixel_shift_by_row must have {pixels} entries")
    return altitude_deg, azimuth_deg, shift_by_row


def _transforms(document: _Document, assumed: _Assumed) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The beam-to-lidar and lidar-to-sensor transforms (4x4, millimetres), the product line's when not given."""
    origin = document.origin
    if document.beam_to_lidar is not None:
        beam_to_lidar = _matrix(document.beam_to_lidar, origin, "beam_to_lidar_transform")
    elif document.beam_origin_mm is not None:
        beam_to_lidar = defaults.beam_to_lidar(float(document.beam_origin_mm))
    else:
        offset_mm = defaults.beam_origin_mm(document.prod_line)
        assumed.take("lidar_origin_to_beam_origin_mm", offset_mm, f"product line {document.prod_line}")
        beam_to_lidar = defaults.beam_to_lidar(offset_mm)
    if document.lidar_to_sensor is None:
        assumed.take("lidar_to_sensor_transform", "z + 36.18 mm, turned 180 degrees")
        return beam_to_lidar, np.array(defaults.LIDAR_TO_SENSOR, dtype=np.float64)
    return beam_to_lidar, _matrix(document.lidar_to_sensor, origin, "lidar_to_sensor_transform")


def _with_header_type(profile: Profile, header_type: Any) -> Profile:
    """The profile with the packet header the metadata names: FUSA profiles, or any when it says FUSA."""
    fusa = profile.name.startswith("FUSA") if header_type is None else str(header_type).upper() == "FUSA"
    if not fusa or profile.header == "fusa":
        return profile
    return Profile(profile.name, profile.pixel_bytes, profile.fields, "fusa", profile.dual)


def _column_window(document: _Document, columns: int) -> tuple[int, int]:
    """The first and last measurement id a sweep holds (the window may wrap); the whole sweep by default."""
    origin, where = document.origin, document.format_where
    window = document.data_format.get("column_window")
    if window is None:
        window = [0, columns - 1]
    try:
        first, last = int(window[0]), int(window[1])
    except (TypeError, ValueError, IndexError, KeyError):
        raise MetadataError(f"{origin}: {where}column_window must be [first, last]") from None
    if not (0 <= first < columns and 0 <= last < columns):
        raise MetadataError(f"{origin}: {where}column_window {[first, last]} outside 0..{columns - 1}")
    return first, last


def _port(value: Any) -> int | None:
    """A UDP port, None when the metadata names none (0 or absent)."""
    return None if value in (None, 0) else int(value)
