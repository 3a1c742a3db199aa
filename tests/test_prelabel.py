from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from dustdata.dataset.config import PrelabelParams
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_NONE, SOURCE_PRELABEL, Frame, make_points
from dustdata.steps.distance import filter_distance
from dustdata.steps.echoes import merge_echoes
from dustdata.steps.prelabel import (
    Cue,
    MovingReference,
    StaticLabeler,
    StaticReference,
    prelabel_moving,
    prelabel_static,
)

import build_scene

PARAMS = PrelabelParams()
#: The range cue alone: a flat probe plane is a solid object to the coherence cue.
RANGE_ONLY = replace(PARAMS, coherence=False)


def scene_frames(**spec: object) -> list[tuple[Frame, np.ndarray]]:
    full = {**build_scene.DEFAULT_SPEC, **spec}
    frames = []
    for index in range(full["frames"]):  # type: ignore[call-overload]
        points, truth, pose = build_scene.sweep(full, index)
        frame = Frame("r", index, index, 0, 1, points, pose=pose)
        frames.append((frame, truth))
    return frames


def prepared(frame: Frame, truth: np.ndarray) -> tuple[Frame, np.ndarray]:
    """Merge + distance filter, keeping the truth aligned via a row index column."""
    tagged = frame.with_points(t_ns=np.arange(frame.n_points, dtype=np.int64))
    kept = filter_distance(merge_echoes(tagged, "merge", 50), 0.3, 50.0, None)
    return kept, truth[kept.points["t_ns"]]


def precision_recall(predicted: np.ndarray, actual: np.ndarray) -> tuple[float, float]:
    tp = np.count_nonzero(predicted & actual)
    return tp / max(np.count_nonzero(predicted), 1), tp / max(np.count_nonzero(actual), 1)


def test_static_prelabel_finds_dust_in_front_of_the_reference() -> None:
    reference = StaticReference.build(
        (frame for frame, _ in scene_frames(frames=6, seed=7, dust_probability=0.0)), PARAMS
    )
    assert reference.shape == (16, 256)
    assert np.isfinite(reference.surface_m).all()
    predicted, actual, second_at_surface = [], [], []
    for frame, truth in scene_frames(frames=4, seed=8, dust_radius=1.4):
        kept, kept_truth = prepared(frame, truth)
        labeled = prelabel_static(kept, reference, PARAMS)
        label = labeled.points["label"]
        score = labeled.points["prelabel_score"]
        assert score.dtype == np.float32
        assert ((score >= 0) & (score <= 1)).all()
        assert (labeled.points["label_source"] == SOURCE_PRELABEL).all()
        assert ((score > 0.5) == (label == LABEL_DUST)).all()
        predicted.append(label == LABEL_DUST)
        actual.append(kept_truth == LABEL_DUST)
        second_at_surface.append(label[(labeled.points["echo"] == 1) & (kept_truth == LABEL_NONDUST)])
    precision, recall = precision_recall(np.concatenate(predicted), np.concatenate(actual))
    assert np.concatenate(actual).sum() > 100
    assert precision >= 0.95
    assert recall >= 0.95
    second = np.concatenate(second_at_surface)
    assert len(second) > 50
    assert (second == LABEL_NONDUST).all()


def grid_frame(ranges_m: np.ndarray, echo: int = 0, reflectivity: np.ndarray | None = None, index: int = 0) -> Frame:
    rings, columns = ranges_m.shape
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    valid = ranges_m.ravel() > 0
    points = make_points(
        int(valid.sum()),
        ring=ring.ravel()[valid],
        column=column.ravel()[valid],
        echo=np.full(int(valid.sum()), echo),
        range_mm=np.rint(ranges_m.ravel()[valid] * 1000),
        reflectivity=np.zeros(int(valid.sum())) if reflectivity is None else reflectivity.ravel()[valid],
    )
    return Frame("r", index, index, 0, 1, points)


def test_depth_edges_do_not_light_up_with_a_neighbourhood() -> None:
    surface = np.full((8, 32), 8.0)
    surface[:, :10] = 2.0
    jitter = grid_frame(np.where(np.arange(32) == 10, 2.0, 0.0)[np.newaxis].repeat(8, axis=0))
    with_window = prelabel_static(jitter, StaticReference.build([grid_frame(surface)], PARAMS), PARAMS)
    assert (with_window.points["label"] == LABEL_NONDUST).all()
    no_window = replace(RANGE_ONLY, neighbourhood=(0, 0))  # the range test alone: the column is a smooth line
    without = prelabel_static(jitter, StaticReference.build([grid_frame(surface)], no_window), no_window)
    assert (without.points["label"] == LABEL_DUST).all()


