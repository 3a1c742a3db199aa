"""What a release's ``data/`` holds, counted from the files: the card states it, ``verify`` recounts it."""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dustdata.frame import LABEL_DUST
from dustdata.views.parquet import HF_SPLITS

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

#: Data file names: ``<split>-NNNNN-of-MMMMM.parquet``.
SHARD_NAME = re.compile(r"^(?P<split>train|validation|test)-[0-9]{5}-of-[0-9]{5}\.parquet$")
BEGIN = "<!-- dustdata:contents:begin -->"
END = "<!-- dustdata:contents:end -->"
HEADER = "| subset | split | point clouds | points | dust points |"
_ROW = re.compile(
    r"^\| (?P<subset>[^|]+) \| (?P<split>[^|]+) \| (?P<clouds>[0-9]+) \| (?P<points>[0-9]+) \| (?P<dust>[0-9]+) \|$"
)

Counts = dict[tuple[str, str], tuple[int, int, int]]


@dataclass(frozen=True, slots=True)
class DataContents:
    """Per (subset, Hugging Face split): point clouds, points, dust points; each split's frames.

    ``labels``: per frame (recording, source frame) its subset, split and the sha256 of its labels.
    """

    counts: Counts
    frames: dict[str, frozenset[tuple[str, int]]]
    labels: dict[tuple[str, int], tuple[str, str, str]]


def data_files(data: Path) -> list[Path]:
    """The data files of ``data/``, sorted by name."""
    return sorted(path for path in data.iterdir() if SHARD_NAME.match(path.name))


def count_data(data: Path) -> DataContents:
    """Count ``data/``: reads the key columns and the label lists only."""
    totals: dict[tuple[str, str], list[int]] = {}
    frames: dict[str, set[tuple[str, int]]] = {split: set() for split in HF_SPLITS.values()}
    digests: dict[tuple[str, int], tuple[str, str, str]] = {}
    for path in data_files(data):
        split = SHARD_NAME.match(path.name)["split"]  # type: ignore[index]
        table = pq.read_table(path, columns=["recording", "subset", "source_frame", "n_points", "label"])
        labels = cast("pa.ListArray[Any]", table.column("label").combine_chunks())
        for recording, subset, source, points, dust, digest in zip(
            table.column("recording").to_pylist(),
            table.column("subset").to_pylist(),
            table.column("source_frame").to_pylist(),
            table.column("n_points").to_pylist(),
            _dust_per_row(labels),
            _label_digests(labels),
            strict=True,
        ):
            row = totals.setdefault((subset, split), [0, 0, 0])
            row[0] += 1
            row[1] += points
            row[2] += dust
            frames[split].add((recording, source))
            digests[recording, source] = (subset, split, digest)
    counts = {key: (row[0], row[1], row[2]) for key, row in sorted(totals.items())}
    return DataContents(counts, {split: frozenset(keys) for split, keys in frames.items()}, digests)


def _dust_per_row(labels: pa.ListArray[Any]) -> list[int]:
    """Dust points of each row of a list column, without a loop over points."""
    offsets = labels.offsets.to_numpy().astype(np.int64)
    is_dust = np.asarray(labels.values.to_numpy(zero_copy_only=False) == LABEL_DUST, dtype=np.int64)
    cumulative = np.concatenate([[0], np.cumsum(is_dust)])
    return [int(value) for value in cumulative[offsets[1:]] - cumulative[offsets[:-1]]]


def _label_digests(labels: pa.ListArray[Any]) -> list[str]:
    """The sha256 of each row's labels (one hash per point cloud, over its bytes)."""
    offsets = labels.offsets.to_numpy().astype(np.int64)
    values = np.ascontiguousarray(labels.values.to_numpy(zero_copy_only=False), dtype=np.uint8)
    return [
        hashlib.sha256(values[start:end].tobytes()).hexdigest()
        for start, end in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True)
    ]


def contents_table(counts: Counts, subsets: Sequence[str] = ()) -> str:
    """The card's contents table (``subsets`` in this order, then splits in theirs), between markers."""
    splits = list(HF_SPLITS.values())
    order = {name: index for index, name in enumerate(subsets)}

    def place(key: tuple[str, str]) -> tuple[int, str, int]:
        return (order.get(key[0], len(order)), key[0], splits.index(key[1]) if key[1] in splits else len(splits))

    lines = [BEGIN, HEADER, "|---|---|---:|---:|---:|"]
    lines += [
        f"| {subset} | {split} | {counts[subset, split][0]} | {counts[subset, split][1]} | {counts[subset, split][2]} |"
        for subset, split in sorted(counts, key=place)
    ]
    return "\n".join([*lines, END])


def parse_contents(card: str) -> Counts | None:
    """The contents table of a card, or None when it has none."""
    begin, end = card.find(BEGIN), card.find(END)
    if begin < 0 or end < begin:
        return None
    counts: Counts = {}
    for line in card[begin + len(BEGIN) : end].splitlines():
        match = _ROW.match(line.strip())
        if match is not None:
            key = (match["subset"].strip(), match["split"].strip())
            counts[key] = (int(match["clouds"]), int(match["points"]), int(match["dust"]))
    return counts
