"""Static sensor: a per-pixel reference surface in the range image.

Per (ring, column) pixel a robust surface range from the dust-free frames (a
low quantile over both echoes) and how often the pixel returns. The surface is
the minimum over a small ring/column neighbourhood, so a depth edge that moves
by a pixel does not look like a return in front of the wall. A return more than
``max(margin_abs_m, margin_rel * surface)`` in front of it is dust; so is a
return where the reference (and its neighbourhood) saw nothing. The cues in
:mod:`dustdata.steps.prelabel.static_cues` (within a sweep),
:mod:`dustdata.steps.prelabel.static_sweeps` (across sweeps) and
:mod:`dustdata.steps.prelabel.static_attached` then revise that range test.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import ndimage

from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, UNKNOWN_INDEX
from dustdata.steps.prelabel.params import Cue, low_confidence_label, with_labels
from dustdata.steps.prelabel.pixel_images import indices, take_where
from dustdata.steps.prelabel.static_attached import AttachedMemory, Window, attached_returns
from dustdata.steps.prelabel.static_cues import Components, components_at, veiling_at
from dustdata.steps.prelabel.static_sweeps import SolidImage, persisting_at, steady_foreground

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Sequence

    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams

_NO_RETURN_CM = np.uint16(0)
_MAX_CM = 65534


@dataclass(frozen=True, slots=True)
class StaticReference:
    """Per-pixel reference surface of a static sensor.

    ``surface_m`` is the neighbourhood-minimum surface range in metres
    (``inf`` where neither the pixel nor its neighbours returned);
    ``pixel_surface_m`` the pixel's own robust surface (``nan`` if it never
    returned often enough); ``return_fraction`` the fraction of reference
    frames in which the pixel returned; ``hiding`` marks the pixels whose own
    surface is far enough behind the neighbourhood surface that the minimum
    can hide dust there (``surface_match``); ``own_front_below_mm`` bounds the
    ranges (mm) that can be in front of a hiding pixel's own surface by more
    than its margin (0 elsewhere), with slack: it only preselects.

    The ``cell_`` tables hold the same values flat in column-major order
    (``column * rings + ring``: a point's *cell*), the order a capture's sweep
    comes in (column by column, each echo), so the labeler's per-point
    gathers read them nearly in sequence (about three times faster than
    row-major tables).
    """

    surface_m: npt.NDArray[np.float32]
    pixel_surface_m: npt.NDArray[np.float32]
    return_fraction: npt.NDArray[np.float32]
    n_frames: int
    hiding: npt.NDArray[np.bool_]
    own_front_below_mm: npt.NDArray[np.uint32]
    cell_surface_m: npt.NDArray[np.float64] = field(init=False, repr=False)  # float64: as the range test reads it
    cell_pixel_surface_m: npt.NDArray[np.float32] = field(init=False, repr=False)
    cell_own_front_below_mm: npt.NDArray[np.uint32] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        """The column-major tables."""
        object.__setattr__(self, "cell_surface_m", _by_cell(self.surface_m).astype(np.float64))
        object.__setattr__(self, "cell_pixel_surface_m", _by_cell(self.pixel_surface_m))
        object.__setattr__(self, "cell_own_front_below_mm", _by_cell(self.own_front_below_mm))

    @property
    def shape(self) -> tuple[int, int]:
        """(rings, columns) of the range image."""
        return (int(self.surface_m.shape[0]), int(self.surface_m.shape[1]))

    @classmethod
    def build(cls, frames: Iterable[Frame], params: PrelabelParams) -> StaticReference:
        """Model the surface from dust-free frames (at most ``2 * max_reference_frames`` are held)."""
        stack = _RangeStack(params.max_reference_frames)
        for frame in frames:
            stack.add(frame)
        return stack.reference(params)


def _by_cell(image: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """A (rings, columns) image flat in column-major order: index ``column * rings + ring``."""
    flat: npt.NDArray[Any] = np.ascontiguousarray(image.T).ravel()
    return flat


class _RangeStack:
    """Range images (cm, both echoes) of reference frames, decimated by stride doubling."""

    def __init__(self, max_frames: int) -> None:
        self.max_frames = max_frames
        self.images: list[npt.NDArray[np.uint16]] = []
        self.stride = 1
        self.seen = 0

    def add(self, frame: Frame) -> None:
        index = self.seen
        self.seen += 1
        if index % self.stride:
            return
        self.images.append(_range_image(frame))
        if len(self.images) >= 2 * self.max_frames:
            self.images = self.images[::2]
            self.stride *= 2

    def reference(self, params: PrelabelParams) -> StaticReference:
        if not self.images:
            raise ValueError("the static reference has no frames")
        rings = max(image.shape[1] for image in self.images)
        columns = max(image.shape[2] for image in self.images)
        stack = np.zeros((len(self.images), 2, rings, columns), dtype=np.uint16)
        for index, image in enumerate(self.images):
            stack[index, :, : image.shape[1], : image.shape[2]] = image
        count_type = np.min_scalar_type(2 * len(self.images))  # counts fit in a byte or two
        returned = (stack[:, 0] != _NO_RETURN_CM) | (stack[:, 1] != _NO_RETURN_CM)
        return_fraction = (returned.sum(axis=0, dtype=count_type) / len(self.images)).astype(np.float32)
        samples = stack.reshape(-1, rings, columns)
        del stack
        n_valid = (samples != _NO_RETURN_CM).sum(axis=0, dtype=count_type).astype(np.intp)
        pick = np.floor(params.surface_quantile * np.maximum(n_valid - 1, 0)).astype(np.intp)
        surface_cm = _order_statistic(samples, pick)
        valid = (n_valid > 0) & (return_fraction >= params.min_return_fraction)
        pixel_surface = np.where(valid, surface_cm.astype(np.float32) / 100.0, np.float32(np.nan)).astype(np.float32)
        rings_half, columns_half = params.neighbourhood
        surface = ndimage.minimum_filter(
            np.where(valid, pixel_surface, np.float32(np.inf)),
            size=(2 * rings_half + 1, 2 * columns_half + 1),
            mode=("nearest", "wrap"),
        ).astype(np.float32)
        hiding = _hiding(pixel_surface, surface, params)
        return StaticReference(
            surface_m=surface,
            pixel_surface_m=pixel_surface,
            return_fraction=return_fraction,
            n_frames=len(self.images),
            hiding=hiding,
            own_front_below_mm=_own_front_below_mm(pixel_surface, hiding, params),
        )


def _hiding(
    pixel_surface: npt.NDArray[np.float32], surface: npt.NDArray[np.float32], params: PrelabelParams
) -> npt.NDArray[np.bool_]:
    """Pixels where a return behind the neighbourhood surface can still be in front of its own (by the margins).

    Not in front of the neighbourhood surface ``s`` means at most its margin
    in front; more than its own margin in front of its own surface ``p`` then
    needs ``p - s`` above the difference of the margins (a millimetre of
    slack for rounding: this only preselects).
    """
    own = pixel_surface.astype(np.float64)
    least = surface.astype(np.float64)
    with np.errstate(invalid="ignore"):
        margins = np.maximum(params.margin_abs_m, params.margin_rel * own) - np.maximum(
            params.margin_abs_m, params.margin_rel * least
        )
        hiding: npt.NDArray[np.bool_] = own - least > margins - 1e-3
    return hiding


def _own_front_below_mm(
    pixel_surface: npt.NDArray[np.float32], hiding: npt.NDArray[np.bool_], params: PrelabelParams
) -> npt.NDArray[np.uint32]:
    """Per pixel: whole millimetres above every range in front of its own surface by more than its margin (0: none).

    Ten millimetres of slack over the rounding (``range_m`` is ``range_mm /
    1000`` in float64): a return at or beyond the bound is never in front, so
    the own-surface test compares the integer ranges of every point first and
    computes the exact test only for the few below it.
    """
    own = pixel_surface.astype(np.float64)
    with np.errstate(invalid="ignore"):
        front_mm = np.floor(1000.0 * (own - np.maximum(params.margin_abs_m, params.margin_rel * own))) + 10.0
        usable = hiding & (front_mm > 0)  # NaN (no own surface): never in front
    return np.where(usable, np.minimum(front_mm, float(np.iinfo(np.uint32).max)), 0.0).astype(np.uint32)


def _order_statistic(samples: npt.NDArray[np.uint16], pick: npt.NDArray[np.intp]) -> npt.NDArray[np.uint16]:
    """Per pixel of ``samples`` (sample, ring, column), the ``pick``-th smallest return (0: no return, counted last).

    The ranks asked for are low (a low quantile), so instead of sorting every
    pixel's samples this steps through each pixel's distinct values from the
    smallest, a few passes over all pixels at once: the answer is the first
    value with more than ``pick`` samples at or below it. The values are the
    ranges less one, so that no return (0) wraps around to the largest; then
    the smallest value above ``value`` is ``value + 1`` plus the smallest of
    ``values - (value + 1)`` (those at or below it wrap above every larger
    one), which exists for every pixel still open, and counts fit in a byte
    or two.
    """
    values = samples - np.uint16(1)
    count_type = np.min_scalar_type(len(samples))
    result = np.full(pick.shape, 0xFFFF, dtype=np.uint16)
    open_pixels = np.ones(pick.shape, dtype=bool)
    value = values.min(axis=0)
    at_or_below, shifted = np.empty(values.shape, dtype=bool), np.empty_like(values)  # each pass's, reused
    for _ in range(int(pick.max(initial=0)) + 1):
        np.less_equal(values, value, out=at_or_below)
        reached = open_pixels & (at_or_below.sum(axis=0, dtype=count_type) > pick)
        result[reached] = value[reached] + np.uint16(1)
        open_pixels &= ~reached
        if not open_pixels.any():
            break
        above = value + np.uint16(1)  # an open pixel's value is below its largest: no wrap
        value = np.subtract(values, above, out=shifted).min(axis=0)
        value += above
    return result


def _range_image(frame: Frame) -> npt.NDArray[np.uint16]:
    """The frame's ranges (cm, 0: no return) as a (echo, ring, column) image of its first two echoes.

    The centimetres are rounded in float32, which gives float64's result for
    every ``range_mm``: below 2**24 mm the quotient is within 0.004 of the
    exact one (a tie, x.5, is exact), farther ranges clip to ``_MAX_CM`` either way.
    """
    points = frame.points
    ring, column, echo, range_mm = points["ring"], points["column"], points["echo"], points["range_mm"]
    # usually every point is known: four reductions tell, no mask to build (UNKNOWN_INDEX is
    # uint16's largest value, so a ring or column holds one exactly when its maximum is it)
    if len(ring) and (
        max(int(ring.max()), int(column.max())) == UNKNOWN_INDEX or int(echo.max()) > 1 or int(range_mm.min()) == 0
    ):
        at = indices((ring != UNKNOWN_INDEX) & (column != UNKNOWN_INDEX) & (echo < 2) & (range_mm > 0))
        ring, column, echo, range_mm = ring.take(at), column.take(at), echo.take(at), range_mm.take(at)
    rings = int(ring.max()) + 1 if len(ring) else 1
    columns = int(column.max()) + 1 if len(column) else 1
    pixel = echo.astype(np.intp)  # flat (echo, ring, column), built in place
    pixel *= rings
    pixel += ring
    pixel *= columns
    pixel += column
    range_cm = np.divide(range_mm, np.float32(10.0), dtype=np.float32)  # half the bytes of float64
    np.rint(range_cm, out=range_cm)
    np.clip(range_cm, 1, _MAX_CM, out=range_cm)
    image = np.zeros(2 * rings * columns, dtype=np.uint16)
    image[pixel] = range_cm.astype(np.uint16)  # whole centimetres in [1, _MAX_CM]: exact (cast first: faster)
    return image.reshape(2, rings, columns)


def prelabel_static(
    frame: Frame,
    reference: StaticReference,
    params: PrelabelParams,
    previous: SolidImage | None = None,
    previous_components: SolidImage | None = None,
    previous_foreground: Sequence[SolidImage] = (),
) -> Frame:
    """Label a static sensor's frame against its reference range image.

    ``previous`` holds the solid objects of the recording's previous sweep (the
    persistence cue), ``previous_components`` all its coherent components, the
    small ones too (the persistent-component cue), ``previous_foreground`` the
    foreground of the last sweeps, latest first (the steady-foreground cue);
    :class:`StaticLabeler` keeps them from frame to frame.
    """
    return _labeled(frame, reference, params, (previous, previous_components), previous_foreground)[0]


def _labeled(
    frame: Frame,
    reference: StaticReference,
    params: PrelabelParams,
    previous_solids: tuple[SolidImage | None, SolidImage | Callable[[], SolidImage] | None],
    previous_foreground: Sequence[SolidImage],
    attached_memory: AttachedMemory | None = None,
) -> tuple[Frame, Components, SolidImage | None]:
    """The labeled frame, its coherent components and its foreground image (if the steady cue is on).

    The foreground is listed once (indices): the cues after the second return
    only take returns out of it, so each one's candidates are a gather over
    that list, not a scan of the frame. The previous sweep's components may
    come as the function that builds their image: only a sweep with small
    components of its own reads it.
    """
    previous, previous_components = previous_solids
    range_m, cell, seen, label, score, cue = _range_test(frame, reference, params)
    decided = (label, score, cue)
    veiled = None
    if params.second_return:
        veiled_at = veiling_at(frame, range_m, reference.cell_pixel_surface_m, params, seen, cell)
        if len(veiled_at):  # none: no mask to build and read (None)
            newly = veiled_at.take(indices(label.take(veiled_at) == LABEL_NONDUST))
            _mark(decided, newly, LABEL_DUST, Cue.SECOND_RETURN)
            veiled = np.zeros(frame.n_points, dtype=bool)
            veiled[veiled_at] = True
    foreground = indices(label == LABEL_DUST)
    if params.coherence:
        components = components_at(frame, range_m, foreground, params, reference.shape, veiled)
    else:
        components = Components.none(frame.n_points)
    candidates = foreground if veiled is None else take_where(foreground, ~veiled.take(foreground))  # never solid
    solid_cues = []  # later ones decide where two do
    if params.persistence and previous is not None:
        solid_cues.append((persisting_at(frame, range_m, candidates, previous, params), Cue.TEMPORAL))
    if params.persistent_components and previous_components is not None and len(components.small_at):
        if not isinstance(previous_components, SolidImage):
            previous_components = previous_components()
        continuing = _continuing(frame, range_m, components, previous_components, params)
        solid_cues.append((continuing, Cue.PERSISTENT_COMPONENT))
    solid_cues.append((components.frame_index(components.solid_at), Cue.COHERENCE))
    for solid, solid_cue in solid_cues:
        _mark(decided, solid, LABEL_NONDUST, solid_cue, params.solid_score)
    found = [solid for solid, _ in solid_cues]  # the other cues' solid finds: the attached cue's anchors
    image = None
    if params.steady_foreground:
        image = _solid_image(frame, components, None, foreground, (reference.shape, params), with_near=False)
        candidates = take_where(candidates, label.take(candidates) == LABEL_DUST)
        history = [image, *previous_foreground[: params.steady_sweeps]]
        steady = steady_foreground(frame, range_m, candidates, history, params)
        _mark(decided, steady, LABEL_NONDUST, Cue.STEADY_FOREGROUND, params.solid_score)
        found.append(steady)
    if params.attached:
        dust = take_where(foreground, label.take(foreground) == LABEL_DUST)
        anchors = _union(found)  # ascending, as the frame's (label, cue) would list them
        _attach(frame, (range_m, cell), decided, (dust, veiled), anchors, attached_memory, params, reference.shape)
    return with_labels(frame, label, score.astype(np.float32), cue), components, image


def _union(lists: list[npt.NDArray[np.intp]]) -> npt.NDArray[np.intp]:
    """The indices in any of ``lists``, ascending, each once (a sort: several times faster than ``np.unique``)."""
    joined = np.sort(np.concatenate(lists))
    if len(joined) < 2:
        return joined
    first = np.empty(len(joined), dtype=bool)
    first[0] = True
    np.not_equal(joined[1:], joined[:-1], out=first[1:])
    return take_where(joined, first)


def _continuing(
    frame: Frame, range_m: npt.NDArray[np.float64], components: Components, previous: SolidImage, params: PrelabelParams
) -> npt.NDArray[np.intp]:
    """The members of small components with a member next to the previous sweep's components (indices)."""
    small = components.frame_index(components.small_at)  # ascending
    component = take_where(components.member_component, ~components.member_solid)
    continuing = np.searchsorted(small, persisting_at(frame, range_m, small, previous, params))
    grown = np.zeros(int(component.max()) + 1, dtype=bool)
    grown[component.take(continuing)] = True
    return take_where(small, grown.take(component))


