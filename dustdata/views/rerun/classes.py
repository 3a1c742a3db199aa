"""What a point looks like in the QA view: its class id and its intensity and reflectivity colours.

The class of a point is its label, except where a manual label overrides the pre-label: those
points get a class of their own per label, so a curator sees where the two disagree. The
pre-label of a manually labeled point is not stored; it is read back from ``prelabel_score``,
which keeps the pre-labeler's decision (dust above 0.5, non-dust below, unlabeled at 0.5;
``docs/prelabel.md``). Without that column no override can be told and none is shown.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_MANUAL

if TYPE_CHECKING:
    from collections.abc import Mapping

    import numpy.typing as npt

#: Class ids of the annotation context (0 is a range-image pixel without a return).
CLASS_NO_RETURN = 0
CLASS_NONDUST = 1
CLASS_DUST = 2
CLASS_UNLABELED = 3
CLASS_MANUAL_NONDUST = 4
CLASS_MANUAL_DUST = 5

#: (class id, name, RGB) of every class, in id order.
CLASSES: tuple[tuple[int, str, tuple[int, int, int]], ...] = (
    (CLASS_NO_RETURN, "no return", (0, 0, 0)),
    (CLASS_NONDUST, "nondust", (110, 150, 210)),
    (CLASS_DUST, "dust", (240, 150, 20)),
    (CLASS_UNLABELED, "unlabeled", (150, 150, 150)),
    (CLASS_MANUAL_NONDUST, "nondust (manual, overrides pre-label)", (40, 210, 90)),
    (CLASS_MANUAL_DUST, "dust (manual, overrides pre-label)", (230, 30, 200)),
)
N_CLASSES = len(CLASSES)

#: Class of each label value; labels other than the three known ones show as unlabeled.
_CLASS_OF_LABEL = np.full(256, CLASS_UNLABELED, dtype=np.uint8)
_CLASS_OF_LABEL[LABEL_NONDUST] = CLASS_NONDUST
_CLASS_OF_LABEL[LABEL_DUST] = CLASS_DUST

#: Intensity is photon counts over several decades: coloured on a log scale up to this value.
INTENSITY_FULL_SCALE = 4096.0
#: Calibrated reflectivity is 0-255 in the Ouster profiles the store holds: coloured linearly.
REFLECTIVITY_FULL_SCALE = 255.0


def prelabel_of(score: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
    """The pre-labeler's label from its score: its side of 0.5."""
    label: npt.NDArray[np.uint8] = np.where(
        score > 0.5, LABEL_DUST, np.where(score < 0.5, LABEL_NONDUST, LABEL_UNLABELED)
    ).astype(np.uint8)
    return label


def overrides(points: Mapping[str, npt.NDArray[Any]]) -> npt.NDArray[np.bool_]:
    """True where a manual label differs from the pre-label (none without ``prelabel_score``)."""
    manual: npt.NDArray[np.bool_] = points["label_source"] == SOURCE_MANUAL
    score = points.get("prelabel_score")
    if score is None or not manual.any():
        return np.zeros(len(manual), dtype=bool)
    where = np.flatnonzero(manual)
    manual[where] = points["label"][where] != prelabel_of(score[where])
    return manual


def point_classes(points: Mapping[str, npt.NDArray[Any]]) -> npt.NDArray[np.uint8]:
    """The class id of every point (see :data:`CLASSES`)."""
    label = points["label"]
    classes: npt.NDArray[np.uint8] = _CLASS_OF_LABEL[label]
    overridden = np.flatnonzero(overrides(points))
    if len(overridden):
        overridden_label = label[overridden]
        classes[overridden[overridden_label == LABEL_NONDUST]] = CLASS_MANUAL_NONDUST
        classes[overridden[overridden_label == LABEL_DUST]] = CLASS_MANUAL_DUST
    return classes


def _colour_map(anchors: npt.NDArray[np.float64], size: int = 256) -> npt.NDArray[np.uint32]:
    """A look-up table of packed RGBA colours (0xRRGGBBAA) interpolated between RGB anchors."""
    where = np.linspace(0.0, 1.0, len(anchors))
    steps = np.linspace(0.0, 1.0, size)
    channels = [np.rint(np.interp(steps, where, anchors[:, channel])).astype(np.uint32) for channel in range(3)]
    red, green, blue = channels
    packed: npt.NDArray[np.uint32] = (red * (1 << 24) + green * (1 << 16) + blue * (1 << 8) + 0xFF).astype(np.uint32)
    return packed


#: Dark blue through teal and green to yellow (perceptually ordered, readable on black).
_COLOUR_LUT = _colour_map(
    np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float64)
)


#: Colour of every uint16 value: intensity (clipped to 65535) on a log scale, reflectivity linear.
_INTENSITY_LUT = _COLOUR_LUT[
    np.clip(
        np.log1p(np.arange(1 << 16, dtype=np.float64)) / np.log1p(INTENSITY_FULL_SCALE) * (len(_COLOUR_LUT) - 1),
        0,
        len(_COLOUR_LUT) - 1,
    ).astype(np.intp)
]
_REFLECTIVITY_LUT = _COLOUR_LUT[
    np.clip(np.arange(1 << 16) / REFLECTIVITY_FULL_SCALE * (len(_COLOUR_LUT) - 1), 0, len(_COLOUR_LUT) - 1).astype(
        np.intp
    )
]


def intensity_colours(intensity: npt.NDArray[np.float32]) -> npt.NDArray[np.uint32]:
    """Packed RGBA colours of intensities, log scale, full colour at :data:`INTENSITY_FULL_SCALE`."""
    colours: npt.NDArray[np.uint32] = _INTENSITY_LUT[np.clip(intensity, 0, 65535).astype(np.uint16)]
    return colours


def reflectivity_colours(reflectivity: npt.NDArray[np.uint16]) -> npt.NDArray[np.uint32]:
    """Packed RGBA colours of reflectivities, linear up to :data:`REFLECTIVITY_FULL_SCALE`."""
    colours: npt.NDArray[np.uint32] = _REFLECTIVITY_LUT[reflectivity]
    return colours
