"""The training Parquet (and so a release) carries the temporal features when the build stores them."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow.parquet as pq

from dustdata.dataset.store import iter_frames
from dustdata.views.parquet import ROW_SCHEMA, carried_columns, row_schema, write_parquet
from dustdata.views.release.assemble import ReleaseRequest, make_release
from dustdata.views.release.verify import verify_release

from split_builds import build, make_scenes

if TYPE_CHECKING:
    from pathlib import Path


def test_temporal_columns_travel_into_the_export_and_the_release(tmp_path: Path) -> None:
    config = make_scenes(tmp_path / "data", "\n[defaults]\ntemporal = { k = 2 }\n")
    out = tmp_path / "build"
    assert build(config, out).ok
    carried = carried_columns(out)
    assert carried[:4] == ("prev_dx", "prev_dy", "prev_dz", "prev_distance")
    assert len(carried) == 4 + 3 * 2  # distance, intensity and weight of each of the k = 2 neighbours
    export = tmp_path / "hf"
    write_parquet(out, export)
    files = sorted((export / "data").glob("*.parquet"))
    assert files
    for path in files:
        assert pq.read_schema(path).names == row_schema(carried).names
    rows = pq.read_table(files[0]).to_pylist()
    for row in rows[:3]:
        (frame,) = (item for item in iter_frames(out, row["recording"]) if item.frame == row["frame"])
        for name in carried:
            np.testing.assert_array_equal(np.asarray(row[name], dtype=np.float32), frame.points[name])
    release = tmp_path / "release"
    make_release(out, release, ReleaseRequest("1.0.0"))
    report = verify_release(release)
    assert report.ok, report.describe()
    for path in (release / "data").glob("*.parquet"):
        assert pq.read_schema(path).names == row_schema(carried).names


def test_a_build_without_temporal_features_exports_the_plain_row_schema(tmp_path: Path) -> None:
    config = make_scenes(tmp_path / "data")
    out = tmp_path / "build"
    assert build(config, out).ok
    assert carried_columns(out) == ()
    write_parquet(out, tmp_path / "hf")
    for path in (tmp_path / "hf" / "data").glob("*.parquet"):
        assert pq.read_schema(path).names == ROW_SCHEMA.names
