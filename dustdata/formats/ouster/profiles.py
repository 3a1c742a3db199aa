"""Ouster lidar packet layouts: the bit positions of every field, per UDP profile.

Facts from Ouster's published sensor data format documentation. A pixel field
is ``(little-endian pixel word >> offset) & mask``, then shifted left by
``shift``; every field lies inside one 32-bit word. The bit positions are the
ones ouster-sdk 1.0.1 reads and writes (checked against its packet writer in
``tests/test_ouster_profiles.py``). The tables drive both the decoder (:mod:`dustdata.formats.ouster.packets`,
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


def _field(name: str, offset: int, width: int, shift: int = 0) -> PixelField:
    """A pixel field with the decoded dtype the vendor gives it."""
    return PixelField(name, offset, width, FIELD_DTYPES[name.rstrip("2")], shift)


#: Decoded dtype of each field (second returns share their first's), as the vendor's digests hash them.
FIELD_DTYPES: dict[str, np.dtype[Any]] = {
    "RANGE": U32,
    "FLAGS": U8,
    "REFLECTIVITY": U8,
    "SIGNAL": U16,
    "NEAR_IR": U16,
    "WINDOW": U8,
    "ZONE_MASK": U16,
    "R": U16,
    "G": U16,
    "B": U16,
}

#: The first word of the 19-bit-range profiles: range, flags, reflectivity (single-word returns).
_RNG19_RFL8 = (_field("RANGE", 0, 19), _field("FLAGS", 19, 5), _field("REFLECTIVITY", 24, 8))
#: The first two words of the 19-bit-range dual-return profiles: both returns' range, flags, reflectivity.
_RNG19_RFL8_DUAL = (*_RNG19_RFL8, _field("RANGE2", 32, 19), _field("FLAGS2", 51, 5), _field("REFLECTIVITY2", 56, 8))
#: Both returns' signal, the third word of the dual-return profiles.
_SIG16_DUAL = (_field("SIGNAL", 64, 16), _field("SIGNAL2", 80, 16))
#: The one word of a low-data-rate pixel: range in 8 mm steps, near-infrared in 16s.
_RNG15_RFL8_NIR8 = (
    _field("RANGE", 0, 15, shift=3),
    _field("FLAGS", 15, 1),
    _field("REFLECTIVITY", 16, 8),
    _field("NEAR_IR", 24, 8, shift=4),
)
#: The second return of the low-data-rate dual-return profiles, and the window byte after it.
_RNG15_RFL8_SECOND = (
    _field("RANGE2", 32, 15, shift=3),
    _field("FLAGS2", 47, 1),
    _field("REFLECTIVITY2", 48, 8),
    _field("WINDOW", 56, 8),
)


def _profile(name: str, pixel_bytes: int, header: HeaderType, *fields: PixelField) -> Profile:
    """A profile; dual-return when it has a second range; raw 32-bit words appended."""
    dual = any(pixel_field.name == "RANGE2" for pixel_field in fields)
    return Profile(name, pixel_bytes, (*fields, *_raw_words(pixel_bytes)), header, dual=dual)


#: Every lidar profile ouster-sdk 1.0.1 knows, by the name the metadata gives it.
PROFILES: dict[str, Profile] = {
    profile.name: profile
    for profile in (
        _profile(
            "LEGACY",
            12,
            "legacy",
            _field("RANGE", 0, 20),
            _field("FLAGS", 28, 4),
            _field("REFLECTIVITY", 32, 8),
            _field("SIGNAL", 48, 16),
            _field("NEAR_IR", 64, 16),
        ),
        _profile(
            "RNG19_RFL8_SIG16_NIR16",
            12,
            "standard",
            _field("RANGE", 0, 19),
            _field("FLAGS", 19, 5),
            _field("REFLECTIVITY", 32, 8),
            _field("SIGNAL", 48, 16),
            _field("NEAR_IR", 64, 16),
            _field("WINDOW", 88, 8),
        ),
        _profile(
            "RNG19_RFL8_SIG16_NIR16_DUAL",
            16,
            "standard",
            *_RNG19_RFL8_DUAL,
            *_SIG16_DUAL,
            _field("NEAR_IR", 96, 16),
            _field("WINDOW", 120, 8),
        ),
        _profile("RNG15_RFL8_NIR8", 4, "standard", *_RNG15_RFL8_NIR8),
        _profile("RNG15_RFL8_NIR8_DUAL", 8, "standard", *_RNG15_RFL8_NIR8, *_RNG15_RFL8_SECOND),
        _profile("FUSA_RNG15_RFL8_NIR8_DUAL", 8, "fusa", *_RNG15_RFL8_NIR8, *_RNG15_RFL8_SECOND),
        _profile("RNG15_RFL8_WIN8", 4, "standard", *_RNG15_RFL8_NIR8[:3], _field("WINDOW", 24, 8)),
        # Five words, of which the vendor decodes the dual-return fields of the first four.
        _profile("FIVE_WORD_PIXEL", 20, "standard", *_RNG19_RFL8_DUAL, *_SIG16_DUAL, _field("NEAR_IR", 96, 16)),
        _profile(
            "RNG19_RFL8_SIG16_NIR16_ZONE16",
            12,
            "standard",
            _field("RANGE", 0, 19),
            _field("FLAGS", 19, 5),
            _field("REFLECTIVITY", 32, 8),
            _field("WINDOW", 40, 8),
            _field("SIGNAL", 48, 16),
            _field("NEAR_IR", 64, 16),
            _field("ZONE_MASK", 80, 16),
        ),
        _profile(
            "RNG15_RFL8_NIR8_ZONE16",
            8,
            "standard",
            *_RNG15_RFL8_NIR8,
            _field("ZONE_MASK", 32, 16),
            _field("WINDOW", 48, 8),
        ),
        _profile(
            "RNG19_RFL8_SIG16_ZONE16_DUAL",
            16,
            "standard",
            *_RNG19_RFL8_DUAL,
            *_SIG16_DUAL,
            _field("ZONE_MASK", 96, 16),
            _field("WINDOW", 120, 8),
        ),
        _profile(
            "RNG19_RFL8_SIG16_NIR16_RGB16",
            16,
            "standard",
            *_RNG19_RFL8,
            _field("SIGNAL", 32, 16),
            _field("NEAR_IR", 48, 16),
            _field("R", 64, 16),
            _field("G", 80, 16),
            _field("B", 96, 16),
        ),
        _profile(
            "RNG19_RFL8_SIG16_NIR16_RGB16_DUAL",
            20,
            "standard",
            *_RNG19_RFL8_DUAL,
            *_SIG16_DUAL,
            _field("NEAR_IR", 96, 16),
            _field("R", 112, 16),
            _field("G", 128, 16),
            _field("B", 144, 16),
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


#: Beams and columns per packet of the sensors Ouster makes, for recognising lidar packets without metadata.
SENSOR_BEAMS = (8, 16, 32, 64, 128)
SENSOR_COLUMNS_PER_PACKET = (8, 16, 32)


def lidar_packet_sizes() -> frozenset[int]:
    """Every size a lidar packet of any profile, beam count and columns per packet has."""
    return frozenset(
        packet_size(profile, beams, per_packet)
        for profile in PROFILES.values()
        for beams in SENSOR_BEAMS
        for per_packet in SENSOR_COLUMNS_PER_PACKET
    )


def header_bytes(header: HeaderType, name: str) -> slice:
    """Where a (byte-aligned) packet header field is: every field of both non-legacy headers is."""
    offset, width = PACKET_HEADER_FIELDS[header][name]
    return slice(offset // 8, (offset + width) // 8)