def test_returns_where_the_reference_saw_nothing_are_dust_candidates() -> None:
    surface = np.full((8, 32), 5.0)
    surface[:3] = 0.0  # rings 0-2 never returned in the reference
    reference = StaticReference.build([grid_frame(surface)] * 3, PARAMS)
    assert not np.isfinite(reference.surface_m[:2]).any()
    assert np.isfinite(reference.surface_m[2:]).all()  # ring 2 borrows ring 3's surface
    assert (reference.return_fraction[:3] == 0).all()
    probe = grid_frame(np.full((8, 32), 3.0))
    labeled = prelabel_static(probe, reference, RANGE_ONLY)
    unseen = labeled.points["ring"] < 2
    assert (labeled.points["label"][unseen] == LABEL_DUST).all()
    assert np.allclose(labeled.points["prelabel_score"][unseen], PARAMS.unseen_score)
    cautious = replace(RANGE_ONLY, unseen_score=0.5)
    relabeled = prelabel_static(probe, reference, cautious)
    assert (relabeled.points["label"][unseen] == LABEL_UNLABELED).all()
    assert (relabeled.points["label_source"][unseen] == SOURCE_NONE).all()


def test_smooth_connected_foreground_is_solid_and_speckle_is_dust() -> None:
    reference = StaticReference.build([grid_frame(np.full((16, 64), 8.0))] * 3, PARAMS)
    ranges = np.zeros((16, 64))
    ranges[4:12, 10:18] = 3.0 + 0.01 * np.arange(8)[np.newaxis]  # a person: one smooth surface
    rng = np.random.default_rng(5)
    cloud = rng.uniform(0.0, 1.0, (16, 24)) < 0.6
    ranges[:, 30:54] = np.where(cloud, rng.uniform(2.0, 4.0, (16, 24)), 0.0)  # a plume: ranges disagree
    labeled = prelabel_static(grid_frame(ranges), reference, PARAMS)
    person = labeled.points["column"] < 20
    assert (labeled.points["label"][person] == LABEL_NONDUST).all()
    assert np.allclose(labeled.points["prelabel_score"][person], PARAMS.solid_score)
    assert (labeled.points["label"][~person] == LABEL_DUST).mean() > 0.9
    alone = prelabel_static(grid_frame(ranges), reference, RANGE_ONLY)
    assert (alone.points["label"] == LABEL_DUST).all()


def test_a_second_return_at_the_surface_unveils_dust_next_to_it() -> None:
    reference = StaticReference.build([grid_frame(np.full((8, 32), 5.0))] * 3, PARAMS)
    first = grid_frame(np.where(np.arange(32) % 4 == 0, 4.9, 0.0)[np.newaxis].repeat(8, axis=0))
    ring, column = np.meshgrid(np.arange(8), np.arange(0, 32, 4), indexing="ij")
    count = ring.size
    both = make_points(
        2 * count,
        ring=np.tile(ring.ravel(), 2),
        column=np.tile(column.ravel(), 2),
        echo=np.repeat([0, 1], count),
        range_mm=np.repeat([4900, 5000], count),
    )
    frame = Frame("r", 0, 0, 0, 1, both)
    labeled = prelabel_static(frame, reference, PARAMS)
    echo = labeled.points["echo"]
    assert (labeled.points["label"][echo == 0] == LABEL_DUST).all()  # 10 cm off the wall, inside the margin
    assert (labeled.points["label"][echo == 1] == LABEL_NONDUST).all()
    single = prelabel_static(first, reference, PARAMS)
    assert (single.points["label"] == LABEL_NONDUST).all()  # no second return: within the margin, the wall
    off = prelabel_static(frame, reference, replace(PARAMS, second_return=False))
    assert (off.points["label"] == LABEL_NONDUST).all()


def test_reference_surface_is_robust_to_a_rare_outlier() -> None:
    frames = [grid_frame(np.full((2, 4), 5.0)) for _ in range(19)] + [grid_frame(np.full((2, 4), 1.0))]
    reference = StaticReference.build(frames, replace(PARAMS, neighbourhood=(0, 0)))
    assert np.allclose(reference.pixel_surface_m, 5.0)


