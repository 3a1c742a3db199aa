"""The moving pre-label's table look-ups against the binary search they replace, on random input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from test_prelabel_moving import cloud

from dustdata.frame import UNKNOWN_INDEX, Frame
from dustdata.steps.prelabel import LocalSurfaces, MovingReference, PrelabelParams
from dustdata.steps.prelabel.moving import _ray_voxels, to_world, world_axes
from dustdata.steps.prelabel.moving_components import components, lowest_linked
from dustdata.steps.prelabel.moving_cues import _NEAREST_FIRST_STEPS, _neighbourhood_sums, vertical_surfaces
from dustdata.steps.prelabel.voxels import (
    KEY_BITS,
    CellIndex,
    axes_cells,
    axis_cells,
    find_keys,
    key_axes,
    neighbour_keys,
    pack_axes,
    pack_cells,
    sorted_unique,
    voxel_cells,
    voxel_keys,
)

FIELD = (1 << KEY_BITS) - 1


def random_keys(rng: np.random.Generator, count: int, *, spread: int = 6) -> np.ndarray:
    """Sorted unique keys of a random blob of cells ``spread`` cells across, somewhere in the key range."""
    cells = rng.integers(-spread, spread + 1, size=(count, 3)) + rng.integers(0, FIELD, size=3)
    return np.unique(pack_cells(np.clip(cells, 0, FIELD)))


def assert_finds_as_searched(keys: np.ndarray, index: CellIndex, cells: np.ndarray) -> np.ndarray:
    """``index.find(cells)`` is the search's; where found."""
    slot, found = index.find(cells.T)  # the look-up takes cells axis by axis
    expected_slot, expected = find_keys(keys, pack_cells(cells))
    assert np.array_equal(found, expected)
    assert np.array_equal(slot[found], expected_slot[found])
    assert ((slot >= 0) & (slot < max(len(keys), 1))).all()
    return found


@pytest.mark.parametrize("seed", range(12))
def test_cell_index_finds_what_the_search_finds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    keys = random_keys(rng, int(rng.integers(1, 400)), spread=int(rng.integers(1, 12)))
    if seed % 3 == 0:  # a few keys at the key range's edges: too scattered for the grid, searched
        edges = rng.choice([0, 1, FIELD - 1, FIELD], size=(8, 3))
        keys = np.union1d(keys, pack_cells(edges))
    index = CellIndex.build(keys)
    assert (index.bases is None) == (seed % 3 == 0)
    near = key_axes(keys[rng.integers(0, len(keys), 3000)]).T + rng.integers(-2, 3, size=(3000, 3))
    found = assert_finds_as_searched(keys, index, np.clip(near, 0, FIELD))
    assert found.any()
    assert not found.all()
    anywhere = np.concatenate([pack_cells(near), rng.integers(-(1 << 62), 1 << 62, size=500)])
    assert_finds_as_searched(keys, index, key_axes(anywhere).T)  # x outside the field as well


def test_cell_index_of_no_keys_finds_nothing() -> None:
    index = CellIndex.build(np.zeros(0, dtype=np.int64))
    slot, found = index.find(np.array([[0, 0, 0], [5, 5, 5]]).T)
    assert not found.any()
    assert (slot == 0).all()


def test_wrapped_neighbour_keys_unpack_to_cells_their_search_finds() -> None:
    rng = np.random.default_rng(7)
    corner = np.unique(pack_cells(rng.integers(FIELD - 6, FIELD + 1, size=(300, 3))))  # at the key range's corner
    spread = np.union1d(random_keys(rng, 300), pack_cells(np.array([[5, FIELD, FIELD], [5, 0, 0], [6, 0, 0]])))
    for keys, dense in ((corner, True), (spread, False)):
        index = CellIndex.build(keys)
        assert (index.bases is not None) == dense
        shifted = (keys[:, np.newaxis] + _NEAREST_FIRST_STEPS).ravel()  # they wrap at the edges
        assert np.array_equal(pack_cells(key_axes(shifted).T), shifted)
        assert assert_finds_as_searched(keys, index, key_axes(shifted).T).any()
        slot, found = index.find_packed(shifted)  # the keys as they are, unpacked once
        expected_slot, expected = find_keys(keys, shifted)
        assert np.array_equal(found, expected)
        assert np.array_equal(slot[found], expected_slot[found])