def _solid_image(
    frame: Frame,
    components: Components,
    chosen: npt.NDArray[np.intp] | None,
    fallback: npt.NDArray[np.intp],
    setting: tuple[tuple[int, int], PrelabelParams],
    with_near: bool = True,
) -> SolidImage:
    """The image of the coherence cue's returns at positions ``chosen`` (None: all), or of the frame's ``fallback``.

    The returns' columns are gathered already; ``fallback`` (indices, the same
    returns) serves when the cue looked at none.
    """
    shape, params = setting
    if components.returns is None:
        return SolidImage.at(frame, fallback, shape, params, with_near)
    return SolidImage.of_returns(components.returns, chosen, shape, params, with_near)


def _attach(
    frame: Frame,
    at: tuple[npt.NDArray[np.float64], npt.NDArray[np.intp]],
    decided: tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64], npt.NDArray[np.uint8]],
    dust: tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_] | None],
    found: npt.NDArray[np.intp],
    memory: AttachedMemory | None,
    params: PrelabelParams,
    shape: tuple[int, int],
) -> None:
    """Revise ``decided`` (label, score, cue) in place: lone dust returns attached to a solid object are solid.

    ``at`` holds every point's range and reference cell, ``dust`` the returns
    still labeled dust (indices) and the veiled ones (mask, or None). The
    other cues' solid finds (``found``: indices, ascending) anchor it, with
    the previous sweep's that ``memory`` keeps (None: a single frame);
    ``memory`` then keeps this sweep's, its own finds too.
    """
    range_m, cell = at
    window = (
        Window(params.coherence_window, shape) if memory is None else memory.window_for(params.coherence_window, shape)
    )
    solid = window.anchors(frame, found, cell, range_m)
    anchors = solid if memory is None or memory.previous is None else solid.joined(memory.previous)
    attached = np.zeros(0, dtype=np.intp)
    if len(anchors):
        attached = attached_returns(frame, range_m, cell, dust, anchors, params, window)
        _mark(decided, attached, LABEL_NONDUST, Cue.ATTACHED, params.solid_score)
    if memory is not None:
        memory.previous = solid.joined(window.anchors(frame, attached, cell, range_m))


