"""Static-sensor cues that revise the range test within a sweep: the second return, spatial coherence.

"Differs from the reference" is not "dust": people and carts that come in after
the reference are foreground too. These cues look at the foreground itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from dustdata.frame import UNKNOWN_INDEX
from dustdata.steps.prelabel.pixel_images import IndexImage, dilated, indices, padded_image, take_where

if TYPE_CHECKING:
    import numpy.typing as npt

    from dustdata.frame import Frame
    from dustdata.steps.prelabel.params import PrelabelParams


def veiling_at(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    pixel_surface_m: npt.NDArray[np.float32],
    params: PrelabelParams,
    candidates: npt.NDArray[np.bool_],
    pixel: npt.NDArray[np.intp],
) -> npt.NDArray[np.intp]:
    """Of ``candidates`` (pixels in the reference), first returns in front of their pixel's surface with a second there.

    Dust is semi-transparent: the beam goes on and the surface behind returns
    too. That tells dust a few centimetres off a wall or the floor, inside the
    range margin, from the wall itself (a single return at the surface).
    ``pixel`` is each point's flat index into ``pixel_surface_m`` (any order:
    the static labeler's column-major cells into the flat cell table). Returns
    indices, ascending. Two passes over the frame: the second returns, then
    the returns in their pixels; the rest looks at those few only.
    """
    echo = frame.points["echo"]
    is_second = indices(echo == 1)  # few: listed first, then filtered
    is_second = is_second[candidates.take(is_second)]
    if len(is_second) == 0:
        return is_second
    second_pixel = pixel.take(is_second)
    second = np.empty(pixel_surface_m.size, dtype=np.float32)
    second.fill(np.nan)
    second[second_pixel] = range_m.take(is_second)
    has_second = np.zeros(pixel_surface_m.size, dtype=bool)  # the few first returns paired: found by a byte image
    has_second[second_pixel] = True
    first = indices(has_second.take(pixel))  # every return in those pixels
    first = first.take(indices(candidates.take(first) & (echo.take(first) == 0)))
    first_pixel = pixel.take(first)
    behind64 = second.take(first_pixel).astype(np.float64)
    pixel_surface = pixel_surface_m.take(first_pixel).astype(np.float64)
    margin = np.maximum(params.margin_abs_m, params.margin_rel * pixel_surface)
    with np.errstate(invalid="ignore"):
        veiling = (pixel_surface - range_m.take(first) > params.second_return_margin_m) & (
            np.abs(behind64 - pixel_surface) < margin
        )
    veiled: npt.NDArray[np.intp] = first.take(indices(veiling))
    return veiled


def solid_foreground(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    foreground: npt.NDArray[np.bool_],
    params: PrelabelParams,
    shape: tuple[int, int] = (0, 0),
    dust_proof: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.bool_]:
    """Foreground points on a connected, smooth surface (a person, a cart): solid objects, not dust.

    Dust is speckle: the ranges of neighbouring dust returns disagree, since
    each return comes from anywhere in the plume along its beam. A point whose
    foreground neighbours (either echo, in the ``coherence_window``) agree
    within ``max(coherence_tol_abs_m, coherence_tol_rel * range)``, at least
    ``coherence_min_neighbours`` of them and at least ``coherence_min_share`` of
    those present, is a core point: a share, not a count, so a dark surface
    with two in three pixels dropped out still qualifies, while a dense plume
    (many neighbours, few agreeing) does not. Core points and the points
    agreeing with one are members; members within half a window of each other
    form a component, and components of at least ``min_component_points``
    points are solid. ``dust_proof`` points (a second return at the surface
    behind: semi-transparent) are never members. ``shape`` is the sensor's
    (rings, columns): columns wrap around at its width.

    The occlusion and ridge rules of :func:`coherent_components` are left out
    here (the moving sensor's range image uses this): they are the static
    sensor's, tuned where each pixel looks at the same surface.
    """
    return components_at(frame, range_m, indices(foreground), params, shape, dust_proof, static_rules=False).solid


def _no_positions() -> npt.NDArray[np.intp]:
    return np.zeros(0, dtype=np.intp)


@dataclass(frozen=True, slots=True)
class Components:
    """The spatial-coherence cue's components: their members among the returns it looked at.

    Members are positions in ``returns`` (ascending, as the frame's indices
    there are): the later cues read them as index lists, the masks over the
    frame are built only when asked for.
    """

    n_points: int  # of the frame
    returns: Returns | None = None  # the returns looked at (None: too few to look at)
    member_at: npt.NDArray[np.intp] = field(default_factory=_no_positions)  # of components of a solid or small size
    member_solid: npt.NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))  # per member
    member_component: npt.NDArray[np.intp] = field(default_factory=_no_positions)  # per member, from 1

    @classmethod
    def none(cls, n_points: int, returns: Returns | None = None) -> Components:
        """No components (of the ``returns`` looked at, if any)."""
        return cls(n_points, returns)

    @property
    def solid_at(self) -> npt.NDArray[np.intp]:
        """Positions of the members of components of at least ``min_component_points``."""
        return take_where(self.member_at, self.member_solid)

    @property
    def small_at(self) -> npt.NDArray[np.intp]:
        """Positions of the members of smaller ones, of at least ``small_component_points``."""
        return take_where(self.member_at, ~self.member_solid)

    def frame_index(self, at: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
        """The frame's indices of the returns at positions ``at`` (ascending)."""
        return _no_positions() if self.returns is None else self.returns.index.take(at)

    @property
    def solid(self) -> npt.NDArray[np.bool_]:
        """Per point of the frame: a member of a solid component."""
        solid = np.zeros(self.n_points, dtype=bool)
        solid[self.frame_index(self.solid_at)] = True
        return solid

    @property
    def small(self) -> npt.NDArray[np.bool_]:
        """Per point of the frame: a member of a small component."""
        small = np.zeros(self.n_points, dtype=bool)
        small[self.frame_index(self.small_at)] = True
        return small


def coherent_components(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    foreground: npt.NDArray[np.bool_],
    params: PrelabelParams,
    shape: tuple[int, int] = (0, 0),
    dust_proof: npt.NDArray[np.bool_] | None = None,
) -> Components:
    """The components of :func:`solid_foreground`, the small ones too (the persistent-component cue)."""
    return components_at(frame, range_m, indices(foreground), params, shape, dust_proof)


def components_at(
    frame: Frame,
    range_m: npt.NDArray[np.float64],
    foreground: npt.NDArray[np.intp],
    params: PrelabelParams,
    shape: tuple[int, int] = (0, 0),
    dust_proof: npt.NDArray[np.bool_] | None = None,
    *,
    static_rules: bool = True,
) -> Components:
    """:func:`coherent_components` of the ``foreground`` returns given by their indices (ascending).

    ``static_rules=False`` leaves the occlusion and ridge rules out whatever
    ``params`` say (:func:`solid_foreground`; no copy of the parameters per sweep).
    """
    points = frame.points
    echo, ring = points["echo"].take(foreground), points["ring"].take(foreground)  # usually a small share of the frame
    usable = (echo < 2) & (ring != UNKNOWN_INDEX)
    chosen = foreground
    if not usable.all():  # usually all are: nothing to filter
        at = indices(usable)
        chosen, echo, ring = foreground.take(at), echo.take(at), ring.take(at)
    smallest = min(params.min_component_points, params.small_component_points)
    if len(chosen) < smallest:
        return Components.none(frame.n_points)
    returns = Returns.of(frame, chosen, range_m, params.reflectivity, (ring, echo))
    ring, column = returns.ring, returns.column
    rings, columns = max(shape[0], int(ring.max()) + 1), max(shape[1], int(column.max()) + 1)
    pairs = _NeighbourPairs(returns, params, (rings, columns))
    agreeing, present = pairs.counts()
    eligible = np.ones(len(ring), dtype=bool) if dust_proof is None else ~dust_proof.take(returns.index)
    core = eligible & (agreeing >= params.coherence_min_neighbours)
    smooth = agreeing >= params.coherence_min_share * present
    behind = returns.echo == 1  # seen through whatever returned first in its pixel
    if static_rules and params.occlusion and not smooth[core & behind].all():
        at = pairs.second_at
        smooth[at] |= agreeing.take(at) >= params.occlusion_share * (present.take(at) - pairs.in_front())
    core &= smooth
    member = core | (eligible & pairs.agree_with(core))
    if static_rules and params.ridge:
        member |= _ridge_members(returns, params, (rings, columns), pairs.indexed) & eligible
    ring_half, column_half = params.coherence_window
    member_ring, member_column = ring[member], column[member]
    if len(member_ring) == 0:
        return Components.none(frame.n_points, returns)
    link = ((ring_half + 1) // 2, (column_half + 1) // 2)  # half of the window links members
    lowest = max(int(member_ring.min()) - link[0], 0)  # rows beyond the members' stay empty
    highest = min(int(member_ring.max()) + link[0] + 1, rings)
    left, right = int(member_column.min()) - link[1], int(member_column.max()) + link[1] + 1
    if left < 0 or right > columns:  # linked around the wrap: the whole width
        left, right = 0, columns
    linked = dilated(member_ring - lowest, member_column - left, link, (highest - lowest, right - left))
    components, count = ndimage.label(linked, structure=np.ones((3, 3), dtype=bool))  # raster order: as uncropped
    member_component = components[member_ring - lowest, member_column - left]
    sizes = np.bincount(member_component, minlength=count + 1)
    sizes[0] = 0
    member_size = sizes[member_component]
    kept = indices(member_size >= smallest)  # of a solid or small component
    member_at = indices(member).take(kept)
    solid = member_size.take(kept) >= params.min_component_points
    return Components(frame.n_points, returns, member_at, solid, member_component.take(kept))


@dataclass(frozen=True, slots=True)
class Returns:
    """The returns the coherence cue looks at, their columns gathered once for its pair and ridge searches."""

    index: npt.NDArray[np.intp]  # in the frame
    ring: npt.NDArray[np.intp]
    column: npt.NDArray[np.intp]
    echo: npt.NDArray[np.intp]
    range_m: npt.NDArray[np.float32]
    log_reflectivity: npt.NDArray[np.float32]  # empty without the reflectivity cue

    @classmethod
    def of(
        cls,
        frame: Frame,
        index: npt.NDArray[np.intp],
        range_m: npt.NDArray[np.float64],
        reflectivity: bool,
        gathered: tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint8]] | None = None,
    ) -> Returns:
        """The returns at ``index`` of ``frame`` (``reflectivity``: with their log-reflectivity).

        ``gathered``: their rings and echoes, if taken from the frame already.
        """
        points = frame.points
        ring, echo = (points["ring"].take(index), points["echo"].take(index)) if gathered is None else gathered
        ring, column, echo = ring.astype(np.intp), points["column"].take(index).astype(np.intp), echo.astype(np.intp)
        log_reflectivity = np.zeros(0, dtype=np.float32)
        if reflectivity:
            log_reflectivity = np.log(np.maximum(points["reflectivity"].take(index), 1).astype(np.float32))
        return cls(index, ring, column, echo, range_m.take(index).astype(np.float32), log_reflectivity)


