"""`[exports]` in a build: a recording whose labels did not change is not rewritten (its files are linked)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pytest
from test_build import tree_bytes

from dustdata.dataset.labels import write_manual_labels
from dustdata.dataset.store import iter_frames
from dustdata.views.exports import EXPORTERS
from dustdata.views.reuse import STATE_FILE

from split_builds import build, make_scenes

if TYPE_CHECKING:
    from pathlib import Path


def owner(export_format: str, export: Path, relative: str) -> str | None:
    """The recording a file of the export belongs to (None for files of the whole export)."""
    parts = relative.split("/")
    if export_format == "s3dis":
        # Area_<k>/<recording>_<frame>/...
        return parts[1].rsplit("_", 1)[0] if len(parts) > 2 and parts[0].startswith("Area_") else None
    if parts[0] == "sequences" and len(parts) > 2:
        table = (export / "sequences.tsv").read_text(encoding="utf-8").splitlines()[1:]
        return dict(line.split("\t")[:2] for line in table).get(parts[1])
    return None


@pytest.mark.parametrize("export_format", ["s3dis", "kitti"])
def test_only_the_relabeled_recording_is_rewritten(tmp_path: Path, export_format: str) -> None:
    config = make_scenes(tmp_path / "data", f'\n[exports]\nformats = ["{export_format}"]\n')
    out = tmp_path / "build"
    assert build(config, out).ok
    export = out / "exports" / export_format

    def inodes() -> dict[str, int]:
        return {p.relative_to(export).as_posix(): p.stat().st_ino for p in export.rglob("*") if p.is_file()}

    before = inodes()
    first = next(iter_frames(out, "h1"))
    pick = np.arange(3)
    labels = pa.table(
        {
            "source_frame": np.full(3, int(first.attrs["source_frame"]), dtype=np.uint32),
            "ring": first.points["ring"][pick],
            "column": first.points["column"][pick],
            "echo": first.points["echo"][pick],
            "label": (1 - first.points["label"][pick].clip(0, 1)).astype(np.uint8),
        }
    )
    write_manual_labels(out, "h1", labels)
    assert build(config, out).ok
    after = inodes()
    owned = {name: owner(export_format, export, name) for name in after}
    changed = [name for name, recording in owned.items() if recording == "h1"]
    unchanged = [name for name, recording in owned.items() if recording not in {None, "h1"}]
    assert changed
    assert unchanged
    assert all(after[name] == before[name] for name in unchanged)  # hard-linked from the last export
    assert all(after[name] != before.get(name) for name in changed)  # written again
    fresh = tmp_path / "fresh"
    EXPORTERS[export_format](out, fresh)
    assert {k: v for k, v in tree_bytes(export).items() if k != STATE_FILE} == {
        k: v for k, v in tree_bytes(fresh).items() if k != STATE_FILE
    }
