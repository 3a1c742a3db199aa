"""Input formats. Every source yields :class:`dustdata.frame.Frame` objects.

:func:`open_source` picks the source for a path: Ouster PCAP/pcapng captures
(with their metadata JSON) or ROS bags (ROS 1 ``.bag``, ROS 2 directories,
bare ``.mcap``/``.db3``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from dustdata.errors import DustdataError

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.sources.base import Source

BAG_SUFFIXES = {".bag", ".mcap", ".db3"}


def open_source(path: Path, *, meta: Path | None = None, **options: Any) -> Source:
    """Open ``path`` with the source its format needs.

    ``options`` are source specific (e.g. ``points_topic`` for bags) and are
    ignored by sources that do not know them only when they are ``None``.
    """
    if not path.exists():
        raise DustdataError(f"{path}: no such file or directory")
    suffix = path.suffix.lower()
    if path.is_dir() or suffix in BAG_SUFFIXES:
        from dustdata.sources.rosbag.source import BagSource  # noqa: PLC0415 - optional heavy import

        return BagSource(path, meta=meta, **options)
    from dustdata.sources.ouster_pcap import PcapSource  # noqa: PLC0415

    unknown = {key: value for key, value in options.items() if value is not None}
    if unknown:
        raise DustdataError(f"{path}: options {sorted(unknown)} do not apply to a PCAP capture")
    return PcapSource(path, meta=meta)
