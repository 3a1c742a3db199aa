"""``s3dis/``: one zstd tar per subset of the build's S3DIS export, the same bytes for the same build.

Entries are relative (``Area_<k>/...`` and the shared ``meta/``), sorted, with fixed times
(``SOURCE_DATE_EPOCH``, else 0), owner 0 and modes 0644/0755. No entry is absolute or holds
``..``. zstd (through Arrow's codec) because the text layout is large: smaller than gzip -6
and much faster (``benchmarks/release.py``); ``tar --zstd -xf`` unpacks it.
"""

from __future__ import annotations

import os
import shutil
import tarfile
from typing import TYPE_CHECKING, Final

import pyarrow as pa

from dustdata.views.release.layout import S3DIS_DIR
from dustdata.views.s3dis import META_DIR, write_s3dis

if TYPE_CHECKING:
    from pathlib import Path

COMPRESSION: Final = "zstd"
SUFFIX = ".tar.zst"
_WORK = ".s3dis-work"


def fixed_time() -> int:
    """The time every archive entry carries: ``SOURCE_DATE_EPOCH``, or 0."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    return int(epoch) if epoch.isdigit() else 0


def _members(root: Path, top: str) -> list[Path]:
    """``top`` and everything below it, sorted by relative path (folders before their contents)."""
    start = root / top
    return [start, *sorted(start.rglob("*"), key=lambda path: path.relative_to(root).as_posix())]


def write_tar(archive: Path, root: Path, tops: list[str]) -> None:
    """Write ``tops`` (folders under ``root``) into a reproducible ``.tar.zst`` at ``archive``."""
    mtime = fixed_time()
    with (
        pa.output_stream(str(archive), compression=COMPRESSION) as compressed,
        tarfile.open(fileobj=compressed, mode="w", format=tarfile.PAX_FORMAT) as tar,
    ):
        for top in sorted(tops):
            for path in _members(root, top):
                info = tar.gettarinfo(str(path), arcname=path.relative_to(root).as_posix())
                info.mtime, info.uid, info.gid, info.uname, info.gname = mtime, 0, 0, "", ""
                info.mode = 0o755 if info.isdir() else 0o644
                if info.isfile():
                    with path.open("rb") as handle:
                        tar.addfile(info, handle)
                else:
                    tar.addfile(info)


def write_archives(build: Path, release: Path) -> list[Path]:
    """Export ``build`` as S3DIS (areas by subset) and archive each subset's area with ``meta/``."""
    work = release / _WORK
    try:
        summary = write_s3dis(build, work, areas="subset")
        folder = release / S3DIS_DIR
        folder.mkdir()
        archives = []
        for index, subset in enumerate(summary.area_labels, start=1):
            area = f"Area_{index}"
            if not (work / area).is_dir():
                continue
            archive = folder / f"{subset}{SUFFIX}"
            write_tar(archive, work, [area, META_DIR])
            archives.append(archive)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return archives
