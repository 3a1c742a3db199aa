"""The metrics dust filters are scored with, as UCHILE-Dust defines them.

Dust is the positive class. Accuracy is the class-balanced average of the per-class
accuracies, ``(TP / (TP + FN) + TN / (TN + FP)) / 2``, so the ~95 % non-dust points cannot carry
it; precision, recall and F1 are the dust class's; IoU is the dust class's intersection over
union, ``TP / (TP + FP + FN)``. A score with a zero denominator is undefined (None).
"""

from __future__ import annotations

from dataclasses import astuple, dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt

#: The scores of a :class:`Confusion`, in report order.
SCORE_NAMES = ("accuracy", "precision", "recall", "f1", "iou")


def _ratio(numerator: int, denominator: int) -> float | None:
    return numerator / denominator if denominator else None


@dataclass(frozen=True, slots=True)
class Confusion:
    """Point counts of a filter's decisions against the reference labels (dust positive)."""

    true_positive: int = 0
    false_positive: int = 0
    false_negative: int = 0
    true_negative: int = 0

    @classmethod
    def of(cls, predicted: npt.NDArray[np.bool_], actual: npt.NDArray[np.bool_]) -> Confusion:
        """Counts of one frame's scored points."""
        true_positive = int(np.count_nonzero(predicted & actual))
        predicted_dust = int(np.count_nonzero(predicted))
        actual_dust = int(np.count_nonzero(actual))
        return cls(
            true_positive,
            predicted_dust - true_positive,
            actual_dust - true_positive,
            len(predicted) - predicted_dust - actual_dust + true_positive,
        )

    def __add__(self, other: Confusion) -> Confusion:
        return Confusion(*(mine + theirs for mine, theirs in zip(astuple(self), astuple(other), strict=True)))

    @property
    def points(self) -> int:
        """Points scored."""
        return self.true_positive + self.false_positive + self.false_negative + self.true_negative

    @property
    def dust(self) -> int:
        """Points that are dust in the reference."""
        return self.true_positive + self.false_negative

    @property
    def accuracy(self) -> float | None:
        """Class-balanced accuracy: the mean of the dust and the non-dust class's accuracy."""
        dust = _ratio(self.true_positive, self.true_positive + self.false_negative)
        nondust = _ratio(self.true_negative, self.true_negative + self.false_positive)
        return None if dust is None or nondust is None else (dust + nondust) / 2

    @property
    def precision(self) -> float | None:
        """Of the points taken for dust, the share that is dust."""
        return _ratio(self.true_positive, self.true_positive + self.false_positive)

    @property
    def recall(self) -> float | None:
        """Of the dust points, the share taken for dust."""
        return _ratio(self.true_positive, self.true_positive + self.false_negative)

    @property
    def f1(self) -> float | None:
        """Harmonic mean of precision and recall, ``2 TP / (2 TP + FP + FN)`` (0 when no dust is found)."""
        return _ratio(2 * self.true_positive, 2 * self.true_positive + self.false_positive + self.false_negative)

    @property
    def iou(self) -> float | None:
        """Dust intersection over union."""
        return _ratio(self.true_positive, self.true_positive + self.false_positive + self.false_negative)

    def scores(self) -> dict[str, float | None]:
        """Every score by its name in :data:`SCORE_NAMES`."""
        return {name: getattr(self, name) for name in SCORE_NAMES}

    def counts(self) -> dict[str, int]:
        """The four counts by name."""
        return {
            "true_positive": self.true_positive,
            "false_positive": self.false_positive,
            "false_negative": self.false_negative,
            "true_negative": self.true_negative,
        }
