"""Ouster lidar packet layouts: the bit positions of every field, per UDP profile.

Facts from Ouster's published sensor data format documentation. A pixel field
is ``(little-endian pixel word >> offset) & mask``, then shifted left by
``shift``. The tables drive both the decoder (:mod:`dustdata.formats.ouster.packets`,
:mod:`dustdata.formats.ouster.sweeps`) and the encoder (:mod:`dustdata.formats.ouster.encode`),
so the two cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

HeaderType = Literal["legacy", "standard", "fusa"]


@dataclass(frozen=True, slots=True)
class PixelField:
    """One field inside a pixel: bit ``offset``, bit ``width``, left ``shift``, decoded dtype."""

    name: str
    offset: int
    width: int
    dtype: np.dtype[Any]
    shift: int = 0

    @property
    def mask(self) -> int:
        """Bit mask of the raw field before shifting."""
        return (1 << self.width) - 1


@dataclass(frozen=True, slots=True)
class Profile:
    """A lidar UDP profile: pixel size, fields and which packet header it uses."""

    name: str
    pixel_bytes: int
    fields: tuple[PixelField, ...]
    header: HeaderType
    dual: bool

    def field(self, name: str) -> PixelField | None:
        """The field called ``name``, if the profile has it."""
        for pixel_field in self.fields:
            if pixel_field.name == name:
                return pixel_field
        return None

    @property
    def field_names(self) -> tuple[str, ...]:
        """Names of the profile's pixel fields."""
        return tuple(pixel_field.name for pixel_field in self.fields)

    def column_header_bytes(self) -> int:
        """Bytes of a column header (timestamp, measurement id, status...)."""
        return 16 if self.header == "legacy" else 12

    def column_footer_bytes(self) -> int:
        """Bytes after a column's pixels (LEGACY keeps its status there)."""
        return 4 if self.header == "legacy" else 0

    def packet_header_bytes(self) -> int:
        """Bytes of the packet header."""
        return 0 if self.header == "legacy" else 32

    def packet_footer_bytes(self) -> int:
        """Bytes of the packet footer."""
        return 0 if self.header == "legacy" else 32


U8 = np.dtype(np.uint8)
U16 = np.dtype(np.uint16)
U32 = np.dtype(np.uint32)


def _raw_words(pixel_bytes: int) -> tuple[PixelField, ...]:
    return tuple(PixelField(f"RAW32_WORD{index + 1}", 32 * index, 32, U32) for index in range(pixel_bytes // 4))


#: Reflectivity, signal and near-infrared: the second and third words of both 12-byte single-return pixels.
_RFL8_SIG16_NIR16 = (
    PixelField("REFLECTIVITY", 32, 8, U8),
    PixelField("SIGNAL", 48, 16, U16),
    PixelField("NEAR_IR", 64, 16, U16),
)
#: The one word of a low-data-rate pixel, which is also the first return of a FUSA dual-return pixel.
_RNG15_RFL8_NIR8 = (
    PixelField("RANGE", 0, 15, U32, shift=3),
    PixelField("FLAGS", 15, 1, U8),
    PixelField("REFLECTIVITY", 16, 8, U8),
    PixelField("NEAR_IR", 24, 8, U16, shift=4),
)

PROFILES: dict[str, Profile] = {
    profile.name: profile
    for profile in (
        Profile(
            "LEGACY",
            12,
            (PixelField("RANGE", 0, 20, U32), PixelField("FLAGS", 28, 4, U8), *_RFL8_SIG16_NIR16, *_raw_words(12)),
            "legacy",
            dual=False,
        ),
        Profile(
            "RNG19_RFL8_SIG16_NIR16",
            12,
            (PixelField("RANGE", 0, 19, U32), PixelField("FLAGS", 19, 5, U8), *_RFL8_SIG16_NIR16, *_raw_words(12)),
            "standard",
            dual=False,
        ),
        Profile(
            "RNG19_RFL8_SIG16_NIR16_DUAL",
            16,
            (
                PixelField("RANGE", 0, 19, U32),
                PixelField("FLAGS", 19, 5, U8),
                PixelField("REFLECTIVITY", 24, 8, U8),
                PixelField("RANGE2", 32, 19, U32),
                PixelField("FLAGS2", 51, 5, U8),
                PixelField("REFLECTIVITY2", 56, 8, U8),
                PixelField("SIGNAL", 64, 16, U16),
                PixelField("SIGNAL2", 80, 16, U16),
                PixelField("NEAR_IR", 96, 16, U16),
                *_raw_words(16),
            ),
            "standard",
            dual=True,
        ),
        Profile("RNG15_RFL8_NIR8", 4, (*_RNG15_RFL8_NIR8, *_raw_words(4)), "standard", dual=False),
        Profile(
            "FUSA_RNG15_RFL8_NIR8_DUAL",
            8,
            (
                *_RNG15_RFL8_NIR8,
                PixelField("RANGE2", 32, 15, U32, shift=3),
                PixelField("FLAGS2", 47, 1, U8),
                PixelField("REFLECTIVITY2", 48, 8, U8),
                *_raw_words(8),
            ),
            "fusa",
            dual=True,
        ),
    )
}

#: Packet header fields (bit offset, width) of the non-legacy headers.
PACKET_HEADER_FIELDS: dict[HeaderType, dict[str, tuple[int, int]]] = {
    "standard": {
        "packet_type": (0, 16),
        "frame_id": (16, 16),
        "init_id": (32, 24),
        "prod_sn": (56, 40),
        "alert_flags": (96, 8),
    },
    "fusa": {
        "packet_type": (0, 8),
        "init_id": (8, 24),
        "frame_id": (32, 32),
        "alert_flags": (64, 8),
        "prod_sn": (88, 40),
    },
}

#: Frame ids wrap at this modulus.
FRAME_ID_MODULUS: dict[HeaderType, int] = {"legacy": 1 << 16, "standard": 1 << 16, "fusa": 1 << 32}

#: Lidar modes: columns per frame and rotation rate (Hz).
LIDAR_MODES: dict[str, tuple[int, int]] = {
    "512x10": (512, 10),
    "512x20": (512, 20),
    "1024x10": (1024, 10),
    "1024x20": (1024, 20),
    "2048x10": (2048, 10),
    "4096x5": (4096, 5),
}


def packet_size(profile: Profile, pixels_per_column: int, columns_per_packet: int) -> int:
    """Bytes of one lidar packet of this profile and geometry."""
    column = profile.column_header_bytes() + pixels_per_column * profile.pixel_bytes + profile.column_footer_bytes()
    return profile.packet_header_bytes() + columns_per_packet * column + profile.packet_footer_bytes()


def header_field(header: bytes | memoryview, offset: int, width: int) -> int:
    """Read a little-endian bit field from a packet header."""
    first = offset // 8
    last = (offset + width + 7) // 8
    word = int.from_bytes(header[first:last], "little")
    return (word >> (offset % 8)) & ((1 << width) - 1)
