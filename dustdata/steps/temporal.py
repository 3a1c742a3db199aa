"""Temporal features: every point of frame t against the points of frame t-1.

The inputs of UCHILE-Dust's temporal model variants, so they train directly from a release:

- spatial difference ("Tdv", "Tdm"): for each point c_i of frame t its nearest neighbour c_j* in
  frame t-1 (Euclidean), the vector ``c_i - c_j*`` (``prev_dx``, ``prev_dy``, ``prev_dz``) and its
  magnitude m_i (``prev_distance``);
- temporal-variation-aware interpolation ("Ti"): the K nearest neighbours j of c_i in frame t-1,
  their distances d_ij and intensities g_j, and the weights
  ``w_ij = beta * alpha / min(d_ij, alpha)`` normalized with a softmax over the K neighbours
  (``prev_knn_{distance,intensity,weight}_<j>``, j = 0 the nearest). The learned MLP that turns
  them into a feature is the model's, not the dataset's.

Frame t-1 is the recording's previous frame in the dataset (after the frames slice and the
range filters), projected into frame t's sensor frame with the two poses when they differ
(odometry of a moving sensor). The first frame of a recording has no previous frame: its
features are NaN, as are the slots of neighbours that frame t-1 does not have.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.frame import TEMPORAL_K_MAX, TEMPORAL_KNN_FIELDS
from dustdata.poses import frame_xyz
from dustdata.steps.odometry import transform_into

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame

#: Distances are floored here before the weight's ``alpha / d``: a point of frame t on a point of
#: frame t-1 (the same return of a static scene) gets a large, finite weight, not infinity.
MIN_DISTANCE_M = 1e-6

SPATIAL_COLUMNS = ("prev_dx", "prev_dy", "prev_dz", "prev_distance")


@dataclass(frozen=True, slots=True)
class TemporalParams:
    """How many neighbours of frame t-1 each point keeps, and the interpolation weights' alpha and beta."""

    k: int = 3
    alpha_m: float = 0.1
    beta: float = 1.0

    def __post_init__(self) -> None:
        if not 1 <= self.k <= TEMPORAL_K_MAX:
            raise ValueError(f"temporal.k must be 1 to {TEMPORAL_K_MAX}, got {self.k}")
        if self.alpha_m <= 0 or self.beta <= 0:
            raise ValueError("temporal.alpha_m and temporal.beta must be positive")


def temporal_column_names(k: int) -> list[str]:
    """The optional store columns a frame carries with ``k`` neighbours, in store order."""
    knn = [f"prev_knn_{what}_{neighbour}" for neighbour in range(k) for what in TEMPORAL_KNN_FIELDS]
    return [*SPATIAL_COLUMNS, *knn]


def interpolation_weights(distance_m: npt.NDArray[np.float64], params: TemporalParams) -> npt.NDArray[np.float64]:
    """Softmax over each row of ``beta * alpha / min(d, alpha)``; NaN distances (absent neighbours) weigh nothing."""
    present = ~np.isnan(distance_m)
    floored = np.maximum(np.where(present, distance_m, params.alpha_m), MIN_DISTANCE_M)
    raw = np.where(present, params.beta * params.alpha_m / np.minimum(floored, params.alpha_m), -np.inf)
    top = np.max(raw, axis=1, keepdims=True)
    exponent = np.where(present, np.exp(raw - np.where(np.isfinite(top), top, 0.0)), 0.0)
    total = np.sum(exponent, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        weights: npt.NDArray[np.float64] = np.where(present, exponent / total, np.nan)
    return weights


def temporal_columns(frame: Frame, previous: Frame | None, params: TemporalParams) -> dict[str, npt.NDArray[Any]]:
    """The temporal feature columns of ``frame`` against ``previous`` (frame t-1, or None for the first)."""
    count = frame.n_points
    names = temporal_column_names(params.k)
    if previous is None or previous.n_points == 0 or count == 0:
        return {name: np.full(count, np.nan, dtype=np.float32) for name in names}
    moved = previous if np.array_equal(previous.pose, frame.pose) else transform_into(previous, frame)
    previous_xyz = frame_xyz(moved)
    xyz = frame_xyz(frame)
    from scipy.spatial import cKDTree  # noqa: PLC0415 - only where temporal features are on

    distance, index = cKDTree(previous_xyz, balanced_tree=False).query(xyz, k=params.k)
    distance = np.asarray(distance, dtype=np.float64).reshape(count, params.k)
    index = np.asarray(index).reshape(count, params.k)
    present = index < previous.n_points
    distance = np.where(present, distance, np.nan)
    safe_index = np.where(present, index, 0)
    difference = xyz - previous_xyz[safe_index[:, 0]]
    intensity = np.where(present, moved.points["intensity"][safe_index].astype(np.float64), np.nan)
    weights = interpolation_weights(distance, params)
    columns: dict[str, npt.NDArray[Any]] = {
        "prev_dx": difference[:, 0],
        "prev_dy": difference[:, 1],
        "prev_dz": difference[:, 2],
        "prev_distance": distance[:, 0],
    }
    for neighbour in range(params.k):
        columns[f"prev_knn_distance_{neighbour}"] = distance[:, neighbour]
        columns[f"prev_knn_intensity_{neighbour}"] = intensity[:, neighbour]
        columns[f"prev_knn_weight_{neighbour}"] = weights[:, neighbour]
    return {name: columns[name].astype(np.float32) for name in names}


class TemporalFeatures:
    """Adds the temporal columns to one recording's frames, given in order (it remembers frame t-1).

    With ``params`` None (the config's ``temporal`` off) frames pass through unchanged.
    """

    def __init__(self, params: TemporalParams | None) -> None:
        """Start a recording: its first frame has no previous frame."""
        self.params = params
        self.previous: Frame | None = None

    def __call__(self, frame: Frame) -> Frame:
        """``frame`` with its temporal columns against the frame given before it."""
        if self.params is None:
            return frame
        featured = frame.with_points(**temporal_columns(frame, self.previous, self.params))
        self.previous = frame
        return featured
