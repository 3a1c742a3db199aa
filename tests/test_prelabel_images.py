"""The static cues' image helpers and shortcuts against brute force: pairs, dilation, images, own surface, reference."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dustdata.frame import (
    LABEL_DUST,
    LABEL_NONDUST,
    LABEL_UNLABELED,
    SOURCE_NONE,
    SOURCE_PRELABEL,
    UNKNOWN_INDEX,
    Frame,
    make_points,
)
from dustdata.steps.prelabel import Cue, PrelabelParams, StaticReference
from dustdata.steps.prelabel.params import low_confidence_label, with_labels
from dustdata.steps.prelabel.pixel_images import dilated, padded_pixel
from dustdata.steps.prelabel.static import _order_statistic, _range_image, _range_test, _unexplained, _union
from dustdata.steps.prelabel.static_attached import Window
from dustdata.steps.prelabel.static_cues import (
    Returns,
    _NeighbourPairs,
    _ridge_members,
    coherent_components,
    solid_foreground,
    veiling_at,
)
from dustdata.steps.prelabel.static_sweeps import SolidImage, _steady_counts


def scatter(rng: np.random.Generator, shape: tuple[int, int], fill: float, second_share: float) -> np.ndarray:
    """(ring, column, echo) of returns at a ``fill`` share of the pixels, second echoes at ``second_share`` of those."""
    ring, column = np.nonzero(rng.uniform(size=shape) < fill)
    firsts = np.stack([ring, column, np.zeros_like(ring)], axis=1)
    second = rng.uniform(size=len(ring)) < second_share
    seconds = np.stack([ring[second], column[second], np.ones(int(second.sum()), dtype=ring.dtype)], axis=1)
    return np.concatenate([firsts, seconds]).astype(np.intp)


def circular(offset: np.ndarray, columns: int) -> np.ndarray:
    """Distance between columns on a ring of ``columns``."""
    wrapped = np.abs(offset) % columns
    return np.minimum(wrapped, columns - wrapped)


def pairs_by_brute_force(points: dict[str, np.ndarray], window: tuple[int, int], shape: tuple[int, int]) -> list:
    """The pair search return by return and offset by offset: (looking, found) as its looks find them.

    Every return looks at the later half of the window (in (ring, column)
    order) at its own echo, second returns also at the whole window at the
    first echo; a pixel two returns share holds the later one.
    """
    ring, column, echo = (points[name].astype(int) for name in ("ring", "column", "echo"))
    held = {key: point for point, key in enumerate(zip(echo.tolist(), ring.tolist(), column.tolist(), strict=True))}
    offsets = [
        (d_ring, d_column)
        for d_ring in range(-window[0], window[0] + 1)
        for d_column in range(-window[1], window[1] + 1)
    ]
    centre = len(offsets) // 2
    later, others = offsets[centre + 1 :], offsets[:centre] + offsets[centre + 1 :]
    pairs = []
    for point in range(len(ring)):
        looks = [(echo[point], offset) for offset in later] + [(0, offset) for offset in others] * int(echo[point] == 1)
        for plane, (d_ring, d_column) in looks:
            if 0 <= ring[point] + d_ring < shape[0]:
                found = held.get((plane, ring[point] + d_ring, (column[point] + d_column) % shape[1]))
                if found is not None:
                    pairs.append((point, found))
    return pairs


@pytest.mark.parametrize(("second_share", "shared"), [(0.0, 0), (0.3, 0), (0.3, 25)])
def test_the_neighbour_counts_are_those_over_every_pair_the_search_finds(second_share: float, shared: int) -> None:
    rng = np.random.default_rng(3)
    shape = (12, 64)
    returns_at = scatter(rng, shape, 0.6, second_share)
    returns_at = np.concatenate([returns_at, returns_at[rng.choice(len(returns_at), shared)]])  # pixels shared
    ring, column, echo = returns_at.T
    n_points = len(ring)
    range_mm = np.rint(rng.choice([4.0, 4.05, 6.0], n_points) * 1000 + rng.integers(-90, 90, n_points))
    reflectivity = rng.choice([10, 12, 40], n_points)
    points = make_points(n_points, ring=ring, column=column, echo=echo, range_mm=range_mm, reflectivity=reflectivity)
    params = PrelabelParams()
    returns = Returns.of(Frame("r", 0, 0, 0, 1, points), np.arange(n_points), range_mm / 1000.0, params.reflectivity)
    pairs = _NeighbourPairs(returns, params, shape)
    point_range, log_reflectivity = returns.range_m, returns.log_reflectivity
    tolerance = np.maximum(params.coherence_tol_abs_m, params.coherence_tol_rel * point_range)
    agreeing, present, front = (np.zeros(n_points, dtype=np.intp) for _ in range(3))
    found = pairs_by_brute_force(points, params.coherence_window, shape)
    for first, second in found:
        gap = np.abs(point_range[first] - point_range[second])
        alike = np.abs(log_reflectivity[first] - log_reflectivity[second]) < params.reflectivity_tol
        present[[first, second]] += 1
        agreeing[first] += bool(gap < tolerance[first] and alike)
        agreeing[second] += bool(gap < tolerance[second] and alike)
        second_nearer = point_range[second] < point_range[first]
        front[first] += bool(second_nearer and not gap < tolerance[first])
        front[second] += bool(not second_nearer and not gap < tolerance[second])
    found_agreeing, found_present = pairs.counts()
    assert np.array_equal(found_agreeing, agreeing)
    assert np.array_equal(found_present, present)
    assert np.array_equal(pairs.second_at, np.flatnonzero(echo == 1))
    assert np.array_equal(pairs.in_front(), front[echo == 1])
    assert pairs.unique == (shared == 0)
    assert len(found) > 5 * n_points
    assert 0 < agreeing.sum() < 2 * len(found)
    assert front[echo == 1].sum() > 10 or second_share == 0


@pytest.mark.parametrize(("half", "columns"), [((1, 2), 16), ((2, 3), 40), ((1, 5), 4)])
def test_dilation_marks_the_pixels_within_half_a_window_columns_wrapping_around(
    half: tuple[int, int], columns: int
) -> None:
    rng = np.random.default_rng(5)
    rings = 7
    marked = np.nonzero(rng.uniform(size=(rings, columns)) < 0.08)
    result = dilated(marked[0].astype(np.intp), marked[1].astype(np.intp), half, (rings, columns))
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    expected = np.zeros((rings, columns), dtype=bool)
    for mark_ring, mark_column in zip(*marked, strict=True):
        expected |= (np.abs(ring - mark_ring) <= half[0]) & (circular(column - mark_column, columns) <= half[1])
    assert np.array_equal(result, expected)
    assert result.sum() > len(marked[0]) > 0


def test_the_ridge_search_finds_the_same_runs_in_the_pair_search_image_as_in_its_own() -> None:
    rng = np.random.default_rng(7)
    rings, columns = 6, 48
    ring = np.repeat(np.arange(rings), columns)
    column = np.tile(np.arange(columns), rings)
    keep = rng.uniform(size=len(ring)) < 0.7  # a boom seen lengthwise: range changing steadily along each ring
    range_m = (4.0 + 0.25 * column + 3.0 * ring)[keep] + rng.normal(0.0, 0.005, int(keep.sum()))
    points = make_points(
        int(keep.sum()),
        ring=ring[keep],
        column=column[keep],
        range_mm=np.rint(range_m * 1000),
        reflectivity=np.full(int(keep.sum()), 40),
    )
    frame = Frame("r", 0, 0, 0, 1, points)
    params = PrelabelParams()
    returns = Returns.of(frame, np.arange(frame.n_points), points["range_mm"] / 1000.0, params.reflectivity)
    indexed = _NeighbourPairs(returns, params, (rings, columns)).indexed
    shared = _ridge_members(returns, params, (rings, columns), indexed)
    own = _ridge_members(returns, params, (rings, columns))
    assert np.array_equal(shared, own)
    assert shared.sum() > len(shared) // 2
    wide = replace(params, ridge_gap=params.coherence_window[1] + 1)  # wider than the pair image's pad: its own
    assert np.array_equal(
        _ridge_members(returns, wide, (rings, columns), indexed), _ridge_members(returns, wide, (rings, columns))
    )


def own_surface_brute_force(
    reference: StaticReference, params: PrelabelParams, range_m: np.ndarray, cell: np.ndarray, candidates: np.ndarray
) -> np.ndarray:
    """The own-surface test point by point: in front of its own surface, explained by no neighbour's own surface."""
    rings, columns = reference.shape
    own = reference.pixel_surface_m.astype(np.float64)
    found = []
    for point in np.flatnonzero(candidates):
        column, ring = divmod(int(cell[point]), rings)  # cells are column-major
        surface = own[ring, column]
        if not (
            reference.hiding[ring, column]
            and surface - range_m[point] > max(params.margin_abs_m, params.margin_rel * surface)
        ):
            continue
        near = own[
            np.clip(np.arange(ring - 1, ring + 2), 0, rings - 1)[:, None],
            np.arange(column - 1, column + 2)[None, :] % columns,
        ]
        margin = np.maximum(params.margin_abs_m, params.margin_rel * near)
        if not (np.abs(near - range_m[point]) <= margin).any():
            found.append(point)
    return np.array(found, dtype=np.intp)