def _mark(
    decided: tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64], npt.NDArray[np.uint8]],
    index: npt.NDArray[np.intp],
    label_value: int,
    cue_value: int,
    score_value: float | None = None,
) -> None:
    """Set label and cue of the points at ``index`` of ``decided``, their score to ``score_value`` (None: >= 0.75).

    Indices, not the mask: a long mask would be scanned once per array.
    """
    label, score, cue = decided
    label[index] = label_value
    score[index] = np.maximum(score.take(index), 0.75) if score_value is None else score_value
    cue[index] = cue_value


def _range_test(
    frame: Frame, reference: StaticReference, params: PrelabelParams
) -> tuple[
    npt.NDArray[np.float64],
    npt.NDArray[np.intp],
    npt.NDArray[np.bool_],
    npt.NDArray[np.uint8],
    npt.NDArray[np.float64],
    npt.NDArray[np.uint8],
]:
    """Range (m), reference cell, whether the reference saw it, and label, score and cue of the range test.

    A point's cell is ``column * rings + ring`` (0 outside the image). These
    are whole-frame passes: the cell tables are read in about the frame's
    order, and the score is clipped in place.
    """
    points = frame.points
    rings, columns = reference.shape
    ring, column = points["ring"], points["column"]
    cell = column.astype(np.intp)
    cell *= rings
    cell += ring
    inside = len(cell) == 0 or (int(ring.max()) < rings and int(column.max()) < columns)
    known = None if inside else (ring < rings) & (column < columns)
    if known is None:  # the usual case: no cell to mask
        surface = reference.cell_surface_m.take(cell)
    else:
        cell[~known] = 0
        surface = reference.cell_surface_m.take(cell)
        surface[~known] = np.nan
    range_m = points["range_mm"] / 1000.0  # float64
    seen = np.isfinite(surface)  # NaN where not known
    not_seen = indices(~seen)  # few: their label, score and cue are set by index
    unseen = not_seen if known is None else not_seen.take(indices(known.take(not_seen)))
    margin = np.maximum(params.margin_abs_m, params.margin_rel * surface)
    with np.errstate(invalid="ignore"):  # inf and NaN surfaces: not seen, decided below
        deficit = np.subtract(surface, range_m, out=surface)  # the surface is not read again
        score = np.multiply(margin, 2.0)
        np.divide(deficit, score, out=score)
        np.clip(score, 0.0, 1.0, out=score)
        label = np.greater(deficit, margin).view(np.uint8)  # LABEL_DUST is 1, LABEL_NONDUST 0
    score[not_seen] = 0.5
    label[not_seen] = LABEL_UNLABELED
    cue = np.empty(len(label), dtype=np.uint8)
    cue.fill(Cue.SURFACE)
    cue[not_seen] = Cue.NONE
    cue[unseen] = Cue.UNSEEN
    if params.surface_match:
        unexplained = _unexplained(reference, params, range_m, cell, (points["range_mm"], label, seen))
        _mark((label, score, cue), unexplained, LABEL_DUST, Cue.OWN_SURFACE)
    score[unseen] = params.unseen_score
    label[unseen] = low_confidence_label(params.unseen_score)
    return range_m, cell, seen, label, score, cue


