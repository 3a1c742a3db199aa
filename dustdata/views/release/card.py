"""``README.md``: the dataset card, with the YAML header the Hugging Face hub reads.

The header names the licence, the data files of each split, task and size tags; the body is
a datasheet (motivation, composition, collection, preprocessing and labeling, uses,
distribution, maintenance), the build's Table 3, the contents table ``verify`` recounts,
label definitions, known limitations and the citation.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dustdata.dataset.stats import render
from dustdata.frame import SOURCE_MANUAL, SOURCE_NONE, SOURCE_PRELABEL, SOURCE_SIMULATION
from dustdata.views.parquet import HF_SPLITS
from dustdata.views.release.contents import contents_table
from dustdata.views.release.layout import CROISSANT_FILE, DATA_DIR, S3DIS_DIR, SPLITS_DIR, SUMS_FILE

if TYPE_CHECKING:
    from collections.abc import Sequence

    from dustdata.dataset.stats import SubsetRow
    from dustdata.views.release.contents import Counts
    from dustdata.views.release.metadata import ReleaseMetadata

#: Hugging Face size categories by row count (point clouds), upper bounds exclusive.
_SIZES = ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M"))

_DATASHEET = {
    "Motivation": (
        "Dust and other airborne particles return LiDAR points that are not obstacles. This dataset "
        "gives every point a dust or non-dust label so that filters that remove such points can be "
        "trained and compared."
    ),
    "Collection": (
        "Each recording is an Ouster capture (PCAP) or a ROS bag, with a dust-free reference of the same "
        "scene. `provenance.json` lists every input file with its sha256."
    ),
    "Preprocessing and labeling": (
        "`dustdata build` keeps every return in range, removes the robot body, and pre-labels points "
        "that the dust-free reference does not explain as dust (static scenes: per-pixel range "
        "model; moving platforms: a map from odometry). Manual corrections made in labelCloud are a "
        "separate layer, listed in `provenance.json` (labels log)."
    ),
    "Uses": (
        "Training and evaluating point-wise dust segmentation and filtering. Not suitable for object "
        "detection (no boxes) or for claims about other sensors without checking their noise."
    ),
    "Distribution": (
        "This folder is the release: Parquet in `data/` (one row per point cloud), the split lists in "
        f"`{SPLITS_DIR}/`, S3DIS archives in `{S3DIS_DIR}/`, Croissant metadata in `{CROISSANT_FILE}`. "
        f"`dustdata verify DIR` (or `sha256sum -c {SUMS_FILE}`) checks a downloaded copy."
    ),
    "Maintenance": (
        "Releases are versioned X.Y.Z: labels changed is a minor version, a schema change a major "
        "one; `CHANGELOG.md` says what changed since the previous release."
    ),
}

_LABELS = (
    "| value | name | meaning |\n|---:|---|---|\n"
    "| 0 | nondust | a surface or object |\n"
    "| 1 | dust | a return from airborne dust |\n"
    "| 255 | unlabeled | not decided (no reference for the pixel); leave it out of the loss |\n\n"
    f"`label_source` says where a label came from: {SOURCE_NONE} none (unlabeled), {SOURCE_PRELABEL} pre-label, "
    f"{SOURCE_MANUAL} manual correction, {SOURCE_SIMULATION} simulation ground truth. The pre-labeler's score "
    "and deciding cue stay in the build that made the release (they describe how a label was reached, not "
    "the scene, and a model given them as inputs would learn the pre-labeler)."
)

_LIMITATIONS = (
    "- Class imbalance: dust is a few percent of the points (see the table above); weigh the loss or "
    "sample accordingly.\n"
    "- Glass and wet surfaces return points that move between sweeps or vanish; the pre-labels can "
    "call them dust.\n"
    "- Pre-labels are automatic; only the frames listed in the labels log were corrected by hand."
)


def size_category(point_clouds: int) -> str:
    """The Hugging Face ``size_categories`` value for a number of rows."""
    return next((name for bound, name in _SIZES if point_clouds < bound), "n>1M")


def _header(metadata: ReleaseMetadata, splits: Sequence[str], point_clouds: int) -> list[str]:
    lines = ["---"]
    if metadata.license:
        lines.append(f"license: {metadata.license.lower()}")
    lines += [f"pretty_name: {metadata.name}", "task_categories:", "- other"]
    lines += ["size_categories:", f"- {size_category(point_clouds)}"]
    lines += ["tags:", "- lidar", "- point-cloud", "- dust", "- semantic-segmentation"]
    lines += ["configs:", "- config_name: default", "  data_files:"]
    for split in splits:
        lines += [f"  - split: {split}", f"    path: {DATA_DIR}/{split}-*"]
    return [*lines, "---", ""]


def card_text(metadata: ReleaseMetadata, rows: Sequence[SubsetRow], counts: Counts) -> str:
    """The card of a release."""
    splits = [split for split in HF_SPLITS.values() if any(key[1] == split for key in counts)]
    point_clouds = sum(row[0] for row in counts.values())
    lines = _header(metadata, splits, point_clouds)
    lines += [f"# {metadata.name} {metadata.version}", ""]
    if metadata.description:
        lines += [metadata.description, ""]
    lines += [
        f"{point_clouds} labeled point clouds in {len(metadata.subsets)} subsets, split into {', '.join(splits)}.",
        "",
        "## Statistics (Table 3)",
        "",
        render(rows, "markdown"),
        "",
        "## Composition",
        "",
        "What `data/` holds, per subset and split (`dustdata verify` recounts it):",
        "",
        contents_table(counts, [name for name, _, _ in metadata.subsets]),
        "",
        "### Subsets",
        "",
    ]
    for name, kind, description in metadata.subsets:
        lines.append(f"- **{name}** ({kind}): {description or 'no description given in the config.'}")
    lines.append("")
    for title, text in _DATASHEET.items():
        lines += [f"## {title}", "", text, ""]
    lines += ["## Labels", "", _LABELS, "", "## Known limitations", "", _LIMITATIONS, ""]
    lines += ["## Citation", "", "```bibtex", metadata.citation, "```", ""]
    return "\n".join(lines)
