"""``labelcloud export --review N``: the frames to correct first, ranked by their expected corrections.

Every point whose label the build does not know yet has a chance of being wrong, the
pre-labeler's own estimate from its score s: 1 - s for a point labeled dust, s for one labeled
not dust, min(s, 1 - s) for an unlabeled one (shown as the side its score leans to). A point
decided by a low-confidence cue (:data:`LOW_CONFIDENCE_CUES`: its score is a configured
constant, not a measurement) counts one half. Known labels (manual, simulation ground truth)
count nothing, and calibrate the rest: among the known points of the frames ranked, per cue
and band of chance (:data:`CHANCE_BANDS`), N had a score and E of them were pre-labeled wrong
(the score's side of 0.5 is not the known label); a point's chance c there becomes
(E + A c) / (N + A), A = :data:`PRIOR_POINTS`: the pre-labeler's estimate until reviews say
otherwise, the observed rate as they accumulate. A frame's expected corrections are the sum
over its points. Without ``prelabel_score`` only unlabeled points count (one half each);
without ``prelabel_cue`` every point is in one cue group.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.frame import LABEL_DUST, LABEL_UNLABELED, SOURCE_MANUAL, SOURCE_SIMULATION
from dustdata.steps.prelabel import Cue
from dustdata.views.cue_names import cue_key

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

    from dustdata.frame import Frame

#: Cues whose score is a configured constant (``unseen_score``, ``unobserved_score``), not a measurement.
LOW_CONFIDENCE_CUES = frozenset({Cue.UNSEEN, Cue.UNOBSERVED})
#: The chance a point of a low-confidence cue is wrong, before calibration: a coin flip.
LOW_CONFIDENCE_CHANCE = 0.5
#: Lower edges of the bands of chance a cue is calibrated in (the last band reaches 1).
CHANCE_BANDS = (0.0, 0.01, 0.1, 0.3)
#: Known points a calibration band needs to weigh as much as the pre-labeler's own estimate.
PRIOR_POINTS = 20.0
#: Codes a ``uint8`` cue column can hold.
_CODES = 256
_GROUPS = _CODES * len(CHANCE_BANDS)


@dataclass(frozen=True, slots=True)
class FrameChances:
    """One frame's points not known yet, per (cue, band) group: how many, and their summed chance."""

    groups: npt.NDArray[np.intp]
    points: npt.NDArray[np.int64]
    chance: npt.NDArray[np.float64]


@dataclass(slots=True)
class Calibration:
    """Per (cue, band) group: known points with a score, and how many of them were pre-labeled wrong."""

    known: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(_GROUPS, dtype=np.int64))
    wrong: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(_GROUPS, dtype=np.int64))

    def expected(self, chances: FrameChances) -> npt.NDArray[np.float64]:
        """The calibrated expected corrections of each group of a frame."""
        known, wrong = self.known[chances.groups], self.wrong[chances.groups]
        calibrated = (chances.points * wrong + PRIOR_POINTS * chances.chance) / (known + PRIOR_POINTS)
        expected: npt.NDArray[np.float64] = np.where(known > 0, calibrated, chances.chance)
        return expected

    def to_json(self) -> dict[str, Any]:
        """What the ranking used, for the project manifest: the rule's constants and every band with known points."""
        bands = [*CHANCE_BANDS, 1.0]
        used = []
        for group in np.flatnonzero(self.known).tolist():
            code, band = divmod(group, len(CHANCE_BANDS))
            known, wrong = int(self.known[group]), int(self.wrong[group])
            used.append(
                {"cue": cue_key(code), "chance": [bands[band], bands[band + 1]], "known": known, "wrong": wrong}
            )
        return {
            "rule": "chance c of a point becomes (wrong + A c) / (known + A) per cue and chance band",
            "prior_points": PRIOR_POINTS,
            "low_confidence_cues": sorted(cue_key(cue) for cue in LOW_CONFIDENCE_CUES),
            "low_confidence_chance": LOW_CONFIDENCE_CHANCE,
            "bands": used,
        }


