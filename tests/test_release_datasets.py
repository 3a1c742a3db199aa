"""A release read by Hugging Face `datasets`: through the card's configs, and from data/ by file names."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from dustdata.views.release.assemble import ReleaseRequest, make_release

import split_builds

ROOT = Path(__file__).resolve().parents[1]

#: Each split's (recording, source frame) of a load: ``card`` loads the folder (the README's
#: configs), ``data`` the data/ folder with the parquet builder.
DATASETS_LOAD = r"""
import json, sys
import datasets
release, cache, how = sys.argv[1:4]
if how == "card":
    loaded = datasets.load_dataset(release, cache_dir=cache)
else:
    loaded = datasets.load_dataset("parquet", data_dir=release + "/data", cache_dir=cache)
print(json.dumps({
    name: sorted([str(row["recording"]), int(row["source_frame"])] for row in split.select_columns(["recording", "source_frame"]))
    for name, split in loaded.items()
}))
"""


@pytest.fixture(scope="module")
def release(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("release-datasets")
    config = split_builds.make_scenes(root)
    assert split_builds.build(config, root / "out").ok
    make_release(root / "out", root / "release", ReleaseRequest("1.0.0", preview=2))
    return root / "release"


def _expected(release: Path) -> dict[str, list[list[object]]]:
    found: dict[str, list[list[object]]] = {}
    for path in sorted((release / "data").glob("*.parquet")):
        rows = pq.read_table(path, columns=["recording", "source_frame"]).to_pylist()
        found.setdefault(path.name.split("-")[0], []).extend([row["recording"], row["source_frame"]] for row in rows)
    return {split: sorted(rows) for split, rows in found.items()}


@pytest.mark.parametrize("how", ["card", "data"])
def test_datasets_loads_each_split_exactly(release: Path, datasets_python: Path, tmp_path: Path, how: str) -> None:
    result = subprocess.run(
        [datasets_python, "-c", DATASETS_LOAD, str(release), str(tmp_path / "cache"), how],
        capture_output=True,
        text=True,
        check=False,
        timeout=600,
        env={**os.environ, "HF_DATASETS_OFFLINE": "1", "HF_HUB_OFFLINE": "1"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    assert loaded == _expected(release)
    test_list = (release / "splits" / "hall" / "test.txt").read_text().splitlines()
    assert loaded["test"] == sorted([line.split("/")[0], int(line.split("/")[1])] for line in test_list)
