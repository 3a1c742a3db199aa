"""``dustdata release``: put a release folder together from a build, beside the target, then swap it in.

Order: data (Parquet), splits, S3DIS archives, preview, then what describes them (card,
croissant.json, provenance, changelog) and last ``SHA256SUMS`` over all of it. Every part
is a function of the build, the version and the config, so two releases of one build are
byte-identical (see ``docs/release.md``).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from dustdata.dataset.splits import SPLITS_DIR as BUILD_SPLITS_DIR
from dustdata.dataset.splits import SPLITS_FILE
from dustdata.dataset.stats import build_stats
from dustdata.files import replace_folder
from dustdata.views.parquet import DATA_DIR as EXPORT_DATA_DIR
from dustdata.views.parquet import write_parquet
from dustdata.views.release.archives import write_archives
from dustdata.views.release.card import card_text
from dustdata.views.release.changelog import changelog_text, changes, check_version_rule, previous_release
from dustdata.views.release.checksums import sums_text
from dustdata.views.release.contents import count_data
from dustdata.views.release.croissant import croissant_text
from dustdata.views.release.layout import (
    CARD_FILE,
    CHANGELOG_FILE,
    CROISSANT_FILE,
    DATA_DIR,
    ENTRIES,
    KIND,
    PROVENANCE_FILE,
    SPLITS_DIR,
    SUMS_FILE,
    ReleaseError,
    parse_version,
)
from dustdata.views.release.metadata import release_metadata
from dustdata.views.release.provenance import provenance_document, provenance_text, schema_digest

_PARQUET_WORK = ".parquet-work"


@dataclass(frozen=True, slots=True)
class ReleaseRequest:
    """What to release: the version, and optionally the config, previous release and preview size."""

    version: str
    config: Path | None = None
    previous: Path | None = None
    preview: int = 0


@dataclass(frozen=True, slots=True)
class ReleaseSummary:
    """What :func:`make_release` wrote."""

    out: Path
    version: str
    files: int
    point_clouds: int

    def describe(self) -> str:
        """One line for the terminal."""
        return f"{self.out}: release {self.version}, {self.files} files, {self.point_clouds} point clouds"


def _write_data(build: Path, release: Path) -> None:
    """``data/``: the Parquet export's data files (its card and state are not part of a release)."""
    work = release / _PARQUET_WORK
    try:
        summary = write_parquet(build, work)
        if not summary.files:
            msg = f"{build}: no point cloud is in a split (give the subsets a split target, then dustdata split)"
            raise ReleaseError(msg)
        (work / EXPORT_DATA_DIR).rename(release / DATA_DIR)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _copy_splits(build: Path, release: Path) -> None:
    """``splits/``: the build's split lists and ``splits.json``, none of its caches."""
    source = build / BUILD_SPLITS_DIR
    if not (source / SPLITS_FILE).is_file():
        raise ReleaseError(f"{build}: has no split lists ({BUILD_SPLITS_DIR}/{SPLITS_FILE}); run dustdata split")
    target = release / SPLITS_DIR
    target.mkdir()
    shutil.copyfile(source / SPLITS_FILE, target / SPLITS_FILE)
    for listing in sorted(source.glob("*/*.txt")):
        (target / listing.parent.name).mkdir(exist_ok=True)
        shutil.copyfile(listing, target / listing.parent.name / listing.name)


def _write_text(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8", newline="\n")


def make_release(build: Path, out: Path, request: ReleaseRequest) -> ReleaseSummary:
    """Write the release of ``build`` at version ``request.version`` into ``out`` (created or replaced).

    Raises:
        ReleaseError: bad version, config not the build's, version not after ``--previous``.
        SplitError, StoreError: the build has no valid split lists or cannot be read.
        OutputError: ``out`` is not a release folder of ours.
    """
    build, out = Path(build), Path(out)
    parse_version(request.version)
    metadata = release_metadata(build, request.version, request.config)
    previous = previous_release(request.previous, request.version) if request.previous is not None else None
    with replace_folder(out, KIND, ENTRIES) as folder:
        _write_data(build, folder)
        _copy_splits(build, folder)
        write_archives(build, folder)
        if request.preview > 0:
            from dustdata.views.release.preview import write_preview  # noqa: PLC0415 - rerun is slow to import

            write_preview(build, folder, request.preview)
        contents = count_data(folder / DATA_DIR)
        if previous is not None:
            check_version_rule(
                request.version, previous, schema_digest(build), bool(changes(contents, previous.contents))
            )
        _write_text(folder / CARD_FILE, card_text(metadata, build_stats(build), contents.counts))
        _write_text(folder / CROISSANT_FILE, croissant_text(folder, metadata))
        document = provenance_document(build, metadata, None if previous is None else previous.version)
        _write_text(folder / PROVENANCE_FILE, provenance_text(document))
        _write_text(folder / CHANGELOG_FILE, changelog_text(metadata.version, contents, previous))
        sums = sums_text(folder)
        _write_text(folder / SUMS_FILE, sums)
    point_clouds = sum(row[0] for row in contents.counts.values())
    return ReleaseSummary(out, request.version, len(sums.splitlines()) + 1, point_clouds)
