"""Ouster lidar packets: byte layout, frame ids, packet and column headers, pixel fields."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.formats.ouster.profiles import PACKET_HEADER_FIELDS, PixelField, Profile, header_field

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

    from dustdata.formats.ouster.metadata import SensorInfo


#: One lidar packet's bytes: a copy, or a view of a mapped capture.
Packet = bytes | memoryview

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
class HeaderField:
    """One column header field of a run of packets: where it lies, worked out once for every sweep of that size.

    ``index`` counts 16-bit items for 2-byte fields, else 32-bit words (an 8-byte field is two,
    from a 4-byte boundary); None when the header kind has no such field (zeros).
    """

    index: npt.NDArray[np.intp] | None
    columns: int
    width: int
    dtype: np.dtype[Any]

    def read(self, data: npt.NDArray[np.uint8]) -> npt.NDArray[Any]:
        """The field's values in ``data`` (whole 32-bit words)."""
        if self.index is None:
            return np.zeros(self.columns, dtype=self.dtype)
        if self.width == 2:
            return data.view("<u2").take(self.index).astype(self.dtype, copy=False)
        words = data.view("<u4")
        values = words.take(self.index).astype(self.dtype)
        if self.width == 8:  # the high word after the low one (an unaligned 64-bit view would be copied whole)
            values |= words.take(self.index + 1).astype(self.dtype) << self.dtype.type(32)
        return values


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
        return self.header_field(column_offset, name).read(data)

    def header_field(self, column_offset: npt.NDArray[np.intp], name: str) -> HeaderField:
        """Where one column header field of the columns starting at ``column_offset`` lies (to read it often)."""
        dtype = COLUMN_HEADER_DTYPES[name]
        place = COLUMN_HEADER_FIELDS["legacy" if self.profile.header == "legacy" else "standard"].get(name)
        if place is None:
            return HeaderField(None, len(column_offset), 0, dtype)
        at, width = place
        start = column_offset + (at if at >= 0 else self.column_bytes + at)
        # indices of whole items: 2 bytes at a 2-byte boundary, else 32-bit words (8 bytes: two)
        return HeaderField(start >> 1 if width == 2 else start >> 2, len(column_offset), width, dtype)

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
