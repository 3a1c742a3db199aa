"""The solid-object cue's pair searches: one search at the larger radius gives the k-d tree's own pairs at both."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dustdata.steps.prelabel.moving_components import neighbourhood_share, pairs_within


def own_pairs(tree: cKDTree, radius_m: float) -> set[tuple[int, int]]:
    """The tree's own ``query_pairs`` at ``radius_m``."""
    return {(int(first), int(second)) for first, second in tree.query_pairs(radius_m, output_type="ndarray")}


def as_set(pairs: np.ndarray) -> set[tuple[int, int]]:
    found = {(int(first), int(second)) for first, second in pairs}
    assert len(found) == len(pairs)  # no pair twice
    return found


@pytest.mark.parametrize("seed", range(5))
def test_both_radii_give_the_trees_own_pairs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 4.0, (int(rng.integers(200, 1500)), 3)) + rng.uniform(-500.0, 500.0, 3)
    points = np.round(points, 3)  # millimetres, as a sweep's ranges are: many pairs tie in distance
    tree = cKDTree(points)
    near, far = pairs_within(tree, np.ascontiguousarray(points.T), 0.3, 0.5)
    assert as_set(near) == own_pairs(tree, 0.3)
    assert np.array_equal(far, tree.query_pairs(0.5, output_type="ndarray"))  # the larger search itself
    assert 0 < len(near) < len(far)
    swapped = pairs_within(tree, np.ascontiguousarray(points.T), 0.5, 0.3)
    assert np.array_equal(swapped[0], far)
    assert np.array_equal(swapped[1], near)


def test_pairs_on_the_smaller_radius_are_the_trees_own() -> None:
    """A grid of step 0.25 m: many pairs exactly 0.25 and 0.5 m apart, where rounding decides."""
    steps = np.arange(6) * 0.25
    grid = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3) + 1000.1
    tree = cKDTree(grid)
    for near_m, far_m in ((0.25, 0.5), (0.5, 0.75), (0.25 * np.sqrt(2.0), 0.6)):
        near, far = pairs_within(tree, np.ascontiguousarray(grid.T), near_m, far_m)
        assert as_set(near) == own_pairs(tree, near_m)
        assert as_set(far) == own_pairs(tree, far_m)


def test_equal_and_close_radii_and_few_points() -> None:
    points = np.random.default_rng(7).uniform(0.0, 2.0, (300, 3))
    tree = cKDTree(points)
    axes = np.ascontiguousarray(points.T)
    near, far = pairs_within(tree, axes, 0.4, 0.4)
    assert as_set(near) == as_set(far) == own_pairs(tree, 0.4)
    near, far = pairs_within(tree, axes, 0.4, 0.4 + 1e-9)
    assert as_set(near) == own_pairs(tree, 0.4)
    assert as_set(far) == own_pairs(tree, 0.4 + 1e-9)
    for count in (0, 1):
        few = cKDTree(np.zeros((count, 3)))
        near, far = pairs_within(few, np.zeros((3, count)), 0.3, 0.5)
        assert near.shape == far.shape == (0, 2)


def test_share_counts_the_seeds_among_a_point_and_its_pairs() -> None:
    pairs = np.array([[0, 1], [0, 2], [2, 3]], dtype=np.intp)
    seeds = np.array([True, False, False, True, False])
    share = neighbourhood_share(5, pairs, seeds)
    assert np.array_equal(share, [1 / 3, 1 / 2, 2 / 3, 1 / 2, 0.0])  # 0: itself, 1 and 2; 4: alone, no seed
    assert np.array_equal(neighbourhood_share(5, pairs, np.zeros(5, dtype=bool)), np.zeros(5))
