"""Pre-labeling parameters, the cue codes and the labels' common encoding.

Confident decisions have scores on their side of 0.5; low-confidence points
(unseen pixels, unobserved space) take their configured score and are dust
above 0.5, non-dust below and unlabeled at exactly 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Literal

import numpy as np

from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame


class Cue(IntEnum):
    """Which cue decided a point's pre-label (the optional ``prelabel_cue`` column; ``docs/prelabel.md``)."""

    #: not pre-labeled: no reference pixel for the point (no ring/column, outside the image)
    NONE = 0
    #: static: in front of (dust) or at/behind (not dust) the reference surface
    SURFACE = 1
    #: static: neither the pixel nor its neighbourhood returned in the reference (``unseen_score``)
    UNSEEN = 2
    #: static: a first return in front of its pixel's surface with a second return at the surface (dust)
    SECOND_RETURN = 3
    #: a connected smooth surface in the range image: a solid object (not dust)
    COHERENCE = 4
    #: moving: map points within ``zeta_m`` (not dust) or none in observed space (dust)
    MAP_SUPPORT = 5
    #: moving: space the reference never observed (``unobserved_score``)
    UNOBSERVED = 6
    #: static: next to a solid object of the previous sweep at about its range (not dust)
    TEMPORAL = 7
    #: static: a small smooth component continuing a smooth component of the previous sweep (not dust)
    PERSISTENT_COMPONENT = 8
    #: static: in front of its own pixel's surface and of every neighbour's, behind the neighbourhood minimum (dust)
    OWN_SURFACE = 9
    #: static: foreground whose neighbours over this and the last sweeps mostly agree with it (not dust)
    STEADY_FOREGROUND = 10
    #: static: a lone return (no other dust around it) next to a solid object at about its depth (not dust)
    ATTACHED = 11
    #: moving: a supported first return off the map's local surface, along its normal (dust)
    SURFACE_MODEL = 20
    #: moving: a first return with a second return on the map behind it (dust)
    MAP_SECOND_RETURN = 21
    #: moving: part of a 3-D component seeded by a surface that persists across sweeps (not dust)
    PERSISTENT_SURFACE = 22
    #: moving: part of a 3-D component seeded by range-image coherence (not dust)
    MAP_COHERENCE = 23
    #: moving: a 3-D component of at least ``opaque_min_points`` first returns without a second return (not dust)
    OPAQUE = 24
    #: moving: a second return off the map behind a dust candidate's first return: a surface seen through dust
    BEHIND_VEIL = 25
    #: moving: within ``continuity_radius_m`` of a return found solid in the previous sweep, not see-through (not dust)
    CONTINUED_OBJECT = 26


SubsetKind = Literal["static", "moving"]
PrelabelMethod = Literal["auto", "range_image", "map"]


