"""Reading a build's split lists: file order kept, malformed lines named by file and line."""

from __future__ import annotations

from pathlib import Path

import pytest

from dustdata.dataset.splits import read_split_lists
from dustdata.errors import StoreError


def write(build: Path, subset: str, texts: dict[str, str]) -> None:
    folder = build / "splits" / subset
    folder.mkdir(parents=True, exist_ok=True)
    for split in ("train", "val", "test"):
        (folder / f"{split}.txt").write_text(texts.get(split, ""), encoding="utf-8")


def test_lists_keep_file_order_per_subset_and_split(tmp_path: Path) -> None:
    write(tmp_path, "yard", {"train": "m1/7\nm1/0\nm-2.b_c/12\n", "test": "m1/3"})
    write(tmp_path, "interior", {"val": "s1/4\n"})
    (tmp_path / "splits" / "splits.json").write_text("{}", encoding="utf-8")  # not a subset
    (tmp_path / "splits" / ".yard.tmp-0123abcd").mkdir()  # an interrupted write's leftover
    assert read_split_lists(tmp_path) == {
        "interior": {"train": [], "val": [("s1", 4)], "test": []},
        "yard": {"train": [("m1", 7), ("m1", 0), ("m-2.b_c", 12)], "val": [], "test": [("m1", 3)]},
    }


def test_a_build_without_lists_has_none(tmp_path: Path) -> None:
    assert read_split_lists(tmp_path) == {}


@pytest.mark.parametrize(
    "line",
    ["m1", "m1/", "/3", "m1/-1", "m1/01", "m1/3.0", "m1/3 ", " m1/3", "m1/3/4", ".m1/3", "m 1/3", "", "m1\\3"],
)
def test_a_malformed_line_names_file_and_line(tmp_path: Path, line: str) -> None:
    write(tmp_path, "yard", {"val": f"m1/1\n{line}\nm1/2\n"})
    path = tmp_path / "splits" / "yard" / "val.txt"
    with pytest.raises(StoreError, match=rf"^{path}: line 2: .* is not <recording>/<source frame>$"):
        read_split_lists(tmp_path)


def test_a_missing_list_beside_its_siblings_is_one_line(tmp_path: Path) -> None:
    write(tmp_path, "yard", {"train": "m1/1\n"})
    (tmp_path / "splits" / "yard" / "test.txt").unlink()
    with pytest.raises(StoreError, match=r"yard/test.txt: missing split list"):
        read_split_lists(tmp_path)