def test_reference_frames_are_decimated_to_bound_memory() -> None:
    frames = (grid_frame(np.full((2, 4), 5.0 + index)) for index in range(40))
    reference = StaticReference.build(frames, replace(PARAMS, max_reference_frames=4))
    assert reference.n_frames <= 8


def test_moving_prelabel_against_a_world_map() -> None:
    clean = scene_frames(frames=12, seed=11, speed_m_s=0.5, dust_probability=0.0)
    reference = MovingReference.build((filter_distance(frame, 0.3, 50.0, None) for frame, _ in clean), PARAMS)
    assert len(reference.map_points) > 1000
    predicted, actual, unlabeled = [], [], 0
    for frame, truth in scene_frames(frames=12, seed=12, speed_m_s=0.5, dust_radius=1.4):
        kept, kept_truth = prepared(frame, truth)
        labeled = prelabel_moving(kept, reference, PARAMS)
        score = labeled.points["prelabel_score"]
        assert ((score >= 0) & (score <= 1)).all()
        predicted.append(labeled.points["label"] == LABEL_DUST)
        actual.append(kept_truth == LABEL_DUST)
        unlabeled += int(np.count_nonzero(labeled.points["label"] == LABEL_UNLABELED))
    precision, recall = precision_recall(np.concatenate(predicted), np.concatenate(actual))
    assert np.concatenate(actual).sum() > 100
    assert precision >= 0.9
    assert recall >= 0.9
    assert unlabeled < 0.01 * sum(len(p) for p in predicted)


def test_moving_unobserved_space_gets_a_low_confidence_score() -> None:
    clean = scene_frames(frames=3, seed=11, dust_probability=0.0)
    reference = MovingReference.build((frame for frame, _ in clean), PARAMS)
    wall = reference.map_points[0]
    probe = Frame(
        "r",
        0,
        0,
        0,
        1,
        make_points(
            3, x=[30.0, -2.5, wall[0]], y=[0.0, 1.5, wall[1]], z=[0.0, 0.3, wall[2]], range_mm=[30000, 2900, 1]
        ),
    )
    labeled = prelabel_moving(probe, reference, PARAMS)
    # behind the wall: never observed; in the open room: observed free space; on a wall: the map.
    assert labeled.points["label"].tolist() == [LABEL_UNLABELED, LABEL_DUST, LABEL_NONDUST]
    assert labeled.points["prelabel_score"][0] == pytest.approx(PARAMS.unobserved_score)
    assert labeled.points["prelabel_score"][1] == pytest.approx(1.0)
    assert labeled.points["prelabel_score"][2] < 0.5


def test_moving_delta_requires_that_many_map_points() -> None:
    single = Frame("r", 0, 0, 0, 1, make_points(1, x=[1.0], range_mm=[1000]))
    probe = Frame("r", 0, 0, 0, 1, make_points(1, x=[1.01], range_mm=[1010]))
    params = replace(PARAMS, voxel_m=0.01)
    reference = MovingReference.build([single], params)
    assert prelabel_moving(probe, reference, params).points["label"][0] == LABEL_NONDUST
    strict = replace(params, delta=2)
    assert prelabel_moving(probe, reference, strict).points["label"][0] == LABEL_DUST


def dark_surface(rng: np.random.Generator, rows: slice, columns: slice, range_m: float) -> np.ndarray:
    """A smooth surface (8 x 8 pixels here) with two in three pixels dropped out, as a dark coat returns."""
    ranges = np.zeros((16, 64))
    patch = ranges[rows, columns]
    kept = rng.uniform(0.0, 1.0, patch.shape) < 1 / 3
    patch[kept] = range_m + 0.005 * np.arange(patch.shape[1])[np.newaxis].repeat(patch.shape[0], axis=0)[kept]
    return ranges


def test_a_dark_surface_with_dropouts_is_solid_by_the_share_of_agreeing_neighbours() -> None:
    reference = StaticReference.build([grid_frame(np.full((16, 64), 8.0))] * 3, PARAMS)
    rng = np.random.default_rng(3)
    ranges = dark_surface(rng, slice(2, 14), slice(10, 20), 3.0)
    cloud = rng.uniform(0.0, 1.0, (16, 24)) < 0.7  # a dense plume: many neighbours present, few agree
    ranges[:, 30:54] = np.where(cloud, rng.uniform(2.0, 4.0, (16, 24)), 0.0)
    labeled = prelabel_static(grid_frame(ranges, reflectivity=np.full((16, 64), 7.0)), reference, PARAMS)
    person = labeled.points["column"] < 25
    assert person.sum() > 20
    assert (labeled.points["label"][person] == LABEL_NONDUST).mean() > 0.9
    assert (labeled.points["prelabel_cue"][person & (labeled.points["label"] == LABEL_NONDUST)] == Cue.COHERENCE).all()
    assert (labeled.points["label"][~person] == LABEL_DUST).mean() > 0.95