def _groups(cue: npt.NDArray[np.intp], chance: npt.NDArray[np.float64]) -> npt.NDArray[np.intp]:
    band = np.searchsorted(np.asarray(CHANCE_BANDS), chance, side="right") - 1
    groups: npt.NDArray[np.intp] = cue * len(CHANCE_BANDS) + np.clip(band, 0, len(CHANCE_BANDS) - 1)
    return groups


def point_chances(frame: Frame) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """Each point's chance of a wrong label, its cue code, and whether its label is known."""
    points = frame.points
    label, source = points["label"], points["label_source"]
    known = ((source == SOURCE_MANUAL) | (source == SOURCE_SIMULATION)) & (label != LABEL_UNLABELED)
    score = points.get("prelabel_score")
    cue = points.get("prelabel_cue")
    codes = np.zeros(frame.n_points, dtype=np.intp) if cue is None else cue.astype(np.intp)
    if score is None:
        return np.where(label == LABEL_UNLABELED, 0.5, 0.0), codes, known
    chance = score.astype(np.float64)
    chance = np.where(label == LABEL_DUST, 1.0 - chance, chance)
    chance = np.where(label == LABEL_UNLABELED, np.minimum(chance, 1.0 - chance), chance)
    # known points: the chance their pre-label (the score's side) had, for the calibration
    chance = np.where(known, np.minimum(score, 1.0 - score), chance)
    low = np.isin(codes, [int(cue) for cue in LOW_CONFIDENCE_CUES])
    return np.where(low, LOW_CONFIDENCE_CHANCE, chance), codes, known


def observe(frame: Frame, calibration: Calibration) -> FrameChances:
    """Add the frame's known points to ``calibration``; its other points' chances, per group."""
    chance, codes, known = point_chances(frame)
    groups = _groups(codes, chance)
    score = frame.points.get("prelabel_score")
    if score is not None and known.any():
        wrong = (frame.points["label"][known] == LABEL_DUST) != (score[known] > 0.5)
        calibration.known += np.bincount(groups[known], minlength=_GROUPS)
        calibration.wrong += np.bincount(groups[known][wrong], minlength=_GROUPS)
    unknown = ~known
    points = np.bincount(groups[unknown], minlength=_GROUPS)
    sums = np.bincount(groups[unknown], weights=chance[unknown], minlength=_GROUPS).astype(np.float64)
    present = np.flatnonzero(points)
    return FrameChances(present, points[present].astype(np.int64), sums[present])


def rank_frames(frames: Iterable[tuple[dict[str, Any], Frame]]) -> tuple[list[dict[str, Any]], Calibration]:
    """Each frame's entry with its expected corrections (total and per cue), most first; the calibration used.

    ``frames`` pairs an entry (its keys: stem, recording, frame, ...) with the frame, in the order
    ties keep. The frames are read once: chances are kept per group, a few numbers per frame.
    """
    calibration = Calibration()
    observed = [(entry, observe(frame, calibration)) for entry, frame in frames]
    ranked: list[dict[str, Any]] = []
    totals: list[float] = []
    for entry, chances in observed:
        expected = calibration.expected(chances)
        by_cue: dict[str, float] = {}
        for group, value in zip(chances.groups.tolist(), expected.tolist(), strict=True):
            key = cue_key(group // len(CHANCE_BANDS))
            by_cue[key] = by_cue.get(key, 0.0) + value
        totals.append(round(float(expected.sum()), 3))
        ranked.append(
            entry
            | {
                "expected_wrong": totals[-1],
                "by_cue": {key: round(value, 3) for key, value in sorted(by_cue.items()) if round(value, 3) > 0},
            }
        )
    order = sorted(range(len(ranked)), key=lambda index: (-totals[index], index))
    return [ranked[index] | {"rank": rank} for rank, index in enumerate(order, start=1)], calibration
