"""Input formats. Every source yields :class:`dustdata.frame.Frame` objects.

:func:`open_source` picks the source for a path by what the file holds (its
first bytes), not by its name: Ouster PCAP/pcapng captures (with their
metadata JSON) or ROS bags (ROS 1 ``.bag``, ROS 2 directories, bare
``.mcap``/``.db3``). Anything else is refused with what it is, when known.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Literal

from dustdata.errors import DustdataError
from dustdata.formats.pcap.constants import PCAP_MAGICS, PCAPNG_SHB

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

    from dustdata.sources.base import Source

BAG_SUFFIXES = {".bag", ".mcap", ".db3"}

#: First bytes of the recordings we read.
_BAG_MAGICS = (b"#ROSBAG V", b"\x89MCAP", b"SQLite format 3\x00")
#: First bytes of files people hand us by mistake, and what they are.
_OTHER_MAGICS = {
    b"PAR1": "a Parquet file",
    b"PK\x03\x04": "a zip archive",
    b"\x1f\x8b": "a gzip file (decompress it first)",
    b"\x28\xb5\x2f\xfd": "a zstd file (decompress it first)",
    b"BZh": "a bzip2 file (decompress it first)",
    b"\xfd7zXZ\x00": "an xz file (decompress it first)",
}
_EXPECTED = "expected a pcap/pcapng capture or a ROS bag"


def open_source(
    path: Path, *, meta: Path | Sequence[Path] | None = None, sensor: str | None = None, **options: Any
) -> Source:
    """Open ``path`` with the source its format needs.

    ``meta`` is the Ouster metadata (one file per sensor of a capture),
    ``sensor`` the serial of the capture's sensor to read. ``options`` are
    source specific (e.g. ``points_topic`` for bags) and are ignored by
    sources that do not know them only when they are ``None``.

    Raises:
        DustdataError: ``path`` is missing or not a recording (the message says what it is).
    """
    if recording_format(path) == "bag":
        from dustdata.sources.rosbag.source import BagSource  # noqa: PLC0415 - optional heavy import

        if sensor is not None:
            raise DustdataError(f"{path}: a sensor serial picks a sensor of a capture; a bag's lidar is a topic")
        if meta is not None and not isinstance(meta, str | os.PathLike):
            if len(meta) > 1:
                raise DustdataError(f"{path}: a ROS bag takes one metadata file, not {len(meta)}")
            meta = meta[0] if meta else None
        return BagSource(path, meta=meta, **options)
    from dustdata.sources.ouster_pcap import PcapSource  # noqa: PLC0415

    unknown = {key: value for key, value in options.items() if value is not None}
    if unknown:
        raise DustdataError(f"{path}: options {sorted(unknown)} do not apply to a PCAP capture")
    return PcapSource(path, meta=meta, sensor=sensor)


def recording_format(path: Path) -> Literal["pcap", "bag"]:
    """What ``path`` holds, from its first bytes: a capture or a bag (a directory is a ROS 2 bag).

    Raises:
        DustdataError: ``path`` is missing, unreadable, empty or of another format.
    """
    if not path.exists():
        raise DustdataError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "frames.parquet").is_file():
            raise DustdataError(f"not a recording: {path} is a dustdata store; {_EXPECTED}")
        return "bag"
    try:
        with path.open("rb") as file:
            head = file.read(16)
    except OSError as error:
        raise DustdataError(f"{path}: cannot read: {error.strerror or error}") from error
    if head[:4] in PCAP_MAGICS or head[:4] == PCAPNG_SHB:
        return "pcap"
    if head.startswith(_BAG_MAGICS):
        return "bag"
    if not head:
        raise DustdataError(f"{path}: empty file, {_EXPECTED}")
    for magic, what in _OTHER_MAGICS.items():
        if head.startswith(magic):
            raise DustdataError(f"not a recording: {path} is {what}; {_EXPECTED}")
    if head.lstrip()[:1] in (b"{", b"["):
        raise DustdataError(f"not a recording: {path} is a JSON file (Ouster metadata goes with --meta); {_EXPECTED}")
    raise DustdataError(f"{path}: unknown format, not a pcap/pcapng capture or a ROS bag")