def test_a_smooth_patch_of_spread_reflectivity_stays_dust() -> None:
    """Dust that happens to agree in range does not agree in reflectivity; a solid surface does."""
    reference = StaticReference.build([grid_frame(np.full((16, 64), 8.0))] * 3, PARAMS)
    rng = np.random.default_rng(4)
    ranges = np.zeros((16, 64))
    ranges[4:12, 10:18] = rng.uniform(3.0, 3.4, (8, 8))  # a dense plume core: neighbours agree in range by chance
    spread = np.clip(np.exp(rng.normal(np.log(6.0), 0.55, (16, 64))), 1, 45).round()
    dusty = prelabel_static(grid_frame(ranges, reflectivity=spread), reference, PARAMS)
    assert (dusty.points["label"] == LABEL_DUST).mean() > 0.8
    blind = prelabel_static(grid_frame(ranges, reflectivity=spread), reference, replace(PARAMS, reflectivity=False))
    assert (blind.points["label"] == LABEL_NONDUST).mean() > 0.5
    ranges[4:12, 10:18] = 3.0
    coat = np.clip(np.exp(rng.normal(np.log(7.0), 0.08, (16, 64))), 1, 45).round()
    solid = prelabel_static(grid_frame(ranges, reflectivity=coat), reference, PARAMS)
    assert (solid.points["label"] == LABEL_NONDUST).all()


def test_a_smooth_patch_seen_through_to_the_surface_stays_dust() -> None:
    """A second return at the surface behind each return: semi-transparent, so not a solid object."""
    reference = StaticReference.build([grid_frame(np.full((16, 64), 8.0))] * 3, PARAMS)
    ring, column = np.meshgrid(np.arange(4, 12), np.arange(10, 18), indexing="ij")
    count = ring.size
    sheet = make_points(
        2 * count,
        ring=np.tile(ring.ravel(), 2),
        column=np.tile(column.ravel(), 2),
        echo=np.repeat([0, 1], count),
        range_mm=np.repeat([3000, 8000], count),
    )
    labeled = prelabel_static(Frame("r", 0, 0, 0, 1, sheet), reference, PARAMS)
    first = labeled.points["echo"] == 0
    assert (labeled.points["label"][first] == LABEL_DUST).all()
    assert (labeled.points["label"][~first] == LABEL_NONDUST).all()  # the wall behind
    opaque = replace(PARAMS, second_return=False)
    assert (prelabel_static(Frame("r", 0, 0, 0, 1, sheet), reference, opaque).points["label"][first] == 0).all()


def test_a_fragment_continuing_last_sweeps_solid_object_is_solid() -> None:
    reference = StaticReference.build([grid_frame(np.full((16, 64), 8.0))] * 3, PARAMS)
    whole = np.zeros((16, 64))
    whole[2:14, 10:18] = 3.0  # a person, every pixel returning
    fragment = np.zeros((16, 64))
    fragment[[5, 9], [13, 15]] = 3.1  # a sweep later, two pixels of the person (the rest dropped out), 10 cm on
    fragment[[6, 10], [40, 44]] = [2.5, 3.3]  # dust far from it
    fragment[12, 16] = 4.0  # next to the person, but a metre behind
    labeler = StaticLabeler(reference, PARAMS)
    first = labeler(grid_frame(whole, index=0))
    assert (first.points["prelabel_cue"] == Cue.COHERENCE).all()
    second = labeler(grid_frame(fragment, index=1))
    column, label = second.points["column"], second.points["label"]
    near = np.isin(column, [13, 15])
    assert (label[near] == LABEL_NONDUST).all()
    assert (second.points["prelabel_cue"][near] == Cue.TEMPORAL).all()
    assert (label[~near] == LABEL_DUST).all()
    alone = prelabel_static(grid_frame(fragment, index=1), reference, PARAMS)  # no previous sweep
    assert (alone.points["label"] == LABEL_DUST).all()
    forgetful = StaticLabeler(reference, replace(PARAMS, persistence=False, attached=False))
    forgetful(grid_frame(whole, index=0))
    assert (forgetful(grid_frame(fragment, index=1)).points["label"] == LABEL_DUST).all()
