"""The static cues added against solid objects: occlusion, ridge, persistent components, own surface, steadiness, attached."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from test_config import ISSUE_EXAMPLE, write

from dustdata.dataset.config import load_config
from dustdata.errors import ConfigError
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, Frame, make_points
from dustdata.steps.prelabel import Cue, PrelabelParams, StaticLabeler, StaticReference, prelabel_static

if TYPE_CHECKING:
    from pathlib import Path

PARAMS = PrelabelParams()
WALL_M = 8.0


def wall_reference(wall_m: float = WALL_M) -> StaticReference:
    return StaticReference.build([sweep(np.full((16, 64), wall_m))] * 3, PARAMS)


def sweep(
    ranges_m: np.ndarray,
    reflectivity: np.ndarray | None = None,
    second_m: np.ndarray | None = None,
    second_reflectivity: np.ndarray | None = None,
    index: int = 0,
) -> Frame:
    """A frame from range images of the first and (optionally) second echo; 0 is no return."""
    rings, columns = ranges_m.shape
    ring, column = np.meshgrid(np.arange(rings), np.arange(columns), indexing="ij")
    layers = [(ranges_m, reflectivity, 0)]
    if second_m is not None:
        layers.append((second_m, second_reflectivity, 1))
    parts = []
    for ranges, brightness, echo in layers:
        valid = ranges.ravel() > 0
        values = np.full(ranges.shape, 50.0) if brightness is None else brightness
        parts.append(
            (
                ring.ravel()[valid],
                column.ravel()[valid],
                np.full(valid.sum(), echo),
                ranges.ravel()[valid],
                values.ravel()[valid],
            )
        )
    stacked = [np.concatenate(columns_) for columns_ in zip(*parts, strict=True)]
    points = make_points(
        len(stacked[0]),
        ring=stacked[0],
        column=stacked[1],
        echo=stacked[2],
        range_mm=np.rint(stacked[3] * 1000),
        reflectivity=stacked[4],
    )
    return Frame("r", index, index, 0, 1, points)


def plume(rng: np.random.Generator, shape: tuple[int, int], near_m: float, far_m: float, fill: float) -> np.ndarray:
    """Dust: returns from anywhere in the plume, ``fill`` of the pixels returning."""
    return np.where(rng.uniform(0.0, 1.0, shape) < fill, rng.uniform(near_m, far_m, shape), 0.0)


def test_a_person_behind_a_plume_is_solid_by_the_neighbours_not_in_front() -> None:
    """Second returns of a dark person behind dust: most neighbours are the dust in front, which hides, not contradicts."""
    rng = np.random.default_rng(11)
    reference = wall_reference()
    first = plume(rng, (16, 64), 1.0, 3.0, 0.95)
    first_reflectivity = rng.uniform(2.0, 30.0, (16, 64))
    second = np.zeros((16, 64))
    person = (slice(3, 13), slice(20, 28))
    behind = rng.uniform(0.0, 1.0, second[person].shape) < 0.3  # dark: most of it drops out
    second[person] = np.where(behind & (first[person] > 0), 5.0 + rng.normal(0.0, 0.01, behind.shape), 0.0)
    frame = sweep(first, first_reflectivity, second, np.full((16, 64), 7.0))
    labeled = prelabel_static(frame, reference, PARAMS)
    echo = labeled.points["echo"]
    person_returns = echo == 1
    assert person_returns.sum() > 15
    assert (labeled.points["label"][person_returns] == LABEL_NONDUST).mean() > 0.8
    assert (labeled.points["label"][~person_returns] == LABEL_DUST).mean() > 0.95  # the plume in front
    without = prelabel_static(frame, reference, replace(PARAMS, occlusion=False))
    assert (without.points["label"][person_returns] == LABEL_DUST).mean() > 0.9


def test_a_thin_boom_seen_lengthwise_is_solid_along_its_ring() -> None:
    """One ring high, its range grows by more than the tolerance from column to column, but steadily."""
    reference = wall_reference()
    ranges = np.zeros((16, 64))
    ranges[7, 20:32] = 3.0 + 0.2 * np.arange(12)  # 20 cm a column: neighbours never agree in range
    rng = np.random.default_rng(4)
    ranges[:, 40:60] = plume(rng, (16, 20), 2.0, 4.0, 0.6)
    reflectivity = np.where(np.arange(64) < 35, 60.0, 0.0)[np.newaxis].repeat(16, axis=0)
    reflectivity[:, 40:60] = rng.uniform(2.0, 30.0, (16, 20))
    labeled = prelabel_static(sweep(ranges, reflectivity), reference, PARAMS)
    boom = labeled.points["column"] < 35
    assert (labeled.points["label"][boom] == LABEL_NONDUST).all()
    assert (labeled.points["prelabel_cue"][boom] == Cue.COHERENCE).all()
    assert (labeled.points["label"][~boom] == LABEL_DUST).mean() > 0.95
    without = prelabel_static(sweep(ranges, reflectivity), reference, replace(PARAMS, ridge=False))
    assert (without.points["label"][boom] == LABEL_DUST).all()


def test_a_small_component_is_solid_only_when_it_continues_one_of_the_previous_sweep() -> None:
    """Three returns of a far, dark person: too few for a component, but the same three returned a sweep ago."""
    reference = wall_reference(20.0)
    far = np.zeros((16, 64))
    far[[6, 7, 7], [20, 20, 21]] = [9.70, 9.72, 9.75]
    labeler = StaticLabeler(reference, PARAMS)
    first = labeler(sweep(far, index=0))
    assert (first.points["label"] == LABEL_DUST).all()  # nothing to continue yet
    moved = np.zeros((16, 64))
    moved[[6, 7, 7], [21, 21, 22]] = [9.65, 9.66, 9.70]  # a sweep later, 5 cm nearer, a column on
    moved[[2, 3, 3], [50, 50, 51]] = [4.0, 4.02, 4.01]  # a new small smooth patch elsewhere
    second = labeler(sweep(moved, index=1))
    continuing = second.points["column"] < 30
    assert (second.points["label"][continuing] == LABEL_NONDUST).all()
    assert (second.points["prelabel_cue"][continuing] == Cue.PERSISTENT_COMPONENT).all()
    assert (second.points["label"][~continuing] == LABEL_DUST).all()
    forgetful = StaticLabeler(reference, replace(PARAMS, persistent_components=False, steady_foreground=False))
    forgetful(sweep(far, index=0))
    assert (forgetful(sweep(moved, index=1)).points["label"] == LABEL_DUST).all()
    steady = StaticLabeler(reference, replace(PARAMS, persistent_components=False))  # the steady cue finds it too
    steady(sweep(far, index=0))
    assert (steady(sweep(moved, index=1)).points["prelabel_cue"][continuing] == Cue.STEADY_FOREGROUND).all()


def test_dust_behind_the_neighbourhood_minimum_but_explained_by_no_surface_is_dust() -> None:
    """Floor seen at a grazing angle: the ring below is nearer, so the neighbourhood minimum hides dust above it."""
    floor = np.repeat(np.linspace(3.0, 15.0, 16)[:, np.newaxis], 64, axis=1)  # each ring 0.8 m farther
    reference = StaticReference.build([sweep(floor)] * 3, PARAMS)
    probe = floor.copy()
    probe[8, 30] = floor[8, 30] - 0.45  # dust: 45 cm in front of its pixel, 35 cm behind the ring below
    probe[9, 30] = floor[9, 30] - 0.1  # the floor itself, within the margin
    labeled = prelabel_static(sweep(probe), reference, PARAMS)
    ring, column, label = labeled.points["ring"], labeled.points["column"], labeled.points["label"]
    dust = (ring == 8) & (column == 30)
    assert label[dust].tolist() == [LABEL_DUST]
    assert labeled.points["prelabel_cue"][dust].tolist() == [Cue.OWN_SURFACE]
    assert (label[~dust] == LABEL_NONDUST).all()
    minimum = prelabel_static(sweep(probe), reference, replace(PARAMS, surface_match=False))
    assert (minimum.points["label"] == LABEL_NONDUST).all()


def test_a_far_dark_person_returning_two_pixels_a_sweep_is_steady_foreground_and_a_plume_is_not() -> None:
    """Two returns a sweep from a 3 x 3 patch: never a component, but over the sweeps its neighbours agree."""
    rng = np.random.default_rng(21)
    reference = wall_reference(20.0)
    person_pixels = [(ring, column) for ring in range(6, 9) for column in range(20, 23)]
    steady_only = replace(PARAMS, attached=False)  # the attached cue would join the pair's other return to it
    labeler = StaticLabeler(reference, steady_only)
    plain = StaticLabeler(reference, replace(PARAMS, steady_foreground=False))
    lonely = StaticLabeler(
        reference, replace(steady_only, steady_max_neighbours=0)
    )  # only returns alone in their window
    person_labels, plume_labels, plain_labels, lonely_labels, cues = [], [], [], [], []
    for index in range(8):
        ranges = np.zeros((16, 64))
        ranges[:, 40:60] = plume(rng, (16, 20), 2.0, 6.0, 0.5)
        for pick in rng.choice(len(person_pixels), 2, replace=False):
            ranges[person_pixels[pick]] = 9.7 + rng.normal(0.0, 0.02)
        reflectivity = np.where(ranges > 9.0, 7.0, rng.uniform(2.0, 30.0, ranges.shape))
        frame = sweep(ranges, reflectivity, index=index)
        labeled, unaided, alone = labeler(frame), plain(frame), lonely(frame)
        person = labeled.points["column"] < 30
        if index >= 3:  # a few sweeps to add up
            person_labels.append(labeled.points["label"][person])
            lonely_labels.append(alone.points["label"][person])
            cues.append(labeled.points["prelabel_cue"][person])
            plain_labels.append(unaided.points["label"][person])
        plume_labels.append(labeled.points["label"][~person])
    assert (np.concatenate(person_labels) == LABEL_NONDUST).mean() > 0.8
    assert (np.concatenate(cues)[np.concatenate(person_labels) == LABEL_NONDUST] == Cue.STEADY_FOREGROUND).all()
    assert (np.concatenate(plain_labels) == LABEL_DUST).all()  # the other cues see two returns: dust
    lonely_solid = (np.concatenate(lonely_labels) == LABEL_NONDUST).mean()
    assert lonely_solid < (np.concatenate(person_labels) == LABEL_NONDUST).mean()  # the pair's neighbour: too many
    assert (np.concatenate(plume_labels) == LABEL_DUST).mean() > 0.97


def test_the_steady_cue_needs_the_previous_sweeps() -> None:
    """The same two returns in a fresh labeler (no history) have too few neighbours: dust."""
    reference = wall_reference(20.0)
    ranges = np.zeros((16, 64))
    ranges[[6, 7], [20, 21]] = [9.70, 9.71]
    frame = sweep(ranges, np.full((16, 64), 7.0))
    assert (StaticLabeler(reference, PARAMS)(frame).points["label"] == LABEL_DUST).all()
    assert (prelabel_static(frame, reference, PARAMS, previous_foreground=[]).points["label"] == LABEL_DUST).all()


def test_a_handle_behind_the_cart_body_is_attached_to_it_and_the_plume_beside_it_is_not() -> None:
    """Two returns of a handle half a metre behind the body above it: too few for a component, no dust around."""
    rng = np.random.default_rng(5)
    reference = wall_reference()
    ranges = np.zeros((16, 64))
    ranges[6:12, 20:28] = 5.0 + rng.normal(0.0, 0.01, (6, 8))  # the body: a smooth component
    ranges[4, [22, 23]] = [5.50, 5.52]  # the handle, 0.5 m behind it
    ranges[5, 30] = 6.3  # 1.3 m behind the body: not part of it
    ranges[:, 40:60] = plume(rng, (16, 20), 2.0, 6.0, 0.5)
    ranges[12:16, 20:28] = plume(rng, (4, 8), 4.0, 6.0, 0.8)  # a plume right below the body, at about its depth
    frame = sweep(ranges, np.full((16, 64), 7.0))
    labeled = prelabel_static(frame, reference, PARAMS)
    ring, column = labeled.points["ring"], labeled.points["column"]
    label, cue = labeled.points["label"], labeled.points["prelabel_cue"]
    handle = (ring == 4) & np.isin(column, [22, 23])
    assert (label[handle] == LABEL_NONDUST).all()
    assert (cue[handle] == Cue.ATTACHED).all()
    assert label[(ring == 5) & (column == 30)].tolist() == [LABEL_DUST]
    below = ring >= 12
    without = prelabel_static(frame, reference, replace(PARAMS, attached=False))
    assert (without.points["label"][handle] == LABEL_DUST).all()
    assert (label[below] == without.points["label"][below]).all()  # plume returns have dust around: not lone
    assert (label[below] == LABEL_DUST).mean() > 0.8  # (the coherence cue joins a few to the body)
    assert (label[column >= 40] == LABEL_DUST).all()


def test_a_return_next_to_the_last_sweeps_solid_object_is_attached_beyond_the_persistence_window() -> None:
    """A walker moves three columns a sweep: its one return this sweep is beyond persistence, not beyond the window."""
    reference = wall_reference(20.0)
    whole = np.zeros((16, 64))
    whole[6:11, 20:24] = 9.7  # a person, every pixel returning: a component
    moved = np.zeros((16, 64))
    moved[8, 26] = 9.75  # a sweep later, one return, three columns on
    moved[3, 50] = 9.7  # dust far from it
    labeler = StaticLabeler(reference, PARAMS)
    assert (labeler(sweep(whole, index=0)).points["prelabel_cue"] == Cue.COHERENCE).all()
    second = labeler(sweep(moved, index=1))
    walker = second.points["column"] == 26
    assert second.points["prelabel_cue"][walker].tolist() == [Cue.ATTACHED]
    assert second.points["label"][~walker].tolist() == [LABEL_DUST]
    unattached = StaticLabeler(reference, replace(PARAMS, attached=False))
    unattached(sweep(whole, index=0))
    assert (unattached(sweep(moved, index=1)).points["label"] == LABEL_DUST).all()
    assert (prelabel_static(sweep(moved, index=1), reference, PARAMS).points["label"] == LABEL_DUST).all()


def test_a_bad_attached_parameter_is_a_config_error(tmp_path: Path) -> None:
    path = write(
        tmp_path, ISSUE_EXAMPLE.replace("prelabel = { delta = 3 }", "prelabel = { attached_step_m = -0.5 }", 1)
    )
    with pytest.raises(ConfigError, match=r"recordings\[1\]\.prelabel\.attached_step_m"):
        load_config(path)
    path = write(tmp_path, ISSUE_EXAMPLE.replace("prelabel = { delta = 3 }", 'prelabel = { attached = "yes" }', 1))
    with pytest.raises(ConfigError, match=r"recordings\[1\]\.prelabel\.attached"):
        load_config(path)


def test_a_walkers_second_return_behind_a_plume_continuing_the_last_sweep_is_attached() -> None:
    """Dust in front of a second return close in depth to the last sweep's person does not count against it."""
    rng = np.random.default_rng(7)
    reference = wall_reference(20.0)
    whole = np.zeros((16, 64))
    whole[6:11, 20:24] = 9.7  # a person, every pixel returning: a component
    dusty = np.zeros((16, 64))
    dusty[3:14, 16:30] = plume(rng, (11, 14), 3.0, 6.0, 1.0)  # a sweep later a plume hides it ...
    second = np.zeros((16, 64))
    second[8, 26] = 9.72  # ... but for one second return behind it, three columns on (beyond persistence)
    second[8, 25] = 8.9  # a deeper dust echo at another depth
    labeler = StaticLabeler(reference, PARAMS)
    labeler(sweep(whole, index=0))
    labeled = labeler(sweep(dusty, second_m=second, index=1))
    echo, column = labeled.points["echo"], labeled.points["column"]
    walker = (echo == 1) & (column == 26)
    assert labeled.points["prelabel_cue"][walker].tolist() == [Cue.ATTACHED]
    assert labeled.points["label"][(echo == 1) & (column == 25)].tolist() == [LABEL_DUST]
    blind = StaticLabeler(reference, replace(PARAMS, attached_behind_tol_m=0.0))
    blind(sweep(whole, index=0))
    unexempted = blind(sweep(dusty, second_m=second, index=1)).points["label"]
    assert unexempted[walker].tolist() == [LABEL_DUST]
    assert (labeled.points["label"][~walker] == unexempted[~walker]).all()  # the plume stays as it was
    assert (unexempted[echo == 0] == LABEL_DUST).mean() > 0.8


def test_a_bad_attached_behind_tolerance_is_a_config_error(tmp_path: Path) -> None:
    text = ISSUE_EXAMPLE.replace("prelabel = { delta = 3 }", "prelabel = { attached_behind_tol_m = -0.1 }", 1)
    with pytest.raises(ConfigError, match=r"recordings\[1\]\.prelabel\.attached_behind_tol_m"):
        load_config(write(tmp_path, text))
