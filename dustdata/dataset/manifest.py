"""Build summaries and the dataset-level ``manifest.json``.

The manifest records what a build was made from (config hash, tool version,
input file hashes) and what it holds (per-recording and per-subset counts,
pre-label quality where ground truth was given). It holds no wall-clock
times and no absolute paths, so rebuilding the same inputs gives the same bytes.
A recording whose rebuild failed but whose last good build was kept is marked
``"stale": true`` with the ``"error"`` (which may name input files).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata import __version__
from dustdata.files import atomic_path
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_MANUAL

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping, Sequence
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.dataset.config import DatasetConfig
    from dustdata.frame import Frame

MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "dustdata-build/1"


@dataclass(slots=True)
class TruthCounts:
    """Confusion counts of the pre-labels against ground truth (dust positive).

    ``confounder_points`` and ``confounder_as_dust`` count the returns off
    solid objects absent from the reference (people, carts) and how many of
    them were pre-labeled dust; None when the truth does not say which object
    a return hit.
    """

    true_positive: int = 0
    false_positive: int = 0
    false_negative: int = 0
    true_negative: int = 0
    confounder_points: int | None = None
    confounder_as_dust: int | None = None

    def add(
        self,
        predicted: npt.NDArray[np.bool_],
        actual: npt.NDArray[np.bool_],
        confounder: npt.NDArray[np.bool_] | None = None,
    ) -> None:
        """Count one frame's points (``confounder``: which points are on a confounder, when known)."""
        both = int(np.count_nonzero(predicted & actual))
        predicted_only = int(np.count_nonzero(predicted)) - both
        actual_only = int(np.count_nonzero(actual)) - both
        self.true_positive += both
        self.false_positive += predicted_only
        self.false_negative += actual_only
        self.true_negative += len(predicted) - both - predicted_only - actual_only
        if confounder is not None:
            self.confounder_points = (self.confounder_points or 0) + int(np.count_nonzero(confounder))
            self.confounder_as_dust = (self.confounder_as_dust or 0) + int(np.count_nonzero(confounder & predicted))

    def merged(self, other: TruthCounts) -> TruthCounts:
        """Sum of two counts."""
        known = self.confounder_points is not None or other.confounder_points is not None
        return TruthCounts(
            self.true_positive + other.true_positive,
            self.false_positive + other.false_positive,
            self.false_negative + other.false_negative,
            self.true_negative + other.true_negative,
            (self.confounder_points or 0) + (other.confounder_points or 0) if known else None,
            (self.confounder_as_dust or 0) + (other.confounder_as_dust or 0) if known else None,
        )

    @property
    def confounder_share(self) -> float | None:
        """Of the returns off confounders (solid objects absent from the reference), the share labeled dust."""
        if not self.confounder_points or self.confounder_as_dust is None:
            return None
        return self.confounder_as_dust / self.confounder_points

    @property
    def change_share(self) -> float | None:
        """Share of the points whose pre-label an annotator must change (wrong, or unlabeled dust)."""
        total = self.true_positive + self.false_positive + self.false_negative + self.true_negative
        return (self.false_positive + self.false_negative) / total if total else None

    @property
    def precision(self) -> float | None:
        """Of the points pre-labeled dust, the fraction that is dust."""
        predicted = self.true_positive + self.false_positive
        return self.true_positive / predicted if predicted else None

    @property
    def recall(self) -> float | None:
        """Of the dust points, the fraction pre-labeled dust."""
        actual = self.true_positive + self.false_negative
        return self.true_positive / actual if actual else None

    @property
    def f1(self) -> float | None:
        """Harmonic mean of precision and recall."""
        precision, recall = self.precision, self.recall
        if precision is None or recall is None or precision + recall == 0:
            return None
        return 2 * precision * recall / (precision + recall)

    def to_json(self) -> dict[str, Any]:
        """Counts plus rounded scores."""
        scores = {"precision": self.precision, "recall": self.recall, "f1": self.f1}
        counts = asdict(self)
        if self.confounder_points is None:  # truth without objects: the manifest as before they existed
            del counts["confounder_points"], counts["confounder_as_dust"]
        else:
            scores |= {"confounder_share": self.confounder_share, "change_share": self.change_share}
        return {**counts, **{key: None if value is None else round(value, 6) for key, value in scores.items()}}