def _unexplained(
    reference: StaticReference,
    params: PrelabelParams,
    range_m: npt.NDArray[np.float64],
    cell: npt.NDArray[np.intp],
    tested: tuple[npt.NDArray[np.uint32], npt.NDArray[np.uint8], npt.NDArray[np.bool_]],
) -> npt.NDArray[np.intp]:
    """Of the seen returns the range test left not dust, those no reference surface explains (indices).

    The neighbourhood minimum hides dust at depth edges and over floors seen at
    grazing angles (the ring below is nearer): a return in front of its own
    pixel's surface by more than the margin that is not within the margin of
    any neighbour's own surface either is dust. ``cell`` holds every point's
    reference cell, ``tested`` its ``range_mm``, label and whether its pixel
    was seen; the integer bound of ``own_front_below_mm`` preselects the few
    returns the exact test looks at.
    """
    range_mm, label, seen = tested
    rings, columns = reference.shape
    index: npt.NDArray[np.intp] = indices(range_mm < reference.cell_own_front_below_mm.take(cell))
    index = index.take(indices(seen.take(index) & (label.take(index) == LABEL_NONDUST)))  # the bound: hiding
    with np.errstate(invalid="ignore"):
        own_surface = reference.cell_pixel_surface_m.take(cell.take(index)).astype(np.float64)
        margin = np.maximum(params.margin_abs_m, params.margin_rel * own_surface)
        index = index.take(indices(own_surface - range_m.take(index) > margin))  # the exact test
    if len(index) == 0:
        return index
    column, ring = np.divmod(cell.take(index), rings)
    rings_half, columns_half = params.neighbourhood
    neighbour_ring = np.minimum(np.maximum(ring[:, np.newaxis] + np.arange(-rings_half, rings_half + 1), 0), rings - 1)
    neighbour_column = (column[:, np.newaxis] + np.arange(-columns_half, columns_half + 1)) % columns
    neighbour = (neighbour_ring * columns)[:, :, np.newaxis] + neighbour_column[
        :, np.newaxis, :
    ]  # (point, ring, column), row-major
    surface = reference.pixel_surface_m.ravel().take(neighbour).astype(np.float64)
    margin = np.maximum(params.margin_abs_m, params.margin_rel * surface)
    with np.errstate(invalid="ignore"):
        explained = (np.abs(surface - range_m.take(index)[:, np.newaxis, np.newaxis]) <= margin).any(axis=(1, 2))
    unexplained: npt.NDArray[np.intp] = index[~explained]
    return unexplained


