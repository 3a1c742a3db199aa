"""The moving sensor's cues: local surface model, second return on the map, solid objects across sweeps."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from test_config import ISSUE_EXAMPLE, write

from dustdata.dataset.config import load_config
from dustdata.errors import ConfigError
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, UNKNOWN_INDEX, Frame, make_points
from dustdata.steps.prelabel import Cue, LocalSurfaces, MovingReference, PrelabelParams, SolidObjects, prelabel_moving
from dustdata.steps.prelabel.moving_cues import smallest_eigenvalue

PARAMS = PrelabelParams()
#: The sensor 1 m above a flat floor at z = -1 (x 1-10 m, y -3-3 m), sensor frame = world frame.
FLOOR_SPACING_M = 0.05


def cloud(xyz: np.ndarray, **columns: object) -> Frame:
    """A frame of ``xyz`` points seen from the origin (identity pose); ring/column unknown unless given."""
    count = len(xyz)
    values: dict[str, object] = {
        "ring": np.full(count, UNKNOWN_INDEX),
        "column": np.full(count, UNKNOWN_INDEX),
        **columns,
    }
    range_mm = np.rint(np.linalg.norm(xyz, axis=1) * 1000.0)
    points = make_points(count, x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], range_mm=range_mm, **values)  # type: ignore[arg-type]
    return Frame("r", 0, 0, 0, 1, points)


def floor_reference(params: PrelabelParams = PARAMS) -> MovingReference:
    x, y = np.meshgrid(np.arange(1.0, 10.0, FLOOR_SPACING_M), np.arange(-3.0, 3.0, FLOOR_SPACING_M))
    floor = np.stack([x.ravel(), y.ravel(), np.full(x.size, -1.0)], axis=1)
    return MovingReference.build([cloud(floor)], params)


def test_dust_hugging_the_floor_is_off_the_local_surface() -> None:
    reference = floor_reference()
    # 10 cm above the floor (a map point within zeta_m: supported) and 5 mm above it
    probe = cloud(np.array([[3.0, 0.0, -0.9], [3.02, 0.01, -0.995]]))
    labeled = prelabel_moving(probe, reference, PARAMS)
    assert labeled.points["label"].tolist() == [LABEL_DUST, LABEL_NONDUST]
    assert labeled.points["prelabel_cue"].tolist() == [Cue.SURFACE_MODEL, Cue.MAP_SUPPORT]
    without = prelabel_moving(
        probe, floor_reference(replace(PARAMS, surface_model=False)), replace(PARAMS, surface_model=False)
    )
    assert without.points["label"].tolist() == [LABEL_NONDUST, LABEL_NONDUST]


def test_local_surfaces_measure_along_the_normal_of_a_tilted_plane() -> None:
    u, v = np.meshgrid(np.arange(0.0, 2.0, 0.04), np.arange(0.0, 2.0, 0.04))
    normal = np.array([0.0, -0.6, 0.8])  # a slope: z rises 0.75 m per metre of y
    plane = np.stack([u.ravel(), v.ravel(), 0.75 * v.ravel()], axis=1)
    surfaces = LocalSurfaces.build(plane, 0.1)
    probe = plane[[400, 900]] + np.array([[0.0], [0.07]]) * normal
    along, thickness = surfaces.distance(probe.T)
    assert along == pytest.approx([0.0, 0.07], abs=2e-3)
    assert (thickness < 0.005).all()


def test_support_distance_skips_only_points_without_map_points_in_reach() -> None:
    reference = floor_reference()
    world = np.random.default_rng(4).uniform([0.0, -4.0, -1.6], [11.0, 4.0, 0.0], (4000, 3))
    bound = 1.5 * PARAMS.zeta_m
    with_cells = reference.support_distance(world.T, 2, bound)
    searched = replace(reference, near=None).support_distance(world.T, 2, bound)
    assert np.array_equal(with_cells, searched)
    assert np.isfinite(with_cells).any()
    assert np.isinf(with_cells).any()


def test_smallest_eigenvalue_in_closed_form_matches_numpy() -> None:
    matrices = np.random.default_rng(3).normal(size=(200, 3, 3))
    matrices = matrices @ matrices.transpose(0, 2, 1)
    matrices[0] = np.diag([2.0, 2.0, 2.0])  # repeated eigenvalue
    moments = np.stack([matrices[:, i, j] for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))], axis=1)
    assert smallest_eigenvalue(moments) == pytest.approx(np.linalg.eigvalsh(matrices)[:, 0], abs=1e-9)


def test_a_second_return_on_the_floor_behind_a_first_return_makes_it_dust() -> None:
    reference = floor_reference()
    first = np.array([3.0, 0.0, -0.965])  # 3.5 cm above the floor: inside the surface model's margin
    behind = first / 0.965  # the same beam, on at the floor (11 cm farther)
    pixel = {"ring": [5, 5], "column": [7, 7], "echo": [0, 1]}
    veiled = prelabel_moving(cloud(np.stack([first, behind]), **pixel), reference, PARAMS)
    assert veiled.points["label"].tolist() == [LABEL_DUST, LABEL_NONDUST]
    assert veiled.points["prelabel_cue"][0] == Cue.MAP_SECOND_RETURN
    alone = prelabel_moving(cloud(first[np.newaxis], ring=[5], column=[7], echo=[0]), reference, PARAMS)
    assert alone.points["label"].tolist() == [LABEL_NONDUST]
    switched_off = replace(PARAMS, map_second_return=False)
    assert prelabel_moving(cloud(np.stack([first, behind]), **pixel), reference, switched_off).points[
        "label"
    ].tolist() == [LABEL_NONDUST, LABEL_NONDUST]


def parked_and_dust_sweeps(count: int, seed: int) -> list[tuple[Frame, np.ndarray]]:
    """Sweeps of a parked dark wall (a third of its returns each sweep) and a flickering dust cloud."""
    rng = np.random.default_rng(seed)
    y, z = np.meshgrid(np.arange(-0.5, 0.5, 0.05), np.arange(-0.75, -0.45, 0.05))
    wall = np.stack([np.full(y.size, 4.0), y.ravel(), z.ravel()], axis=1)
    sweeps = []
    for _ in range(count):
        seen = wall[rng.uniform(size=len(wall)) < 1 / 3] + rng.normal(0.0, 0.004, (1, 3))
        dust = rng.uniform([2.0, 0.5, -0.75], [3.0, 1.5, -0.25], (150, 3))
        is_wall = np.concatenate([np.ones(len(seen), bool), np.zeros(len(dust), bool)])
        sweeps.append((cloud(np.concatenate([seen, dust])), is_wall))
    return sweeps


def label_sweeps(sweeps: list[tuple[Frame, np.ndarray]], params: PrelabelParams) -> list[Frame]:
    reference = floor_reference(params)
    solid = SolidObjects(params)
    return [prelabel_moving(frame, reference, params, solid) for frame, _ in sweeps]


def test_a_parked_object_persists_across_sweeps_and_dust_does_not() -> None:
    sweeps = parked_and_dust_sweeps(8, seed=5)
    labeled = label_sweeps(sweeps, PARAMS)
    first_label = labeled[0].points["label"]
    assert (first_label[sweeps[0][1]] == LABEL_DUST).all()  # one sweep: no history yet
    for frame, (_, is_wall) in list(zip(labeled, sweeps, strict=True))[3:]:
        label, cue = frame.points["label"], frame.points["prelabel_cue"]
        assert np.mean(label[is_wall] == LABEL_NONDUST) >= 0.9
        assert (cue[is_wall & (label == LABEL_NONDUST)] == Cue.PERSISTENT_SURFACE).all()
        assert np.mean(label[~is_wall] == LABEL_DUST) >= 0.95
    off = label_sweeps(sweeps, replace(PARAMS, map_solid=False))
    assert all(
        (frame.points["label"][is_wall] == LABEL_DUST).all() for frame, (_, is_wall) in zip(off, sweeps, strict=True)
    )


def test_solid_objects_are_deterministic_in_frame_order() -> None:
    sweeps = parked_and_dust_sweeps(6, seed=9)
    first, again = label_sweeps(sweeps, PARAMS), label_sweeps(sweeps, PARAMS)
    for one, other in zip(first, again, strict=True):
        for name in ("label", "prelabel_score", "prelabel_cue"):
            assert np.array_equal(one.points[name], other.points[name])


def test_an_opaque_component_is_solid_and_a_veiling_one_is_dust() -> None:
    rng = np.random.default_rng(2)
    opaque = rng.uniform([3.0, -1.2, -0.7], [3.3, -0.9, -0.4], (20, 3))
    plume = rng.uniform([3.0, 0.9, -0.7], [3.3, 1.2, -0.4], (20, 3))
    behind = plume[:5] / -plume[:5, 2:3]  # the floor behind five dust returns (second returns)
    xyz = np.concatenate([opaque, plume, behind])
    ring = np.concatenate([np.arange(40) % 16, np.arange(20, 25) % 16])
    column = np.concatenate([np.arange(40) // 16 * 3, np.arange(20, 25) // 16 * 3])
    echo = np.concatenate([np.zeros(40, int), np.ones(5, int)])
    frame = cloud(xyz, ring=ring, column=column, echo=echo)
    params = replace(PARAMS, persistence_frames=0, map_coherence=False)
    labeled = prelabel_moving(frame, floor_reference(params), params, SolidObjects(params))
    label, cue = labeled.points["label"], labeled.points["prelabel_cue"]
    assert (label[:20] == LABEL_NONDUST).all()
    assert (cue[:20] == Cue.OPAQUE).all()
    assert (label[20:40] == LABEL_DUST).all()
    single_return = cloud(xyz[:40], ring=ring[:40], column=column[:40], echo=echo[:40])
    # a sweep without any second return says nothing about transparency
    unjudged = prelabel_moving(single_return, floor_reference(params), params, SolidObjects(params))
    assert (unjudged.points["label"][:40] == LABEL_DUST).all()


def veiled_walker_and_deep_plume() -> Frame:
    """A walker seen through dust, a pixel pair with its second return just behind, a plume echoing twice."""
    rng = np.random.default_rng(3)
    walker = rng.uniform([5.0, -0.2, -0.85], [5.05, 0.2, -0.6], (6, 3))  # a few returns of a dark-clad walker
    dust = walker * 0.6  # dust on the same beams, 2 m in front
    near = walker[:2] * 0.61  # second returns only 5 cm behind their first: a dust cloud's depth
    beam = np.array([1.0, 0.3, -0.1]) / np.linalg.norm([1.0, 0.3, -0.1])
    plume_front = np.outer([3.0, 3.1, 2.9, 3.05, 2.95, 3.0], beam) + rng.normal(0.0, 0.01, (6, 3))
    plume_deep = np.outer([3.6, 4.4, 5.2, 4.0, 4.8, 3.9], beam)  # deeper dust echoes, scattered in depth
    xyz = np.concatenate([dust, walker, dust[:2], near, plume_front, plume_deep])
    ring = np.concatenate([[0, 1, 2] * 2, [0, 1, 2] * 2, [8, 9], [8, 9], [12, 13, 14] * 2, [12, 13, 14] * 2])
    column = np.concatenate([[4, 4, 4, 5, 5, 5] * 2, [4, 4], [4, 4], [4, 4, 4, 5, 5, 5] * 2])
    echo = np.concatenate([np.zeros(6, int), np.ones(6, int), [0, 0], [1, 1], np.zeros(6, int), np.ones(6, int)])
    return cloud(xyz, ring=ring, column=column, echo=echo)


def test_a_second_return_behind_dust_and_off_the_map_is_a_solid_surface() -> None:
    frame = veiled_walker_and_deep_plume()
    params = replace(PARAMS, persistence_frames=0, map_coherence=False, opaque_min_points=0)
    labeled = prelabel_moving(frame, floor_reference(params), params, SolidObjects(params))
    label, cue = labeled.points["label"], labeled.points["prelabel_cue"]
    assert (label[:6] == LABEL_DUST).all()
    assert (label[6:12] == LABEL_NONDUST).all()
    assert (cue[6:12] == Cue.BEHIND_VEIL).all()
    assert (label[12:16] == LABEL_DUST).all()  # closer behind than behind_veil_gap_m
    assert (label[16:] == LABEL_DUST).all()  # a dense plume's second echoes: no surface around them
    off = replace(params, map_behind_veil=False)
    unseen = prelabel_moving(frame, floor_reference(off), off, SolidObjects(off))
    assert (unseen.points["label"] == LABEL_DUST).all()
    # without asking for a surface around the return behind, the plume's deeper echoes turn solid
    alone = replace(params, behind_veil_min_agreeing=0)
    trusting = prelabel_moving(frame, floor_reference(alone), alone, SolidObjects(alone)).points
    assert (trusting["prelabel_cue"][22:] == Cue.BEHIND_VEIL).all()


def test_moving_cue_parameters_are_validated(tmp_path: Path) -> None:
    old = "prelabel = { delta = 3 }"
    assert old in ISSUE_EXAMPLE
    changed = "prelabel = { delta = 3, surface_model = false, persistence_frames = 4 }"
    config = load_config(write(tmp_path, ISSUE_EXAMPLE.replace(old, changed, 1)))
    assert config.recordings[1].params.prelabel.surface_model is False
    assert config.recordings[1].params.prelabel.persistence_frames == 4
    bad = write(tmp_path, ISSUE_EXAMPLE.replace(old, "prelabel = { persistence_frames = -1 }", 1))
    with pytest.raises(ConfigError, match=r"recordings\[1\]\.prelabel\.persistence_frames"):
        load_config(bad)


def test_an_empty_sweep_between_sweeps_is_labeled_and_kept_in_order() -> None:
    reference, solid = floor_reference(), SolidObjects(PARAMS)
    lone = cloud(np.array([[3.0, 0.0, -0.5]]))
    assert prelabel_moving(cloud(np.zeros((0, 3))), reference, PARAMS, solid).n_points == 0
    assert prelabel_moving(lone, reference, PARAMS, solid).points["label"].tolist() == [LABEL_DUST]
    assert prelabel_moving(cloud(np.zeros((0, 3))), reference, PARAMS, solid).n_points == 0
    assert len(solid.history) == 3


def test_the_persistence_screen_keeps_every_thin_neighbourhood() -> None:
    """Screened by its nearest neighbours, persistence equals the thickness of all 24 nearest, computed directly."""
    rng = np.random.default_rng(3)
    thin_m = 0.02
    params = replace(PrelabelParams(), persistence_thickness_m=thin_m)
    # a floor (thin), a slab near the limit and a plume (thick): every outcome of the screen occurs
    floor = np.column_stack([rng.uniform(0, 2, 3000), rng.uniform(0, 2, 3000), rng.normal(0, 0.005, 3000)])
    slab = np.column_stack([rng.uniform(3, 5, 3000), rng.uniform(0, 2, 3000), rng.normal(0, 0.03, 3000)])
    plume = rng.uniform((6, 0, 0), (8, 2, 2), (3000, 3))
    sweeps = [np.concatenate([floor, slab, plume])[part::3] for part in range(3)]
    solid = SolidObjects(params)
    solid.history.extend(sweeps[:2])
    persistent, _ = solid._persistent(sweeps[2])
    pool = np.concatenate(sweeps)
    distance, neighbours = cKDTree(pool).query(sweeps[2], k=24, distance_upper_bound=params.persistence_radius_m)
    assert np.isfinite(distance).all()
    centred = pool[neighbours] - pool[neighbours].mean(axis=1, keepdims=True)
    thickness = np.sqrt(np.maximum(np.linalg.eigvalsh(np.einsum("nki,nkj->nij", centred, centred) / 24)[:, 0], 0))
    clear = np.abs(thickness - thin_m) > 1e-9  # rounding may decide exact ties either way
    assert np.array_equal(persistent[clear], (thickness <= thin_m)[clear])
    assert 0 < persistent.sum() < len(persistent)


def test_the_persistence_screen_keeps_every_thin_sparse_neighbourhood() -> None:
    """Where 6-12 neighbours are in reach, persistence equals the thickness of those in reach."""
    rng = np.random.default_rng(5)
    thin_m = 0.02
    params = replace(PrelabelParams(), persistence_thickness_m=thin_m, persistence_radius_m=0.3)
    # sparse patches of 6-12 points 1 m apart: flat (thin), near the limit, or scattered (thick)
    patches = []
    for patch in range(240):
        size, spread = rng.integers(6, 13), (0.004, 0.021, 0.05)[patch % 3]
        offsets = np.column_stack([rng.uniform(-0.1, 0.1, (size, 2)), rng.normal(0, spread, size)])
        patches.append(offsets + np.array([patch % 16, patch // 16, 0.0]))
    cloud_points = np.concatenate(patches)
    sweeps = [cloud_points[part::3] for part in range(3)]
    solid = SolidObjects(params)
    solid.history.extend(sweeps[:2])
    persistent, _ = solid._persistent(sweeps[2])
    pool = np.concatenate(sweeps)
    distance, neighbours = cKDTree(pool).query(sweeps[2], k=24, distance_upper_bound=params.persistence_radius_m)
    reached = np.isfinite(distance)
    assert (reached.sum(axis=1) < 13).all()  # the screen sees all of them, or its 8 nearest of at most 12
    expected = np.zeros(len(sweeps[2]), dtype=bool)
    thickness = np.full(len(sweeps[2]), np.nan)
    for row in np.flatnonzero(reached.sum(axis=1) >= params.persistence_min_neighbours):  # brute force, row by row
        found = pool[neighbours[row, reached[row]]]
        centred = found - found.mean(axis=0)
        thickness[row] = np.sqrt(max(np.linalg.eigvalsh(centred.T @ centred / len(found))[0], 0.0))
        expected[row] = thickness[row] <= thin_m
    clear = ~(np.abs(thickness - thin_m) <= 1e-9)  # rounding may decide exact ties either way
    assert np.array_equal(persistent[clear], expected[clear])
    assert 0 < persistent.sum() < (reached.sum(axis=1) >= params.persistence_min_neighbours).sum()


def test_a_point_in_an_empty_cell_takes_the_plane_of_the_nearest_cell_around() -> None:
    """Brute force: the first of the 26 cells around, nearest first (faces, edges, corners), that has a plane."""
    rng = np.random.default_rng(7)
    cell_m = 0.1
    blobs = rng.uniform(0, 2, (40, 3))
    map_points = np.concatenate([blob + rng.normal(0, 0.02, (30, 3)) for blob in blobs])
    surfaces = LocalSurfaces.build(map_points, cell_m)
    queries = rng.uniform(-0.2, 2.2, (3000, 3))
    along, _ = surfaces.distance(queries.T)
    order = sorted(
        (offset for offset in np.ndindex(3, 3, 3) if offset != (1, 1, 1)),
        key=lambda offset: sum(abs(step - 1) for step in offset),
    )
    cells = {tuple(key): slot for slot, key in enumerate(np.floor(surfaces_centres(surfaces) / cell_m).astype(int))}
    missing = 0
    for row, point in enumerate(queries):
        own = tuple(np.floor(point / cell_m).astype(int))
        around = [tuple(np.add(own, offset) - 1) for offset in order]
        slot = cells.get(own, next((cells[key] for key in around if key in cells), None))
        if slot is None:
            missing += 1
            assert np.isnan(along[row])
            continue
        expected = abs(float(surfaces.normals[slot].astype(np.float64) @ point) - surfaces.offsets[slot])
        assert along[row] == pytest.approx(expected, abs=1e-9) or np.isnan(surfaces.normals[slot]).any()
    assert 0 < missing < len(queries)


def surfaces_centres(surfaces: LocalSurfaces) -> np.ndarray:
    """The centre of each of the surfaces' cells, from its packed key."""
    mask = (1 << 21) - 1
    cells = np.stack([(surfaces.keys >> shift) & mask for shift in (42, 21, 0)], axis=1) - (1 << 20)
    return (cells + 0.5) * surfaces.cell_m