@dataclass(frozen=True, slots=True)
class PrelabelParams:
    """Pre-labeling parameters (meaning and defaults in ``docs/prelabel.md``)."""

    method: PrelabelMethod = "auto"
    # static sensor: range image reference
    margin_abs_m: float = 0.2
    margin_rel: float = 0.03
    surface_quantile: float = 0.1
    neighbourhood: tuple[int, int] = (1, 1)
    min_return_fraction: float = 0.1
    unseen_score: float = 0.9
    max_reference_frames: int = 32
    surface_match: bool = True  # in front of its own pixel's surface, explained by no neighbour's: dust
    # static sensor: foreground that forms a smooth connected surface is a solid object, not dust
    coherence: bool = True
    coherence_window: tuple[int, int] = (2, 3)
    coherence_tol_abs_m: float = 0.08
    coherence_tol_rel: float = 0.03
    coherence_min_neighbours: int = 2
    coherence_min_share: float = 0.3
    min_component_points: int = 4
    solid_score: float = 0.2
    reflectivity: bool = True
    reflectivity_tol: float = 0.3
    occlusion: bool = True  # neighbours in front of a point do not count against it
    occlusion_share: float = 0.5
    ridge: bool = True  # a steady run along a ring (a thin object seen lengthwise) joins a component
    ridge_gap: int = 2
    # static sensor: foreground next to last sweep's solid objects continues them (stateful, frames in order)
    persistence: bool = True
    persistence_window: tuple[int, int] = (1, 2)
    persistence_tol_m: float = 0.3
    persistent_components: bool = True  # a small component continuing one of the previous sweep is solid
    small_component_points: int = 3
    steady_foreground: bool = True  # foreground whose neighbours over the last sweeps mostly agree is solid
    steady_sweeps: int = 4
    steady_min_agreeing: int = 3
    steady_share: float = 0.4
    steady_max_neighbours: int = 4  # only points this sparse in their sweep
    attached: bool = True  # a lone dust candidate next to a solid return at about its depth is solid
    attached_max_dust: int = 2
    attached_step_m: float = 0.7  # behind the solid return next to it ...
    attached_front_m: float = 0.4  # ... or in front of it
    attached_behind_tol_m: float = 0.15  # a second return this close to a solid find next to it: seen through dust
    # static sensor: a first return close in front of the surface with a second return at the surface is dust
    second_return: bool = True
    second_return_margin_m: float = 0.06
    # moving sensor: reference map in the world frame
    voxel_m: float = 0.05
    zeta_m: float = 0.2
    delta: int = 1
    observed_voxel_m: float = 0.5
    ray_stride: int = 8
    unobserved_score: float = 0.5
    # moving sensor: local surface model, second return and solid objects (docs/prelabel.md)
    surface_model: bool = True
    surface_cell_m: float = 0.15
    surface_margin_abs_m: float = 0.04
    surface_margin_rel: float = 0.003
    surface_thickness_factor: float = 3.0
    map_second_return: bool = True
    map_second_return_margin_m: float = 0.1
    map_second_return_offset_m: float = 0.02
    map_solid: bool = True
    map_coherence: bool = True
    persistence_frames: int = 10
    persistence_radius_m: float = 0.6
    persistence_thickness_m: float = 0.02
    persistence_min_neighbours: int = 6
    component_link_m: float = 0.3
    component_seed_share: float = 0.2
    opaque_min_points: int = 12
    map_behind_veil: bool = True
    behind_veil_gap_m: float = 0.3
    behind_veil_min_agreeing: int = 1  # neighbours at its range, none deeper: a surface, not a deeper dust echo
    map_continuity: bool = True  # a candidate next to last sweep's solid finds continues that object
    continuity_radius_m: float = 0.2  # 2 m/s at 10 Hz: a brisk walk in one sweep period
    continuity_see_through_share: float = 0.2  # found components seen through more than this are not carried on
    continuity_behind_share: float = 0.7  # nor those more than this of second returns (seen behind something)
    seed_radius_m: float = 0.5
    point_seed_share: float = 0.3
    vertical_rings: int = 2
    vertical_tol_m: float = 0.03
    vertical_min_agreeing: int = 2
    map_coherence_window: tuple[int, int] = (1, 2)
    map_coherence_tol_abs_m: float = 0.05
    map_coherence_tol_rel: float = 0.01
    map_coherence_min_neighbours: int = 4
    map_coherence_min_points: int = 8

    def resolved_method(self, kind: SubsetKind) -> Literal["range_image", "map"]:
        """The method a subset of ``kind`` uses: ``auto`` is range image when static."""
        if self.method == "auto":
            return "range_image" if kind == "static" else "map"
        return self.method


def low_confidence_label(score: float) -> int:
    """Label of a low-confidence case from its configured score (0.5 is unlabeled)."""
    if score > 0.5:
        return LABEL_DUST
    if score < 0.5:
        return LABEL_NONDUST
    return LABEL_UNLABELED


def with_labels(
    frame: Frame,
    label: npt.NDArray[np.uint8],
    score: npt.NDArray[np.float32],
    cue: npt.NDArray[np.uint8],
) -> Frame:
    """The frame with its pre-labels, scores and deciding cues (``label_source`` set where labeled).

    Columns already of their dtype are taken as they are, not copied.
    """
    # the mask's bytes are the sources, SOURCE_PRELABEL being 1 and SOURCE_NONE 0 (tests/test_prelabel_images.py)
    source = np.not_equal(label, LABEL_UNLABELED).view(np.uint8)
    return frame.with_points(
        label=label,
        label_source=source,
        prelabel_score=score.astype(np.float32, copy=False),
        prelabel_cue=cue.astype(np.uint8, copy=False),
    )