def _ridge_members(
    returns: Returns, params: PrelabelParams, shape: tuple[int, int], indexed: IndexImage | None = None
) -> npt.NDArray[np.bool_]:
    """Of the ``returns``, those on a straight run along their ring (with their nearest neighbours there).

    A thin object seen lengthwise (the breaker's boom: one ring high) changes
    range from column to column by more than the tolerance, but steadily: a
    point whose nearest neighbours along the ring (same echo, within
    ``ridge_gap`` columns on each side) predict its range by linear
    interpolation, within the coherence tolerance, and agree in reflectivity,
    is on a ridge; three dust returns in a row rarely line up. ``indexed``: the
    returns' index image of the pair search, used when its columns are padded
    by at least the gap.
    """
    ring, column, echo = returns.ring, returns.column, returns.echo
    gap = params.ridge_gap
    if indexed is None or indexed.pad[1] < gap:
        indexed = IndexImage.of(ring, column, echo, (0, gap), shape)
    steps = np.arange(1, gap + 1)
    found = indexed.image.take(np.concatenate((-steps, steps))[:, np.newaxis] + indexed.pixel)  # (offset, point)
    hit = found >= 0  # -1: none
    on_ridge = indices(np.logical_and(hit[:gap].any(axis=0), hit[gap:].any(axis=0)))
    found = found.take(on_ridge, axis=1)
    sides = []
    for side in (found[:gap], found[gap:]):  # each side's rows ordered by step, from the nearest
        nearest, distance = side[0], np.ones(len(on_ridge), dtype=np.intp)
        for step in range(2, gap + 1):  # the nearest wins: a farther one only where none is nearer
            missing = nearest < 0
            nearest = np.where(missing, side[step - 1], nearest)
            distance[missing] = step
        sides.append((nearest.astype(np.intp), distance))
    (left, left_distance), (right, right_distance) = sides
    point_range = returns.range_m
    weight = left_distance / (left_distance + right_distance)
    left_range, right_range, own_range = point_range.take(left), point_range.take(right), point_range.take(on_ridge)
    predicted = left_range + (right_range - left_range) * weight.astype(np.float32)
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * own_range)
    steep = np.abs(right_range - left_range) >= tolerance  # flat runs: the range rule's
    straight = steep & (np.abs(own_range - predicted) < tolerance)
    if params.reflectivity:
        log_reflectivity = returns.log_reflectivity
        own = log_reflectivity[on_ridge]
        straight &= np.abs(log_reflectivity[left] - own) < params.reflectivity_tol
        straight &= np.abs(log_reflectivity[right] - own) < params.reflectivity_tol
    lined = np.zeros(len(ring), dtype=bool)
    lined[on_ridge[straight]] = True
    run = straight & (lined[left] | lined[right])  # four or more in a row
    member = np.zeros(len(ring), dtype=bool)
    member[on_ridge[run]] = True
    member[left[run]] = True
    member[right[run]] = True
    return member