def test_the_pool_keeps_the_candidates_of_earlier_sweeps_not_screened_thick() -> None:
    """A plume's candidates, told thick by the screen (surely: brute force agrees), leave the pool; a floor's stay."""
    rng = np.random.default_rng(3)
    params = replace(PrelabelParams(), map_coherence=False, map_behind_veil=False, opaque_min_points=0)
    floor = np.column_stack([rng.uniform(0, 2, 3000), rng.uniform(0, 2, 3000), rng.normal(0, 0.005, 3000)])
    plume = rng.uniform((6, 0, 0), (8, 2, 2), (3000, 3))
    sweeps = [np.concatenate([floor, plume])[part::3] for part in range(3)]
    solid = SolidObjects(params)
    for sweep in sweeps:
        solid(cloud(sweep), sweep.T, np.linalg.norm(sweep, axis=1), np.ones(len(sweep), dtype=bool))
    assert np.array_equal(solid.history[0], sweeps[0])  # no earlier sweep: nothing screened
    replayed = SolidObjects(params)
    replayed.history.extend(list(solid.history)[:2])
    _, thick = replayed._persistent(sweeps[2])
    assert np.array_equal(solid.history[2], sweeps[2][~thick])
    on_floor = sweeps[2][:, 0] < 3
    assert not thick[on_floor].any()
    assert thick[~on_floor].mean() > 0.6  # most of the plume
    pool = np.concatenate([*list(solid.history)[:2], sweeps[2]])
    _, neighbours = cKDTree(pool).query(sweeps[2][thick], k=24, distance_upper_bound=params.persistence_radius_m)
    centred = pool[neighbours] - pool[neighbours].mean(axis=1, keepdims=True)
    thickness = np.sqrt(np.linalg.eigvalsh(np.einsum("nki,nkj->nij", centred, centred) / 24)[:, 0])
    assert (thickness > params.persistence_thickness_m).all()
