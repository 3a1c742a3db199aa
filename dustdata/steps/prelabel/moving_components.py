"""The moving solid-object cue's 3-D neighbourhoods of one sweep's candidates: linked pairs, components, seed shares.

Both the components (links up to ``component_link_m``) and the seed shares
(within ``seed_radius_m``) are made of the pairs of candidates closer than a
radius. One ``query_pairs`` at the larger radius gives both: the pairs within
the smaller are picked from it by distance (:func:`pairs_within`), the same
pairs as the k-d tree's own search at that radius.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import numpy.typing as npt
    from scipy.spatial import cKDTree

#: Squared distances this close to a squared radius, relative to it, are left to the k-d tree's own search.
_BAND_RELATIVE = 1e-6
#: And this close relative to the squared extent of the points (the k-d tree's bounds are sums of such squares).
_BAND_EXTENT = 1e-12


def pairs_within(
    tree: cKDTree, axes: npt.NDArray[np.float64], first_m: float, second_m: float
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """``tree.query_pairs`` at ``first_m`` and at ``second_m`` (rows of two points), from one search at the larger.

    ``axes``: the tree's points axis by axis (3, n). The pairs within the
    smaller radius ``r`` are those of the larger search with a squared
    distance (summed as the tree sums it) at most ``r * r``. The tree decides
    some pairs on bounds of whole boxes instead, sums of squares updated as it
    descends: their rounding (far below ``_BAND_EXTENT`` times the points'
    squared extent) can only decide a pair whose squared distance is that
    close to ``r * r``. Where any pair is within that band (or within
    ``_BAND_RELATIVE`` of it), the tree searches the smaller radius itself: so
    the pairs are always the tree's own. The rows come in another order than
    the tree's own search gives (components and shares do not depend on it).
    """
    near_m, far_m = sorted((first_m, second_m))
    far = tree.query_pairs(far_m, output_type="ndarray")
    limit = near_m * near_m
    extent = np.subtract(tree.maxes, tree.mins) if tree.n else np.zeros(3)
    band = _BAND_RELATIVE * limit + _BAND_EXTENT * float(extent @ extent)
    if near_m == far_m:
        near = far
    elif limit + 2.0 * band >= far_m * far_m:  # the larger search's own boundary is as near: no subset to trust
        near = tree.query_pairs(near_m, output_type="ndarray")
    else:
        squared = _squared_distances(axes, far)
        inside = np.flatnonzero(squared <= limit + band)
        if np.any(squared.take(inside) >= limit - band):
            near = tree.query_pairs(near_m, output_type="ndarray")
        else:
            near = far.take(inside, axis=0)  # a gather: several times faster than a boolean mask of rows
    return (near, far) if first_m <= second_m else (far, near)


def _squared_distances(axes: npt.NDArray[np.float64], pairs: npt.NDArray[np.intp]) -> npt.NDArray[np.float64]:
    """Squared distance of each pair, summed x, y, z as the k-d tree sums it (from 0: ``0 + a`` is ``a``)."""
    first, second = np.ascontiguousarray(pairs.T)  # contiguous indices gather faster
    squared = np.zeros(len(pairs))
    for row in axes:
        step = row.take(first)
        step -= row.take(second)
        step *= step
        squared += step
    return squared


def components(count: int, pairs: npt.NDArray[np.intp]) -> npt.NDArray[np.int32]:
    """Connected-component id of each of ``count`` points linked by ``pairs``.

    Numbered by their lowest point, as ``scipy.sparse.csgraph`` numbers them.
    """
    root = lowest_linked(count, pairs)
    number = np.cumsum(root == np.arange(count)) - 1  # the roots in order
    labels: npt.NDArray[np.int32] = number.astype(np.int32).take(root)
    return labels


def lowest_linked(count: int, pairs: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
    """Per point, the lowest point it is linked to through ``pairs`` (rows of two points).

    Union-find in whole-array passes: each root with a link to a lower root
    hooks onto the lowest of them, then every pointer jumps to its root, until
    no link joins two roots. A point's pointer only falls, so no cycle forms.
    A sweep's few hundred candidates take a handful of rounds: cheaper than
    building the sparse graph ``csgraph`` wants.
    """
    parent = np.arange(count, dtype=np.intp)
    first, second = pairs[:, 0], pairs[:, 1]
    while True:
        left, right = parent.take(first), parent.take(second)
        apart = np.flatnonzero(left != right)
        if len(apart) == 0:
            return parent
        left, right = left.take(apart), right.take(apart)
        np.minimum.at(parent, np.maximum(left, right), np.minimum(left, right))
        while True:
            jumped = parent.take(parent)
            if np.array_equal(jumped, parent):
                break
            parent = jumped


def neighbourhood_share(
    count: int, pairs: npt.NDArray[np.intp], seeds: npt.NDArray[np.bool_]
) -> npt.NDArray[np.float64]:
    """Per point, the share of ``seeds`` among itself and the points ``pairs`` link it to.

    A sparse, fragmented object (a dark-clad walker) is mostly seeds around
    each of its points; a seed that happens to be in a dense plume is one of many.
    """
    if not seeds.any():
        return np.zeros(count)
    counted = np.ones(count) + np.bincount(pairs.ravel(), minlength=count)
    seeded = seeds.astype(np.float64)
    seeded += np.bincount(pairs[:, 0], weights=seeds[pairs[:, 1]], minlength=count)
    seeded += np.bincount(pairs[:, 1], weights=seeds[pairs[:, 0]], minlength=count)
    share: npt.NDArray[np.float64] = seeded / counted
    return share
