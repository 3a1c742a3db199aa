"""Ouster lidar packet encoder: a whole sweep of destaggered images into packets at once.

It runs the decoder's bit layouts (:mod:`dustdata.formats.ouster.profiles`)
backwards, so what it writes is what the decoder, and the vendor's SDK, read.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.formats.ouster.profiles import FRAME_ID_MODULUS, PACKET_HEADER_FIELDS

if TYPE_CHECKING:
    from collections.abc import Mapping

    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo

#: ``packet_type`` of a lidar data packet.
LIDAR_PACKET_TYPE = 1
#: Encoder ticks per revolution written into LEGACY column headers.
ENCODER_TICKS = 90112
#: Column status of a valid column (non-legacy u16, LEGACY u32 footer).
STATUS_VALID = 0x1
STATUS_VALID_LEGACY = 0xFFFFFFFF


def stagger(info: SensorInfo, image: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Undo destaggering: the (H, W) image in measurement-column order."""
    width = info.columns_per_frame
    measurement = np.arange(width, dtype=np.int64)[None, :]
    image_column = (measurement + info.pixel_shift_by_row[:, None]) % width
    return np.take_along_axis(image, image_column, axis=1)


def quantize(info: SensorInfo, name: str, values: npt.NDArray[Any]) -> npt.NDArray[np.uint64]:
    """``values`` rounded down to what field ``name`` of the profile can carry, saturating."""
    pixel_field = info.profile.field(name)
    if pixel_field is None:
        raise ValueError(f"profile {info.profile.name} has no field {name}")
    shift = np.uint64(pixel_field.shift)
    raw: npt.NDArray[np.uint64] = np.minimum(np.asarray(values).astype(np.uint64) >> shift, np.uint64(pixel_field.mask))
    return raw << shift


def _pixel_words(info: SensorInfo, fields: Mapping[str, npt.NDArray[Any]]) -> npt.NDArray[np.uint32]:
    """Pack staggered (H, W) field images into (W, H, words) little-endian pixel words."""
    profile = info.profile
    words = np.zeros((info.columns_per_frame, info.pixels_per_column, profile.pixel_bytes // 4), dtype=np.uint32)
    for name, image in fields.items():
        pixel_field = profile.field(name)
        if pixel_field is None:
            raise ValueError(f"profile {profile.name} has no field {name}")
        word, bit = divmod(pixel_field.offset, 32)
        if bit + pixel_field.width > 32:
            raise ValueError(f"field {name} straddles a 32-bit word")
        raw = (np.asarray(image).astype(np.uint64) >> np.uint64(pixel_field.shift)) & np.uint64(pixel_field.mask)
        words[:, :, word] |= (raw.T << np.uint64(bit)).astype(np.uint32)
    return words


def _packet_header(info: SensorInfo, frame_id: int) -> bytes:
    fields = PACKET_HEADER_FIELDS[info.header_type]  # type: ignore[index]
    values = {
        "packet_type": LIDAR_PACKET_TYPE,
        "frame_id": frame_id,
        "init_id": info.initialization_id or 0,
        "prod_sn": int(info.prod_sn) if info.prod_sn.isdigit() else 0,
        "alert_flags": 0,
    }
    word = 0
    for name, (offset, width) in fields.items():
        word |= (values[name] & ((1 << width) - 1)) << offset
    return word.to_bytes(info.profile.packet_header_bytes(), "little")


def encode_sweep(
    info: SensorInfo,
    fields: Mapping[str, npt.NDArray[Any]],
    column_timestamp_ns: npt.NDArray[np.int64],
    frame_id: int,
) -> npt.NDArray[np.uint8]:
    """Encode one sweep into its lidar packets, shaped (packets, packet size).

    ``fields`` maps profile field names to destaggered (H, W) images in decoded
    units (range in mm); absent fields are zero. ``column_timestamp_ns`` is
    indexed by measurement id. Every column is valid; the column window must
    cover the whole sweep.
    """
    profile = info.profile
    width = info.columns_per_frame
    per_packet = info.columns_per_packet
    if width % per_packet or info.column_window != (0, width - 1):
        raise ValueError("the encoder writes whole sweeps of whole packets only")
    frame_id %= FRAME_ID_MODULUS[info.header_type]  # type: ignore[index]
    staggered = {name: stagger(info, np.asarray(image)) for name, image in fields.items()}
    words = _pixel_words(info, staggered)
    column_header = profile.column_header_bytes()
    pixel_bytes = info.pixels_per_column * profile.pixel_bytes
    column_bytes = column_header + pixel_bytes + profile.column_footer_bytes()
    columns = np.zeros((width, column_bytes), dtype=np.uint8)
    columns[:, 0:8] = np.asarray(column_timestamp_ns, dtype="<u8").reshape(width, 1).view(np.uint8)
    measurement_id = np.arange(width, dtype="<u2")
    columns[:, 8:10] = measurement_id.reshape(width, 1).view(np.uint8)
    if profile.header == "legacy":
        columns[:, 10:12] = np.full((width, 1), frame_id, dtype="<u2").view(np.uint8)
        encoder = (np.arange(width, dtype=np.int64) * ENCODER_TICKS // width).astype("<u4")
        columns[:, 12:16] = encoder.reshape(width, 1).view(np.uint8)
        columns[:, -4:] = np.full((width, 1), STATUS_VALID_LEGACY, dtype="<u4").view(np.uint8)
    else:
        columns[:, 10:12] = np.full((width, 1), STATUS_VALID, dtype="<u2").view(np.uint8)
    columns[:, column_header : column_header + pixel_bytes] = words.astype("<u4").view(np.uint8).reshape(width, -1)
    packets = width // per_packet
    header = profile.packet_header_bytes()
    body = per_packet * column_bytes
    out = np.zeros((packets, header + body + profile.packet_footer_bytes()), dtype=np.uint8)
    out[:, header : header + body] = columns.reshape(packets, body)
    if header:
        out[:, :header] = np.frombuffer(_packet_header(info, frame_id), dtype=np.uint8)
    return out