@dataclass(slots=True)
class RecordingSummary:
    """What one recording contributed to the dataset."""

    name: str
    subset: str
    kind: str
    fingerprint: str
    effective_config_sha256: str
    inputs: list[dict[str, Any]]
    frames: int = 0
    points: int = 0
    dust: int = 0
    nondust: int = 0
    unlabeled: int = 0
    manual: int = 0
    echoes: list[int] = field(default_factory=lambda: [0, 0])
    truth: TruthCounts | None = None

    def add(self, frame: Frame) -> int:
        """Count one written frame and return its dust points (a comparison per label: cheaper than a histogram)."""
        points = frame.points
        label = points["label"]
        dust = int(np.count_nonzero(label == LABEL_DUST))
        self.frames += 1
        self.points += frame.n_points
        self.dust += dust
        self.nondust += int(np.count_nonzero(label == LABEL_NONDUST))
        self.unlabeled += int(np.count_nonzero(label == LABEL_UNLABELED))
        self.manual += int(np.count_nonzero(points["label_source"] == SOURCE_MANUAL))
        later = int(np.count_nonzero(points["echo"]))  # any echo but the first
        self.echoes = [self.echoes[0] + frame.n_points - later, self.echoes[1] + later]
        return dust

    def to_json(self) -> dict[str, Any]:
        """JSON form (also what the per-recording state file stores)."""
        values = asdict(self)
        values["truth"] = None if self.truth is None else self.truth.to_json()
        return values

    @classmethod
    def from_json(cls, values: dict[str, Any]) -> RecordingSummary:
        """Inverse of :meth:`to_json`."""
        values = dict(values)
        truth = values.pop("truth")
        summary = cls(**values)
        if truth is not None:
            summary.truth = TruthCounts(
                truth["true_positive"],
                truth["false_positive"],
                truth["false_negative"],
                truth["true_negative"],
                truth.get("confounder_points"),
                truth.get("confounder_as_dust"),
            )
        return summary


@dataclass(slots=True)
class SubsetSummary:
    """Totals of one subset."""

    name: str
    kind: str
    recordings: int = 0
    frames: int = 0
    points: int = 0
    dust: int = 0
    truth: TruthCounts | None = None

    @property
    def dust_percent(self) -> float:
        """Share of points labeled dust, percent."""
        return 100.0 * self.dust / self.points if self.points else 0.0

    def to_json(self) -> dict[str, Any]:
        """JSON form for the manifest."""
        return {
            "name": self.name,
            "kind": self.kind,
            "recordings": self.recordings,
            "frames": self.frames,
            "points": self.points,
            "dust": self.dust,
            "dust_percent": round(self.dust_percent, 4),
            "truth": None if self.truth is None else self.truth.to_json(),
        }


def subset_summaries(config: DatasetConfig, recordings: Iterable[RecordingSummary]) -> list[SubsetSummary]:
    """Per-subset totals in config order."""
    subsets = {subset.name: SubsetSummary(subset.name, subset.kind) for subset in config.subsets}
    for summary in recordings:
        subset = subsets[summary.subset]
        subset.recordings += 1
        subset.frames += summary.frames
        subset.points += summary.points
        subset.dust += summary.dust
        if summary.truth is not None:
            subset.truth = summary.truth if subset.truth is None else subset.truth.merged(summary.truth)
    return list(subsets.values())


def manifest_document(
    config: DatasetConfig,
    recordings: Sequence[RecordingSummary],
    failed: Sequence[str],
    stale: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The manifest of a build (recordings sorted by name).

    ``failed`` names every recording whose build failed; those of them in ``stale``
    (name -> error) are in the dataset as their last good build, and their entries
    say so (``"stale": true`` and the ``"error"`` of the failed rebuild).
    """
    ordered = sorted(recordings, key=lambda summary: summary.name)
    stale = stale or {}
    entries = [
        summary.to_json() | ({"stale": True, "error": stale[summary.name]} if summary.name in stale else {})
        for summary in ordered
    ]
    return {
        "format": MANIFEST_FORMAT,
        "dustdata_version": __version__,
        "dataset": {
            "name": config.name,
            "version": config.version,
            "license": config.license,
            "description": config.description,
        },
        "config": {"file": config.path.name, "sha256": config.sha256},
        "subsets": [subset.to_json() for subset in subset_summaries(config, ordered)],
        "recordings": entries,
        "failed": sorted(failed),
    }


def write_manifest(out: Path, document: dict[str, Any]) -> Path:
    """Write ``manifest.json`` atomically (sorted keys, two-space indent)."""
    path = out / MANIFEST_FILE
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(document, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return path