class _NeighbourPairs:
    """Pairs of foreground returns within each other's ``coherence_window``: those close in range, and which agree.

    Each unordered pair is looked at once: every return looks through half the
    window's offsets at its own echo (the other half is the same pairs seen
    from their other end), second returns also through the whole window at
    the first echo, in images of both echoes padded by the window (rings:
    nothing beyond; columns: wrapped around), so one gather per look gives the
    neighbours' ranges as an (offset, return) block. Most pairs differ by more
    than the tolerance of their farther end (the tolerance grows with range)
    and agree for neither end: only the others are listed. The range
    difference is symmetric; the tolerance is the point's own, so each pair
    agrees in either direction. A solid surface returns at about one
    reflectivity (a dark coat, a hi-vis vest); dust returns vary with how much
    of the beam the particles fill, so two dust returns that agree in range by
    chance mostly differ in it (sources without reflectivity: all zero, all
    agree).
    """

    def __init__(self, returns: Returns, params: PrelabelParams, shape: tuple[int, int]) -> None:
        self.n_points = len(returns.echo)
        self.returns, self.window, self.shape = returns, params.coherence_window, shape
        ring, column, echo, point_range = returns.ring, returns.column, returns.echo, returns.range_m
        planes = 2 if echo.any() else 1
        self.indexed = indexed = IndexImage.of(ring, column, echo, self.window, shape, planes)
        self.unique = bool((indexed.image.take(indexed.pixel) == np.arange(self.n_points)).all())
        if self.unique:  # each return holds its pixel
            where = (echo, ring, column, self.window, shape)
            self.range_image = padded_image(point_range, *where, np.nan, planes, indexed.pixel)
        else:  # two share a pixel and echo: the range of the one the index image holds
            self.range_image = np.append(point_range, np.float32(np.nan)).take(indexed.image)
        self.tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
        self.second_at = indices(echo == 1)  # usually few
        half, whole = self.offsets()
        self.looks = [(half[:, np.newaxis] + indexed.pixel, np.arange(self.n_points))]  # (offset, point) pixels
        if len(self.second_at):  # their first-echo neighbours, in the first echo's plane
            self.looks.append(
                ((whole - self.plane())[:, np.newaxis] + indexed.pixel.take(self.second_at), self.second_at)
            )
        close = [self._close(look, params) for look in self.looks]
        first, second, difference = (np.concatenate(found) for found in zip(*close, strict=True))
        first_agrees, second_agrees = difference < self.tolerance.take(first), difference < self.tolerance.take(second)
        if params.reflectivity:
            log_reflectivity = returns.log_reflectivity
            alike = np.abs(log_reflectivity.take(first) - log_reflectivity.take(second)) < params.reflectivity_tol
            first_agrees, second_agrees = first_agrees & alike, second_agrees & alike
        # (point, neighbour) of each pair that agrees for that end, listed once for counts and agree_with
        agreeing = indices(first_agrees), indices(second_agrees)
        self.agreeing = (
            (first.take(agreeing[0]), second.take(agreeing[0])),
            (second.take(agreeing[1]), first.take(agreeing[1])),
        )

    def _close(
        self, look: tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]], params: PrelabelParams
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.float32]]:
        """The pairs of a look within the tolerance of their farther end: (looking, found) points and range difference.

        ``look`` holds the (offset, point) pixels looked at and the points looking.
        """
        at, looking = look
        own_range = self.returns.range_m.take(looking)
        neighbour_range = self.range_image.take(at)  # NaN: none
        bound = np.maximum(neighbour_range, own_range)  # the farther end's tolerance
        np.multiply(bound, params.coherence_tol_rel, out=bound)
        np.maximum(bound, params.coherence_tol_abs_m, out=bound)
        difference = np.subtract(neighbour_range, own_range, out=neighbour_range)
        np.abs(difference, out=difference)
        close = indices((difference < bound).ravel())  # NaN: never
        point = close - close // len(looking) * len(looking)
        found = self.indexed.image.take(at.ravel().take(close)).astype(np.intp)
        return looking.take(point), found, difference.ravel().take(close)

    def plane(self) -> int:
        """Pixels of one echo's padded image."""
        (ring_half, column_half), (rings, columns) = self.window, self.shape
        return (rings + 2 * ring_half) * (columns + 2 * column_half)

    def offsets(self) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """Flat offsets of the window's later half (after its pixel in (ring, column) order) and all but its pixel."""
        (ring_half, column_half), columns = self.window, self.shape[1]
        window = np.arange(-ring_half, ring_half + 1)[:, np.newaxis] * (columns + 2 * column_half) + np.arange(
            -column_half, column_half + 1
        )
        offsets = window.ravel()
        centre = len(offsets) // 2
        return offsets[centre + 1 :], np.concatenate((offsets[:centre], offsets[centre + 1 :]))

    def counts(self) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
        """Per point: neighbours that agree with it, and neighbours present."""
        size = self.n_points
        (first_end, _), (second_end, _) = self.agreeing
        agreeing = np.bincount(first_end, minlength=size) + np.bincount(second_end, minlength=size)
        return agreeing, self._present() if self.unique else self._present_by_pairs()

    def _present(self) -> npt.NDArray[np.intp]:
        """Per point: the returns in other pixels of its window, both echoes (each return holds its pixel).

        Each pair is then counted at both ends, as the looks find it: a box
        sum of the index image's occupancy, columns then rings.
        """
        (ring_half, column_half), (rings, columns) = self.window, self.shape
        occupied = (self.indexed.image >= 0).reshape(-1, rings + 2 * ring_half, columns + 2 * column_half)
        both = occupied.sum(axis=0, dtype=np.uint8) if len(occupied) > 1 else occupied[0].view(np.uint8)
        most = np.min_scalar_type(2 * (2 * ring_half + 1) * (2 * column_half + 1))  # a window's count fits
        across = both[:, :columns].astype(most)  # integers: exact
        for d_column in range(1, 2 * column_half + 1):
            across += both[:, d_column : d_column + columns]
        box = across[:rings].copy()
        for d_ring in range(1, 2 * ring_half + 1):
            box += across[d_ring : d_ring + rings]
        returns = self.returns
        own = both.ravel().take(self.indexed.pixel - returns.echo * self.plane())  # its pixel, both echoes
        present: npt.NDArray[np.intp] = box.ravel().take(returns.ring * columns + returns.column).astype(np.intp)
        present -= own
        return present

    def _present_by_pairs(self) -> npt.NDArray[np.intp]:
        """Per point: the pairs it is in, as the looks find them (two returns share a pixel and echo)."""
        present = np.zeros(self.n_points, dtype=np.intp)
        for at, looking in self.looks:
            found = self.indexed.image.take(at)
            hit = found >= 0
            present[looking] += hit.view(np.uint8).sum(axis=0, dtype=np.intp)
            present += np.bincount(found.ravel().take(indices(hit.ravel())), minlength=self.n_points)
        return present

    def in_front(self) -> npt.NDArray[np.intp]:
        """Per second return (``second_at``): neighbours nearer than it by more than its tolerance.

        Dust in front of a surface hides it. The pairs as the looks find them:
        a second return looks at the first echo and at the later half of its
        own, where a nearer one counts; the second returns whose later half it
        is in look at it, where one not farther counts.
        """
        behind = self.second_at
        if len(behind) == 0:
            return np.zeros(0, dtype=np.intp)
        point_range, tolerance = self.returns.range_m.take(behind), self.tolerance.take(behind)
        half, _ = self.offsets()
        own_look = half[:, np.newaxis] + self.indexed.pixel.take(behind)
        front = np.zeros(len(behind), dtype=np.intp)
        for at in (self.looks[1][0], own_look):
            neighbour_range = self.range_image.take(at)  # NaN: never nearer
            nearer = (neighbour_range < point_range) & ~(np.abs(neighbour_range - point_range) < tolerance)
            front += nearer.view(np.uint8).sum(axis=0, dtype=np.intp)
        found = self.indexed.image.take(own_look).ravel()  # second returns (their echo's plane)
        hit = indices(found >= 0)
        seen, looking = found.take(hit).astype(np.intp), behind.take(hit % len(behind))
        seen_range, looking_range = self.returns.range_m.take(seen), self.returns.range_m.take(looking)
        counted = (looking_range <= seen_range) & ~(np.abs(looking_range - seen_range) < self.tolerance.take(seen))
        rank = np.zeros(self.n_points, dtype=np.intp)  # a second return's place in ``second_at``
        rank[behind] = np.arange(len(behind))
        front += np.bincount(rank.take(take_where(seen, counted)), minlength=len(behind))
        return front

    def agree_with(self, chosen: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
        """Per point: whether a neighbour among ``chosen`` agrees with it."""
        result = np.zeros(self.n_points, dtype=bool)
        for point, neighbour in self.agreeing:
            result[take_where(point, chosen.take(neighbour))] = True
        return result
