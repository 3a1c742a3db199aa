"""Moving-sensor cue: a solid object found in one sweep is still there in the next.

The solid-object cues (:mod:`dustdata.steps.prelabel.moving_cues`) find a
dark-clad walker in the sweeps where enough of its few returns line up; this
cue carries those finds over to the sweeps between, in the world frame, unless
the beam shows the return semi-transparent.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from dustdata.frame import UNKNOWN_INDEX
from dustdata.steps.prelabel.params import Cue

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams


def seen_through(frame: Frame, index: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
    """Which of the points at ``index`` are first returns whose pixel has a second return (the beam went on).

    The same as a finite :func:`second_return_gap` over every second return, for
    a few points: a pixel mask of the second returns, no range image.
    """
    points = frame.points
    ring, column, echo = points["ring"], points["column"], points["echo"]
    second = np.flatnonzero((echo == 1) & (ring != UNKNOWN_INDEX) & (column != UNKNOWN_INDEX))
    result = np.zeros(len(index), dtype=bool)
    if len(second) == 0 or len(index) == 0:
        return result
    tested = index[(echo[index] == 0) & (ring[index] != UNKNOWN_INDEX) & (column[index] != UNKNOWN_INDEX)]
    rings = int(max(ring[second].max(), ring[tested].max(initial=0))) + 1
    columns = int(max(column[second].max(), column[tested].max(initial=0))) + 1
    behind = np.zeros((rings, columns), dtype=bool)
    behind[ring[second], column[second]] = True
    result[np.searchsorted(index, tested)] = behind[ring[tested], column[tested]]
    return result


class ContinuedObjects:
    """Continues the previous sweep's solid finds into this sweep (world frame, frames in order).

    A dark-clad walker returns only a few beams a sweep. The solid-object cues
    find it in the sweeps where enough of them line up and miss it in the
    sweeps between, where its returns are single points in clear air; but it is
    still there, at most a walking step per sweep period away. So a candidate
    within ``continuity_radius_m`` of a return found solid in the previous sweep
    continues that object, unless its beam shows it semi-transparent (a first
    return with a second return behind: the beam went on through). A body is
    opaque: a found component of which more than ``continuity_see_through_share``
    of the found returns were seen through is a patch of plume the cues took for
    an object, and is not carried on. Nor is one of which more than
    ``continuity_behind_share`` are second returns, seen only behind something
    else: a dense plume echoes twice, and its deeper echoes are now and then
    found solid. Nor is what this cue continued, so it cannot feed on itself
    and creep into a plume sweep after sweep.
    """

    def __init__(self, params: PrelabelParams) -> None:
        """Start a recording: no previous sweep."""
        self.params = params
        self.previous: npt.NDArray[np.float64] = np.zeros((0, 3))

    def __call__(
        self,
        frame: Frame,
        index: npt.NDArray[np.intp],
        points: npt.NDArray[np.float64],
        decided: npt.NDArray[np.uint8],
        component: npt.NDArray[np.int32],
        see_through: npt.NDArray[np.bool_],
    ) -> None:
        """Mark the candidates (``index``, world ``points``, ``component``) continuing last sweep's finds, in place.

        Then keep for the next sweep this sweep's finds (``decided`` before this cue) that may be carried on.
        ``see_through`` is :func:`seen_through` of ``index`` (the caller's opaque test needs it too).
        """
        params = self.params
        if not params.map_continuity or len(index) == 0:
            self.previous = np.zeros((0, 3))
            return
        found = decided[index] != Cue.NONE
        open_index = np.flatnonzero(~found & ~see_through)
        if len(self.previous) and len(open_index):
            distance, _ = cKDTree(self.previous, balanced_tree=False, compact_nodes=False).query(
                points.take(open_index, axis=0), distance_upper_bound=params.continuity_radius_m
            )
            decided[index[open_index[np.isfinite(distance)]]] = Cue.CONTINUED_OBJECT
        self.previous = points[found & self._carried(component, found, see_through, frame.points["echo"][index] == 1)]

    def _carried(
        self,
        component: npt.NDArray[np.int32],
        found: npt.NDArray[np.bool_],
        see_through: npt.NDArray[np.bool_],
        behind: npt.NDArray[np.bool_],
    ) -> npt.NDArray[np.bool_]:
        """Per candidate, whether its component's finds are few enough seen through or behind to carry on."""
        found_count = np.bincount(component, weights=found)
        seen = (
            np.bincount(component, weights=found & see_through)
            <= self.params.continuity_see_through_share * found_count
        )
        shown = np.bincount(component, weights=found & behind) <= self.params.continuity_behind_share * found_count
        carried: npt.NDArray[np.bool_] = (seen & shown)[component]
        return carried