class StaticLabeler:
    """Labels one recording's frames, given in order, against its reference (it remembers the last sweeps)."""

    def __init__(self, reference: StaticReference, params: PrelabelParams) -> None:
        """Start a recording: its first frame has no previous sweep."""
        self.reference = reference
        self.params = params
        self.previous: SolidImage | None = None
        self.previous_components: SolidImage | Callable[[], SolidImage] | None = None  # built when read
        self.previous_foreground: list[SolidImage] = []  # latest first
        self.attached_memory = AttachedMemory()  # every solid find of the last sweep

    def __call__(self, frame: Frame) -> Frame:
        """The labeled frame; its coherent components seed the next frame's persistence cues."""
        solids = (self.previous, self.previous_components)
        labeled, components, foreground = _labeled(
            frame, self.reference, self.params, solids, self.previous_foreground, self.attached_memory
        )
        shape, params = self.reference.shape, self.params
        if foreground is not None:
            self.previous_foreground = [foreground, *self.previous_foreground][: params.steady_sweeps]
        setting = (shape, params)
        if params.persistence:  # the returns the coherence cue decided (no later cue revises them)
            solid = components.solid_at
            self.previous = _solid_image(labeled, components, solid, components.frame_index(solid), setting)
        if params.persistent_components:
            if params.persistence and len(components.member_at) == len(components.solid_at):  # no small ones
                self.previous_components = self.previous
            else:
                members = components.member_at
                self.previous_components = partial(
                    _solid_image, labeled, components, members, components.frame_index(members), setting
                )
        return labeled