def test_voxel_keys_pack_voxel_cells() -> None:
    xyz = np.random.default_rng(2).normal(scale=1e5, size=(1000, 3))
    cells = voxel_cells(xyz, 0.15)
    assert np.array_equal(cells, np.clip(np.floor(xyz / 0.15).astype(np.int64) + (1 << (KEY_BITS - 1)), 0, FIELD))
    assert np.array_equal(key_axes(voxel_keys(xyz, 0.15)), cells.T)
    assert np.array_equal(axes_cells(np.ascontiguousarray(xyz.T), 0.15), cells.T)
    assert np.array_equal(pack_axes(cells.T), voxel_keys(xyz, 0.15))


def searched_distance(surfaces: LocalSurfaces, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`LocalSurfaces.distance` the straightforward way: a search per point and per cell around."""
    keys = voxel_keys(world, surfaces.cell_m)
    slot, hit = find_keys(surfaces.keys, keys)
    for row in np.flatnonzero(~hit):
        for step in _NEAREST_FIRST_STEPS:
            around, there = find_keys(surfaces.keys, keys[row : row + 1] + step)
            if there[0]:
                slot[row], hit[row] = around[0], True
                break
    normals = surfaces.normals[slot].astype(np.float64)
    along = np.abs(np.einsum("ij,ij->i", world, normals) - surfaces.offsets[slot])
    thickness = surfaces.thickness_m[slot].astype(np.float64)
    along[~hit] = np.nan
    thickness[~hit] = np.nan
    return along, thickness


def test_local_surfaces_distance_matches_a_search_per_point() -> None:
    rng = np.random.default_rng(5)
    map_points = rng.uniform(-2.0, 2.0, (3000, 3)) * [1.0, 1.0, 0.1]
    surfaces = LocalSurfaces.build(map_points, 0.15)
    world = rng.uniform(-2.6, 2.6, (4000, 3)) * [1.0, 1.0, 0.3]
    along, thickness = surfaces.distance(world.T)
    expected_along, expected_thickness = searched_distance(surfaces, world)
    assert np.array_equal(along, expected_along, equal_nan=True)
    assert np.array_equal(thickness, expected_thickness, equal_nan=True)
    assert np.isnan(along).any()
    assert np.isfinite(along).any()


@pytest.mark.parametrize("delta", [1, 3])
def test_support_and_observed_match_a_search(delta: int) -> None:
    rng = np.random.default_rng(delta)
    params = PrelabelParams(delta=delta)
    reference = MovingReference.build([cloud(rng.uniform(-3.0, 3.0, (5000, 3)) * [1.0, 1.0, 0.2])], params)
    world = rng.uniform(-4.0, 4.0, (6000, 3)) * [1.0, 1.0, 0.3]
    distance = reference.support_distance(world.T, delta, 1.5 * params.zeta_m)
    expected, _ = reference.tree.query(world, k=delta, distance_upper_bound=1.5 * params.zeta_m)
    expected = expected if delta == 1 else expected[:, -1]
    cells = reference.cells
    slot, in_cell = find_keys(cells.keys, voxel_keys(world, cells.side_m))
    in_cell &= cells.counts[slot] >= delta
    expected[in_cell] = np.linalg.norm(world[in_cell] - cells.centroids[:, slot[in_cell]].T, axis=1)
    assert np.array_equal(distance, expected)
    assert in_cell.any()
    assert (~in_cell & np.isfinite(expected)).any()
    _, observed = find_keys(reference.observed_keys, voxel_keys(world, reference.observed_voxel_m))
    assert np.array_equal(reference.observed(world.T), observed)
    assert observed.any()
    assert not observed.all()


@pytest.mark.parametrize("count", [0, 1, 2, 5000])
def test_sorted_unique_is_numpys_unique(count: int) -> None:
    keys = np.random.default_rng(count).integers(-50, 50, count) << 40
    assert np.array_equal(sorted_unique(keys), np.unique(keys))
    assert sorted_unique(keys).dtype == keys.dtype


@pytest.mark.parametrize("seed", range(6))
def test_components_number_as_a_graph_of_every_link_does(seed: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform(0.0, 3.0, (int(rng.integers(300, 1500)), 3))
    tree = cKDTree(points)
    pairs = np.array(sorted(tree.query_pairs(0.2)), dtype=np.intp).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points)))
    expected = connected_components(graph, directed=False)[1]
    component = components(len(points), tree.query_pairs(0.2, output_type="ndarray"))
    assert np.array_equal(component, expected)
    assert 1 < component.max() + 1 < len(points)  # merged, not all one


@pytest.mark.parametrize("edge", [False, True])
def test_neighbourhood_sums_add_what_a_search_per_offset_finds(edge: bool) -> None:
    rng = np.random.default_rng(11 + edge)
    keys = random_keys(rng, 400, spread=5)
    if edge:  # cells at the key range's corner: their neighbour keys wrap, and the index is searched
        corner = np.unique(pack_cells(rng.integers(FIELD - 3, FIELD + 1, size=(60, 3))))
        keys = np.union1d(keys, np.union1d(corner, pack_cells(np.zeros((1, 3), dtype=np.int64))))
    moments = rng.normal(size=(len(keys), 10))
    expected = np.zeros_like(moments)
    for offset in itertools.product((-1, 0, 1), (-1, 0, 1), (-1, 0, 1)):  # the order the rows are summed in
        slot, hit = find_keys(keys, neighbour_keys(keys, offset))
        expected[hit] += moments[slot[hit]]
    summed = _neighbourhood_sums(keys, moments)
    assert np.array_equal(summed, expected)  # bit for bit
    assert (summed != moments).any()
    assert (CellIndex.build(keys).bases is None) == edge


def counted_vertical(frame: Frame, candidates: np.ndarray, reach: int, tol_m: float, least: int) -> np.ndarray:
    """:func:`vertical_surfaces` the straightforward way: a count over the candidates per candidate."""
    points = frame.points
    known = candidates & (points["ring"] != UNKNOWN_INDEX) & (points["column"] != UNKNOWN_INDEX)
    chosen = np.flatnonzero(known)
    horizontal = np.hypot(points["x"], points["y"]).astype(np.float32)
    pixel = {}  # the last candidate of a pixel holds it, as in an image
    for row in chosen:
        pixel[(min(int(points["echo"][row]), 1), int(points["ring"][row]), int(points["column"][row]))] = row
    result = np.zeros(len(candidates), dtype=bool)
    for row in chosen:
        ring, column = int(points["ring"][row]), int(points["column"][row])
        agreeing = 0
        for echo, d_ring, d_column in itertools.product((0, 1), range(-reach, reach + 1), (-1, 0, 1)):
            other = pixel.get((echo, ring + d_ring, column + d_column))  # no wrap: column 0 has no left
            if d_ring and other is not None and abs(horizontal[other] - horizontal[row]) < np.float32(tol_m):
                agreeing += 1
        result[row] = agreeing >= least
    return result


@pytest.mark.parametrize("reach", [0, 1, 2, 30])
def test_vertical_surfaces_count_what_a_look_at_each_pixel_counts(reach: int) -> None:
    rng = np.random.default_rng(reach)
    count = 3000
    ring = rng.integers(0, 24, count)
    column = rng.integers(0, 40, count)
    ring[:40] = UNKNOWN_INDEX  # no pixel: never on a surface
    column[40:80] = UNKNOWN_INDEX
    upright = rng.uniform(2.0, 2.2, count)  # a wall 2 m away (radius), the rest scattered
    radius = np.where(rng.random(count) < 0.5, upright, rng.uniform(1.0, 8.0, count))
    angle = rng.uniform(0.0, 2.0 * np.pi, count)
    xyz = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-1.0, 1.0, count)], axis=1)
    frame = cloud(xyz, ring=ring, column=column, echo=rng.integers(0, 3, count))
    candidates = rng.random(count) < 0.7
    params = PrelabelParams(vertical_rings=reach)
    found = vertical_surfaces(frame, candidates, params)
    expected = counted_vertical(frame, candidates, reach, params.vertical_tol_m, params.vertical_min_agreeing)
    assert np.array_equal(found, expected)
    assert found.any() == (reach > 0)
    assert not found[~candidates].any()


@pytest.mark.parametrize("seed", range(4))
def test_lowest_linked_joins_shuffled_chains_and_leaves_loners(seed: int) -> None:
    rng = np.random.default_rng(seed)
    order = rng.permutation(600)
    chains = [order[:250], order[250:500]]  # two long paths through shuffled points, then 100 alone
    pairs = np.concatenate([np.stack([chain[:-1], chain[1:]], axis=1) for chain in chains])
    pairs = np.sort(pairs[rng.permutation(len(pairs))], axis=1)  # query_pairs' rows: lower point first
    root = lowest_linked(600, pairs)
    for chain in chains:
        assert (root[chain] == chain.min()).all()
    assert np.array_equal(root[order[500:]], order[500:])
    assert np.array_equal(lowest_linked(5, np.zeros((0, 2), dtype=np.intp)), np.arange(5))


def test_axis_cells_are_a_column_of_voxel_cells() -> None:
    xyz = np.random.default_rng(3).normal(scale=1e5, size=(1000, 3))  # some beyond the key range: clipped
    cells = voxel_cells(xyz, 0.5)
    for axis in range(3):
        assert np.array_equal(axis_cells(xyz[:, axis].copy(), 0.5), cells[:, axis])


def test_ray_voxels_are_the_voxels_of_the_samples_along_each_ray() -> None:
    rng = np.random.default_rng(4)
    origin = np.array([1.3, -2.2, 0.7])
    ends = origin + rng.normal(scale=8.0, size=(300, 3))
    ends[:3] = origin  # rays of no length: the origin's voxel
    voxel_m = 0.5
    offsets = ends - origin
    lengths = np.linalg.norm(offsets, axis=1)
    samples = [
        origin
        + offsets[row]
        * np.minimum(np.arange(int(lengths[row] // voxel_m) + 1) * voxel_m / max(lengths[row], 1e-9), 1.0)[
            :, np.newaxis
        ]
        for row in range(len(ends))
    ]
    expected = voxel_keys(np.concatenate(samples), voxel_m)
    assert np.array_equal(_ray_voxels(ends.T, origin, voxel_m), expected)  # the ends axis by axis
    assert len(np.unique(expected)) > len(ends)
    assert len(_ray_voxels(ends[:0].T, origin, voxel_m)) == 0


def test_world_axes_are_the_pose_transform_axis_by_axis() -> None:
    rng = np.random.default_rng(8)
    sweep = cloud(rng.normal(scale=20.0, size=(500, 3)))
    cos, sin = np.cos(0.7), np.sin(0.7)
    pose = np.array([[cos, -sin, 0.0, 3.5], [sin, cos, 0.0, -1.25], [0.0, 0.0, 1.0, 0.4], [0.0, 0.0, 0.0, 1.0]])
    frame = Frame("r", 0, 0, 0, 1, sweep.points, pose=pose)
    axes = world_axes(frame)
    sensor = np.stack([sweep.points[axis].astype(np.float64) for axis in "xyz"])
    assert axes.shape == (3, 500)
    assert axes.flags.c_contiguous  # each axis one contiguous row
    assert np.allclose(axes, pose[:3, :3] @ sensor + pose[:3, 3:], rtol=0.0, atol=1e-9)
    assert np.array_equal(to_world(frame), axes.T)  # the rows, the same bits
    assert to_world(frame).flags.c_contiguous
