"""``dustdata stats``: UCHILE-Dust's Table 3 for a build, and the split report of ``dustdata split``.

Per subset (config order): recordings, point clouds and points (counted in
``frames.parquet``), % dust (the dust points ``manifest.json`` counted in the point
files), the raw format (from the recordings' input files) and the train/val/test
shares the split manifests achieved (``splits/splits.json``; blank when the subset is not
split or the build has no splits). Three renderings: an aligned table, Markdown (what a
release card embeds) and JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import TYPE_CHECKING, Any

from dustdata.dataset.config import SPLIT_NAMES
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.splits import SPLITS_DIR, SPLITS_FILE
from dustdata.dataset.store import read_frames
from dustdata.errors import StoreError

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

#: What a recording's input file says about its raw format (by suffix); others are not the recording.
RAW_FORMATS = {".pcap": "PCAP", ".pcapng": "PCAP", ".bag": "ROS bag", ".mcap": "ROS bag", ".db3": "ROS bag"}
#: Input suffixes that are never the raw recording (metadata, ground truth, manual labels).
_NOT_RAW = {".json", ".yaml", ".parquet"}
HEADER = ("subset", "recordings", "point clouds", "points", "% dust", "format", "train / val / test (%)")


@dataclass(frozen=True, slots=True)
class SubsetRow:
    """One row of Table 3."""

    subset: str
    recordings: int
    point_clouds: int
    points: int
    dust_points: int
    formats: tuple[str, ...]
    split_percent: tuple[float, float, float] | None

    @property
    def dust_percent(self) -> float:
        """Dust points, percent of the subset's points."""
        return 100.0 * self.dust_points / self.points if self.points else 0.0

    def to_json(self) -> dict[str, Any]:
        """JSON form (``--format json``)."""
        split = None if self.split_percent is None else dict(zip(SPLIT_NAMES, self.split_percent, strict=True))
        return {
            "subset": self.subset,
            "recordings": self.recordings,
            "point_clouds": self.point_clouds,
            "points": self.points,
            "dust_points": self.dust_points,
            "dust_percent": round(self.dust_percent, 4),
            "format": " + ".join(self.formats),
            "split_percent": split,
        }


def build_stats(build: Path) -> list[SubsetRow]:
    """Table 3's rows for ``build``, in config order, then a ``total`` row.

    Raises:
        StoreError: ``build`` has no readable frames.parquet or manifest.
    """
    try:
        manifest = json.loads((build / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise StoreError(f"{build / MANIFEST_FILE}: cannot read the build's manifest ({error})") from error
    frames = read_frames(build).select(["recording", "n_points"])
    grouped = frames.group_by("recording").aggregate([("n_points", "count"), ("n_points", "sum")]).to_pylist()
    counts = {row["recording"]: (row["n_points_count"], row["n_points_sum"]) for row in grouped}
    shares = _split_shares(build)
    rows = []
    for subset in manifest["subsets"]:
        entries = [entry for entry in manifest["recordings"] if entry["subset"] == subset["name"]]
        rows.append(
            SubsetRow(
                subset=subset["name"],
                recordings=len(entries),
                point_clouds=sum(counts.get(entry["name"], (0, 0))[0] for entry in entries),
                points=sum(counts.get(entry["name"], (0, 0))[1] for entry in entries),
                dust_points=sum(entry["dust"] for entry in entries),
                formats=tuple(sorted({raw for entry in entries for raw in _raw_formats(entry)})),
                split_percent=shares.get(subset["name"]),
            )
        )
    rows.append(
        SubsetRow(
            "total",
            sum(row.recordings for row in rows),
            sum(row.point_clouds for row in rows),
            sum(row.points for row in rows),
            sum(row.dust_points for row in rows),
            tuple(sorted({raw for row in rows for raw in row.formats})),
            None,
        )
    )
    return rows


def _raw_formats(entry: dict[str, Any]) -> set[str]:
    """The raw formats of a recording's inputs (the recording and its reference recording)."""
    found = set()
    for item in entry.get("inputs", []):
        path = PurePosixPath(item["path"])
        if item.get("root") != "config" or path.suffix in _NOT_RAW:
            continue
        found.add(RAW_FORMATS.get(path.suffix, path.suffix.lstrip(".") or path.name))
    return found


def _split_shares(build: Path) -> dict[str, tuple[float, float, float]]:
    """Achieved train/val/test percent per split subset; empty when the build has no splits."""
    path = build / SPLITS_DIR / SPLITS_FILE
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as error:
        raise StoreError(f"{path}: cannot read the split manifest ({error})") from error
    shares = {}
    for subset in document["subsets"]:
        train, val, test = (float(subset["splits"][name]["achieved_percent"]) for name in SPLIT_NAMES)
        shares[subset["name"]] = (train, val, test)
    return shares


def _cells(row: SubsetRow) -> tuple[str, ...]:
    split = "" if row.split_percent is None else " / ".join(f"{share:02.0f}" for share in row.split_percent)
    return (
        row.subset,
        f"{row.recordings:,}",
        f"{row.point_clouds:,}",
        f"{row.points:,}",
        f"{row.dust_percent:.1f}",
        " + ".join(row.formats),
        split,
    )


def render(rows: Sequence[SubsetRow], output_format: str = "table") -> str:
    """Table 3 as an aligned ``table``, ``markdown`` or ``json``."""
    if output_format == "json":
        document = {"subsets": [row.to_json() for row in rows[:-1]], "total": rows[-1].to_json()}
        return json.dumps(document, indent=2, sort_keys=True)
    lines = [HEADER, *(_cells(row) for row in rows)]
    if output_format == "markdown":
        body = [f"| {' | '.join(line)} |" for line in lines]
        rule = "|" + "|".join("---" if column in {0, 5, 6} else "---:" for column in range(len(HEADER))) + "|"
        return "\n".join([body[0], rule, *body[1:]])
    return _aligned(lines, left={0, 5, 6})


def _aligned(lines: Sequence[Sequence[str]], left: set[int]) -> str:
    widths = [max(len(line[column]) for line in lines) for column in range(len(lines[0]))]
    return "\n".join(
        "  ".join(
            cell.ljust(width) if column in left else cell.rjust(width)
            for column, (cell, width) in enumerate(zip(line, widths, strict=True))
        ).rstrip()
        for line in lines
    )


def describe_splits(document: dict[str, Any]) -> str:
    """What ``dustdata split`` prints: per subset the split's point clouds, target and achieved percent."""
    header = ("subset", "search", "units", "train", "val", "test", "target %", "achieved %", "dropped")
    lines: list[Sequence[str]] = [header]
    for subset in document["subsets"]:
        splits = subset["splits"]
        lines.append(
            (
                subset["name"],
                f"{subset['granularity']}/{subset['search']}",
                str(subset["units"]),
                *(str(splits[name]["point_clouds"]) for name in SPLIT_NAMES),
                " / ".join(f"{share:g}" for share in subset["target_percent"]),
                " / ".join(f"{splits[name]['achieved_percent']:.1f}" for name in SPLIT_NAMES),
                str(subset["dropped_point_clouds"]),
            )
        )
    text = [_aligned(lines, left={0, 1})]
    if document["unsplit"]:
        text.append(f"not split (no split target): {', '.join(document['unsplit'])}")
    return "\n".join(text)
