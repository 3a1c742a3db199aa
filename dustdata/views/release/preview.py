"""``preview/``: the first frames of each subset, small enough to download before the release.

``preview/frames.parquet`` holds the first N frames of each subset's first recording (by
name), one row per point cloud as in ``data/``; ``preview/qa.rrd`` shows the same frames in
Rerun (points by class, range images, reference model). The Parquet is the same bytes for
the same build; the ``.rrd`` is not: Rerun stamps its rows with ids made from the clock.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING

import pyarrow.parquet as pq

from dustdata.dataset.store import iter_frames
from dustdata.views.parquet import ZSTD_LEVEL, carried_columns, frame_row, row_schema
from dustdata.views.release.layout import PREVIEW_DIR
from dustdata.views.release.metadata import read_manifest

if TYPE_CHECKING:
    from pathlib import Path

PREVIEW_FRAMES = "frames.parquet"
PREVIEW_RRD = "qa.rrd"


def preview_recordings(build: Path) -> list[tuple[str, str]]:
    """(subset, its first recording by name) for every subset with a recording, in config order."""
    manifest = read_manifest(build)
    names = sorted((entry["subset"], entry["name"]) for entry in manifest.get("recordings", []))
    first = dict(reversed(names))
    return [(entry["name"], first[entry["name"]]) for entry in manifest.get("subsets", []) if entry["name"] in first]


def write_preview(build: Path, release: Path, frames: int) -> None:
    """Write ``preview/`` with ``frames`` frames per subset."""
    from dustdata.views.rerun.qa import write_rrd  # noqa: PLC0415 - rerun is slow to import
    from dustdata.views.rerun.selection import select  # noqa: PLC0415

    chosen = preview_recordings(build)
    folder = release / PREVIEW_DIR
    folder.mkdir()
    carried = carried_columns(build)
    writer = pq.ParquetWriter(
        folder / PREVIEW_FRAMES,
        row_schema(carried),
        compression="zstd",
        compression_level=ZSTD_LEVEL,
        use_dictionary=False,
        store_schema=False,
    )
    with writer:
        for subset, recording in chosen:
            for frame in itertools.islice(iter_frames(build, recording), frames):
                writer.write_batch(frame_row(frame, subset, carried))
    write_rrd(select(build, [recording for _, recording in chosen], slice(0, frames)), folder / PREVIEW_RRD)