def test_the_own_surface_bound_keeps_every_return_the_exact_test_finds() -> None:
    rng = np.random.default_rng(11)
    rings, columns = 8, 40
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    depth = np.where(column % 10 < 5, 3.0, 9.0) + 0.4 * ring  # depth edges and a sloping floor: hiding pixels
    wall = make_points(
        rings * columns, ring=ring.ravel(), column=column.ravel(), range_mm=np.rint(depth.ravel() * 1000)
    )
    params = PrelabelParams()
    reference = StaticReference.build([Frame("r", 0, 0, 0, 1, wall)] * 3, params)
    assert reference.hiding.any()
    n_points = 4000
    at = rng.integers(0, rings * columns, n_points)
    surface = reference.pixel_surface_m.ravel()[at]
    boundary = surface - np.maximum(params.margin_abs_m, params.margin_rel * surface)  # in front beyond it
    range_mm = np.rint(boundary * 1000) + rng.integers(-6, 7, n_points)  # a few millimetres either side
    points = make_points(n_points, ring=at // columns, column=at % columns, range_mm=range_mm)
    frame = Frame("r", 0, 0, 0, 1, points)
    range_m, cell, seen, *_ = _range_test(frame, reference, replace(params, surface_match=False))
    label = np.where(rng.uniform(size=n_points) < 0.8, LABEL_NONDUST, LABEL_DUST).astype(np.uint8)
    found = _unexplained(reference, params, range_m, cell, (points["range_mm"], label, seen))
    expected = own_surface_brute_force(reference, params, range_m, cell, seen & (label == LABEL_NONDUST))
    assert np.array_equal(found, expected)
    assert len(expected) > 20


def assert_same_image(found: SolidImage, expected: SolidImage) -> None:
    for name in ("range_m", "log_reflectivity", "near"):
        assert np.array_equal(getattr(found, name), getattr(expected, name), equal_nan=True), name
        assert getattr(found, name).dtype == getattr(expected, name).dtype
    assert (found.pad, found.shape) == (expected.pad, expected.shape)


@pytest.mark.parametrize("reflectivity", [True, False])
def test_the_persistence_images_from_the_coherence_returns_are_those_from_the_frame(reflectivity: bool) -> None:
    rng = np.random.default_rng(13)
    rings, columns = 10, 60
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    patch = (column < 12) | ((column > 30) & (column < 34) & (ring < 3))  # a large and a small smooth surface
    range_m = np.where(patch, 4.0 + 0.01 * column, rng.uniform(2.0, 12.0, ring.shape))  # speckle elsewhere
    keep = patch | (rng.uniform(size=ring.shape) < 0.5)
    second = keep & (rng.uniform(size=ring.shape) < 0.2)
    n_first, n_second = int(keep.sum()), int(second.sum())
    points = make_points(
        n_first + n_second + 2,
        ring=np.concatenate([ring[keep], ring[second], [rings + 1, 2]]),  # one ring beyond the sensor's
        column=np.concatenate([column[keep], column[second], [3, 5]]),
        echo=np.concatenate([np.zeros(n_first), np.ones(n_second), [0, 2]]),  # and a third echo
        range_mm=np.rint(np.concatenate([range_m[keep], range_m[second] + 1.0, [4.0, 4.0]]) * 1000),
        reflectivity=rng.integers(30, 40, n_first + n_second + 2),
    )
    frame = Frame("r", 0, 0, 0, 1, points)
    params = PrelabelParams(reflectivity=reflectivity, small_component_points=2)
    foreground = np.ones(frame.n_points, dtype=bool)
    components = coherent_components(frame, points["range_mm"] / 1000.0, foreground, params, (rings, columns))
    assert components.returns is not None
    assert components.solid.sum() > 50
    assert components.small.sum() > 0
    shape = (rings, columns)
    kinds = [
        (components.solid_at, components.solid, True),
        (components.member_at, components.solid | components.small, True),
        (None, foreground, False),
    ]
    for chosen, mask, with_near in kinds:
        assert_same_image(
            SolidImage.of_returns(components.returns, chosen, shape, params, with_near),
            SolidImage.at(frame, np.flatnonzero(mask), shape, params, with_near),
        )


def test_the_union_of_index_lists_is_numpys_unique() -> None:
    rng = np.random.default_rng(19)
    for sizes in [(0, 0), (1, 0), (5, 7, 3), (300, 300, 40)]:
        lists = [np.sort(rng.choice(1000, size, replace=False)).astype(np.intp) for size in sizes]
        union = _union(lists)
        assert np.array_equal(union, np.unique(np.concatenate(lists)))
        assert union.dtype == np.intp


def test_the_order_statistic_is_the_picked_rank_of_each_pixels_sorted_returns() -> None:
    rng = np.random.default_rng(29)
    for n_samples, rings, columns in [(1, 3, 4), (7, 5, 9), (40, 6, 50)]:
        samples = rng.integers(1, 0x10000, (n_samples, rings, columns)).astype(np.uint16)
        samples[rng.uniform(size=samples.shape) < 0.4] = 0  # no return
        samples[0, 0, :2] = (0xFFFF, 1)  # the extremes
        samples[:, 1, 0] = 0  # a pixel that never returned
        pick = rng.integers(0, n_samples, (rings, columns)).astype(np.intp)
        ordered = np.sort(np.where(samples == 0, 0x10000, samples.astype(np.int64)), axis=0)  # no return last
        expected = np.take_along_axis(ordered, pick[np.newaxis], axis=0)[0] % 0x10000
        found = _order_statistic(samples, pick)
        assert np.array_equal(found, expected)
        assert found.dtype == np.uint16


def test_the_range_image_holds_the_first_two_echoes_in_centimetres() -> None:
    rng = np.random.default_rng(31)
    rings, columns = 6, 20
    pixels = rng.choice(3 * rings * columns, 200, replace=False)  # (echo, ring, column) once each
    echo, ring, column = np.unravel_index(pixels, (3, rings, columns))
    ring[:5], column[5:10] = UNKNOWN_INDEX, UNKNOWN_INDEX  # returns without a pixel
    range_mm = rng.integers(0, 800_000, len(pixels))  # none, and beyond the largest centimetre value
    range_mm[10:20] = 0
    ties = [5, 15, 25, 12_345, 654_335, 655_335, 655_345, 2**24 - 5, 2**24 + 5, 2**32 - 1]  # half-way: to even
    range_mm[20 : 20 + len(ties)] = ties
    points = make_points(len(pixels), ring=ring, column=column, echo=echo, range_mm=range_mm)
    image = _range_image(Frame("r", 0, 0, 0, 1, points))
    kept = (ring != UNKNOWN_INDEX) & (column != UNKNOWN_INDEX) & (echo < 2) & (range_mm > 0)
    expected = np.zeros((2, int(ring[kept].max()) + 1, int(column[kept].max()) + 1), dtype=np.uint16)
    for point in np.flatnonzero(kept):
        expected[echo[point], ring[point], column[point]] = min(max(round(range_mm[point] / 10.0), 1), 65534)
    assert np.array_equal(image, expected)
    assert image.dtype == np.uint16
    assert (image == 65534).any()


@pytest.mark.parametrize("unknown", ["ring", "column", "echo", "range_mm"])
def test_the_range_image_leaves_out_a_single_return_without_a_pixel_or_range(unknown: str) -> None:
    rng = np.random.default_rng(41)
    rings, columns = 4, 10
    ring, column = np.divmod(np.arange(rings * columns), columns)
    range_mm = rng.integers(1000, 9000, rings * columns)
    known = make_points(len(ring), ring=ring, column=column, echo=np.zeros_like(ring), range_mm=range_mm)
    extra = {"ring": 1, "column": 2, "echo": 0, "range_mm": 5000} | {
        unknown: {"ring": UNKNOWN_INDEX, "column": UNKNOWN_INDEX, "echo": 2, "range_mm": 0}[unknown]
    }
    extra_echo = extra["echo"] if unknown == "echo" else 1  # a second echo in a known pixel otherwise
    points = make_points(
        len(ring) + 1,
        ring=np.append(ring, extra["ring"]),
        column=np.append(column, extra["column"]),
        echo=np.append(np.zeros_like(ring), extra_echo),
        range_mm=np.append(range_mm, extra["range_mm"]),
    )
    image = _range_image(Frame("r", 0, 0, 0, 1, points))
    assert np.array_equal(image, _range_image(Frame("r", 0, 0, 0, 1, known)))
    assert image.shape == (2, rings, columns)


def test_the_range_test_reads_each_point_by_its_cell_as_the_row_major_image() -> None:
    rng = np.random.default_rng(37)
    rings, columns = 8, 30
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    returned = rng.uniform(size=ring.shape) < 0.7  # pixels that never return: unseen
    returned[0, 0] = True  # the cell points without one read
    wall = make_points(
        int(returned.sum()), ring=ring[returned], column=column[returned], range_mm=5000 + 10 * column[returned]
    )
    params = replace(PrelabelParams(), neighbourhood=(0, 0), surface_match=False)
    reference = StaticReference.build([Frame("r", 0, 0, 0, 1, wall)] * 3, params)
    assert not np.isfinite(reference.surface_m).all()
    n_points = 3000
    point_ring = rng.integers(0, rings + 2, n_points)  # some beyond the reference's rings
    point_column = rng.integers(0, columns, n_points)
    point_ring[:20] = UNKNOWN_INDEX
    range_mm = rng.integers(4000, 6000, n_points)
    points = make_points(n_points, ring=point_ring, column=point_column, range_mm=range_mm)
    range_m, cell, seen, label, score, cue = _range_test(Frame("r", 0, 0, 0, 1, points), reference, params)
    known = point_ring < rings
    assert np.array_equal(cell, np.where(known, point_column * rings + point_ring, 0))
    for point in range(n_points):  # the test point by point, on the row-major image
        surface = float(reference.surface_m[point_ring[point], point_column[point]]) if known[point] else np.nan
        margin = max(params.margin_abs_m, params.margin_rel * surface)
        expected_label, expected_score, expected_cue = LABEL_UNLABELED, 0.5, Cue.NONE
        if not known[point]:
            pass
        elif not np.isfinite(surface):
            expected_label, expected_score, expected_cue = (
                low_confidence_label(params.unseen_score),
                params.unseen_score,
                Cue.UNSEEN,
            )
        else:
            deficit = surface - range_m[point]
            expected_score = min(max(deficit / (2.0 * margin), 0.0), 1.0)
            expected_label = LABEL_DUST if deficit > margin else LABEL_NONDUST
            expected_cue = Cue.SURFACE
        assert (label[point], score[point], cue[point]) == (expected_label, expected_score, expected_cue), point
        assert seen[point] == np.isfinite(surface)
    assert label.dtype == np.uint8
    assert (label == LABEL_DUST).sum() > 100
    assert (label == LABEL_NONDUST).sum() > 100
    assert (cue == Cue.UNSEEN).sum() > 100
    assert (cue == Cue.NONE).sum() > 100


def test_the_attached_windows_cell_tables_are_each_cells_padded_and_row_major_pixel() -> None:
    rings, columns, half = 5, 12, (2, 3)
    window = Window(half, (rings, columns))
    column, ring = np.divmod(np.arange(rings * columns), rings)
    assert np.array_equal(window.padded, padded_pixel(np.zeros_like(ring), ring, column, half, (rings, columns)))
    assert np.array_equal(window.row_major, ring * columns + column)


def test_the_veiling_returns_are_the_first_returns_before_a_second_at_their_pixels_surface() -> None:
    rng = np.random.default_rng(41)
    rings, columns = 6, 40
    surface = rng.uniform(3.0, 8.0, (rings, columns)).astype(np.float32)
    surface[rng.uniform(size=surface.shape) < 0.1] = np.nan  # pixels without a surface of their own
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    ring, column = ring.ravel(), column.ravel()
    second = rng.uniform(size=len(ring)) < 0.5
    third = second & (rng.uniform(size=len(ring)) < 0.2)
    at = np.concatenate([np.arange(len(ring)), np.flatnonzero(second), np.flatnonzero(third)])
    echo = np.concatenate([np.zeros(len(ring)), np.ones(int(second.sum())), np.full(int(third.sum()), 2)])
    order = rng.permutation(len(at))  # any order of the frame's points
    at, echo = at[order], echo[order]
    pixel_surface = surface.ravel()[at].astype(np.float64)
    in_front = np.where(echo == 0, rng.choice([0.02, 0.3, 1.0], len(at)), rng.choice([0.0, 0.03, 0.5], len(at)))
    range_mm = np.rint(np.nan_to_num(pixel_surface - in_front, nan=5.0) * 1000)
    points = make_points(len(at), ring=ring[at], column=column[at], echo=echo, range_mm=range_mm)
    frame = Frame("r", 0, 0, 0, 1, points)
    range_m = points["range_mm"] / 1000.0
    candidates = rng.uniform(size=len(at)) < 0.7
    params = PrelabelParams()
    cell = column[at] * rings + ring[at]  # the static labeler's order
    found = veiling_at(frame, range_m, np.ascontiguousarray(surface.T).ravel(), params, candidates, cell)
    expected = []
    for point in np.flatnonzero(candidates & (echo == 0)):
        behind = np.flatnonzero(candidates & (echo == 1) & (at == at[point]))
        if len(behind) == 0:
            continue
        own = pixel_surface[point]
        margin = max(params.margin_abs_m, params.margin_rel * own)
        if (
            own - range_m[point] > params.second_return_margin_m
            and abs(float(np.float32(range_m[behind[-1]])) - own) < margin
        ):
            expected.append(point)
    assert np.array_equal(found, expected)
    assert len(expected) > 20
    row_major = veiling_at(frame, range_m, surface.ravel(), params, candidates, ring[at] * columns + column[at])
    assert np.array_equal(row_major, expected)  # any pixel order, the table in the same order


def brute_steady_counts(
    points: dict[str, np.ndarray], index: np.ndarray, history: list[SolidImage], params: PrelabelParams
) -> np.ndarray:
    """(agreeing now, present now, agreeing before, present before) per point of ``index``, pixel by pixel."""
    rings, columns = history[0].shape
    ring_pad, column_pad = history[0].pad
    width, plane = columns + 2 * column_pad, (rings + 2 * ring_pad) * (columns + 2 * column_pad)
    counts = np.zeros((len(index), 4), dtype=np.intp)
    for row, point in enumerate(index):
        ring, column, echo = (int(points[name][point]) for name in ("ring", "column", "echo"))
        point_range = np.float32(points["range_mm"][point] / 1000.0)
        tolerance = max(np.float32(params.coherence_tol_abs_m), np.float32(params.coherence_tol_rel) * point_range)
        log_reflectivity = np.log(np.float32(max(int(points["reflectivity"][point]), 1)))
        for sweep, image in enumerate(history):
            if len(image.range_m) == 0:
                continue
            for other_echo, d_ring, d_column in np.ndindex(2, 2 * ring_pad + 1, 2 * column_pad + 1):
                at_ring, at_column = ring + d_ring - ring_pad, (column + d_column - column_pad) % columns
                if (sweep == 0 and (at_ring, at_column) == (ring, column)) or not 0 <= at_ring < rings:
                    continue  # the point's own pixel this sweep; beyond the rings
                at = other_echo * plane + (at_ring + ring_pad) * width + at_column + column_pad
                neighbour = image.range_m[at]
                if np.isnan(neighbour) or (echo == 1 and neighbour < point_range - tolerance):
                    continue  # none; in front of a second return (the occlusion rule)
                alike = abs(image.log_reflectivity[at] - log_reflectivity) < params.reflectivity_tol
                counts[row, 2 * (sweep > 0)] += bool(abs(neighbour - point_range) < tolerance and alike)
                counts[row, 2 * (sweep > 0) + 1] += 1
    return counts


@pytest.mark.parametrize(
    ("window", "fill", "sample"),
    [((1, 2), 0.5, None), ((6, 12), 1.0, 12)],  # the default; a window of more returns than a byte counts
)
def test_the_steady_counts_are_those_of_each_window_pixel_by_pixel(
    window: tuple[int, int], fill: float, sample: int | None
) -> None:
    rng = np.random.default_rng(29)
    rings, columns = 16, 40
    params = PrelabelParams(persistence_window=window)
    shape = (rings, columns)
    frames = []
    for _ in range(4):  # a box at about 5 m over the sweeps, speckle elsewhere
        ring, column, echo = scatter(rng, shape, fill, 0.3 if sample is None else 1.0).T
        box = (ring < 8) & (column > 10) & (column < 20)
        range_m = np.where(box, 5.0 + rng.normal(0.0, 0.03, len(ring)), rng.uniform(2.0, 9.0, len(ring)))
        points = make_points(
            len(ring),
            ring=ring,
            column=column,
            echo=echo,
            range_mm=np.rint(range_m * 1000),
            reflectivity=rng.choice([20, 22, 60], len(ring)),
        )
        frames.append(points)
    images = [
        SolidImage.at(Frame("r", 0, 0, 0, 1, points), np.arange(len(points["ring"])), shape, params, False)
        for points in frames
    ]
    empty = SolidImage.at(Frame("r", 0, 0, 0, 1, frames[0]), np.zeros(0, np.intp), shape, params, False)
    history = [images[0], images[1], empty, *images[2:]]  # this sweep first; a sweep without foreground
    points = frames[0]
    frame = Frame("r", 0, 0, 0, 1, points)
    index = np.arange(len(points["ring"]), dtype=np.intp)
    if sample is not None:
        index = np.sort(rng.choice(index, sample, replace=False))
    found = np.stack(_steady_counts(frame, points["range_mm"] / 1000.0, index, history, params), axis=1)
    assert np.array_equal(found, brute_steady_counts(points, index, history, params))
    assert found[:, 0].sum() > 10
    assert found[:, 2].sum() > 20
    assert (found[:, 1] > found[:, 0]).any()
    assert (points["echo"].take(index) == 1).any()
    if sample is not None:
        assert found[:, 3].max() > 255


def test_with_labels_marks_the_labeled_points_as_pre_labeled_and_keeps_the_columns() -> None:
    label = np.array([LABEL_DUST, LABEL_UNLABELED, LABEL_NONDUST, LABEL_UNLABELED], dtype=np.uint8)
    score = np.array([0.9, 0.5, 0.1, 0.5], dtype=np.float32)
    cue = np.array([Cue.SURFACE, Cue.NONE, Cue.COHERENCE, Cue.NONE], dtype=np.uint8)
    frame = with_labels(Frame("r", 0, 0, 0, 1, make_points(4)), label, score, cue)
    assert frame.points["label_source"].tolist() == [SOURCE_PRELABEL, SOURCE_NONE, SOURCE_PRELABEL, SOURCE_NONE]
    assert frame.points["label_source"].dtype == np.uint8
    wide = with_labels(Frame("r", 0, 0, 0, 1, make_points(4)), label, score.astype(np.float64), cue.astype(np.intp))
    for name in ("prelabel_score", "prelabel_cue", "label_source"):
        assert np.array_equal(wide.points[name], frame.points[name])
        assert wide.points[name].dtype == frame.points[name].dtype


def test_solid_foreground_is_the_coherence_cue_without_its_occlusion_and_ridge_rules() -> None:
    rng = np.random.default_rng(31)
    rings, columns = 8, 48
    ring = np.repeat(np.arange(rings), columns)
    column = np.tile(np.arange(columns), rings)
    keep = rng.uniform(size=len(ring)) < 0.7
    boom = ring < 2  # one steady run per ring (the ridge rule's), speckle below
    range_m = np.where(boom, 4.0 + 0.25 * column + 3.0 * ring, rng.uniform(2.0, 9.0, len(ring)))[keep]
    second = keep & (ring >= 2) & (rng.uniform(size=len(ring)) < 0.4)  # a surface seen through the speckle
    n_first, n_second = int(keep.sum()), int(second.sum())
    points = make_points(
        n_first + n_second,
        ring=np.concatenate([ring[keep], ring[second]]),
        column=np.concatenate([column[keep], column[second]]),
        echo=np.concatenate([np.zeros(n_first), np.ones(n_second)]),
        range_mm=np.rint(np.concatenate([range_m, np.full(n_second, 9.5)]) * 1000),
        reflectivity=np.full(n_first + n_second, 40),
    )
    frame = Frame("r", 0, 0, 0, 1, points)
    params = PrelabelParams(small_component_points=2)
    range_mm, foreground = points["range_mm"] / 1000.0, np.ones(frame.n_points, dtype=bool)
    plain = coherent_components(
        frame, range_mm, foreground, replace(params, occlusion=False, ridge=False), (rings, columns)
    )
    found = solid_foreground(frame, range_mm, foreground, params, (rings, columns))
    assert np.array_equal(found, plain.solid)
    assert not np.array_equal(found, coherent_components(frame, range_mm, foreground, params, (rings, columns)).solid)
