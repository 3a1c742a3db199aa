"""Why a point got its pre-label, as the QA view shows it: the deciding cue's class id, name and colour.

The cues are the codes of :class:`dustdata.steps.prelabel.Cue` (the store's optional
``prelabel_cue`` column). Names (:mod:`dustdata.views.cue_names`) and colours are derived from
that enum, so a cue added there shows here unchanged; a code this version does not know (a
store written by a newer one) is shown as ``cue N``. Cue class ids are :data:`CUE_CLASS_BASE`
plus the code, so they share one annotation context with the label classes
(``classes.CLASSES``) and a 3D view can map them onto ``Points3D:class_ids`` of the same
points (``layout``).
"""

from __future__ import annotations

import colorsys
from typing import TYPE_CHECKING

import numpy as np

from dustdata.steps.prelabel import Cue
from dustdata.views.cue_names import cue_name

if TYPE_CHECKING:
    from collections.abc import Mapping
    from typing import Any

    import numpy.typing as npt

#: Class id of cue code 0; the label classes (0-5) stay below it.
CUE_CLASS_BASE = 16
#: Codes a ``uint8`` column can hold.
CUE_CODES = 256
#: Colour of ``Cue.NONE`` (no reference pixel: not pre-labeled).
NONE_COLOUR = (120, 120, 120)
#: Hue step between consecutive codes (the golden ratio): neighbouring codes get distant hues.
_HUE_STEP = 0.618033988749895


def cue_colour(code: int) -> tuple[int, int, int]:
    """A distinct, stable colour per code (grey for ``none``), readable on the viewer's dark background."""
    if code == Cue.NONE:
        return NONE_COLOUR
    red, green, blue = colorsys.hsv_to_rgb((code * _HUE_STEP) % 1.0, 0.75, 0.95)
    return round(red * 255), round(green * 255), round(blue * 255)


def cue_class_id(code: int) -> int:
    """The annotation-context class id of a cue code."""
    return CUE_CLASS_BASE + code


#: (class id, name, RGB) of every cue the enum names, in code order.
CUE_CLASSES: tuple[tuple[int, str, tuple[int, int, int]], ...] = tuple(
    (cue_class_id(cue.value), f"cue: {cue_name(cue.value)}", cue_colour(cue.value)) for cue in Cue
)


def point_cue_classes(cue: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint16]:
    """Every point's cue class id."""
    classes: npt.NDArray[np.uint16] = cue.astype(np.uint16) + CUE_CLASS_BASE
    return classes


def cue_counts(points: Mapping[str, npt.NDArray[Any]]) -> npt.NDArray[np.int64]:
    """Points decided by each code, ``CUE_CODES`` long (all zero without the column)."""
    cue = points.get("prelabel_cue")
    if cue is None:
        return np.zeros(CUE_CODES, dtype=np.int64)
    counts: npt.NDArray[np.int64] = np.bincount(cue, minlength=CUE_CODES).astype(np.int64)
    return counts
