"""The moving sensor's continued objects: last sweep's solid finds carry on into this sweep."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import pytest
from test_config import ISSUE_EXAMPLE, write
from test_prelabel_moving import cloud, floor_reference

from dustdata.dataset.config import load_config
from dustdata.errors import ConfigError
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, UNKNOWN_INDEX
from dustdata.steps.prelabel import Cue, PrelabelParams, SolidObjects, prelabel_moving
from dustdata.steps.prelabel.moving_continuity import ContinuedObjects, seen_through
from dustdata.steps.prelabel.moving_cues import second_return_gap

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.frame import Frame

#: Only the opaque cue finds solid objects here (no persistence, no range-image coherence).
PARAMS = replace(PrelabelParams(), persistence_frames=0, map_coherence=False)
STEP = np.array([0.1, 0.0, 0.0])  # a walker's step in one sweep period


def sweep(walker: np.ndarray, see_through: np.ndarray) -> Frame:
    """The walker's first returns, first returns with the floor behind them (see-through), those second returns."""
    behind = see_through / -see_through[:, 2:3]  # the floor along each see-through beam
    xyz = np.concatenate([walker, see_through, behind])
    first = len(walker) + len(see_through)
    ring = np.concatenate([np.arange(first), np.arange(len(walker), first)]) % 32
    column = np.concatenate([np.arange(first), np.arange(len(walker), first)]) // 32
    echo = np.concatenate([np.zeros(first, int), np.ones(len(see_through), int)])
    return cloud(xyz, ring=ring, column=column, echo=echo)


def walking_sweeps() -> tuple[Frame, Frame, Frame]:
    """A dark walker whole (20 returns), then only 3 returns a step on, then those 3 another step on."""
    rng = np.random.default_rng(4)
    y, z = np.meshgrid(np.linspace(-1.2, -0.9, 5), np.linspace(-0.7, -0.475, 4))
    body = np.stack([np.full(y.size, 3.0), y.ravel(), z.ravel()], axis=1)  # its front, 7.5 cm between returns
    plume = rng.uniform([3.0, 0.9, -0.7], [3.3, 1.2, -0.4], (5, 3))  # dust whose beams go on to the floor
    near = body[3:4] + np.array([0.0, 0.1, 0.0])  # a see-through return next to the walker
    return (
        sweep(body, plume),
        sweep(body[:3] + STEP, np.concatenate([near, plume])),
        sweep(body[:3] + 2 * STEP, plume),
    )


def label(frames: tuple[Frame, ...], params: PrelabelParams) -> list[Frame]:
    reference, solid = floor_reference(params), SolidObjects(params)
    return [prelabel_moving(frame, reference, params, solid) for frame in frames]


def test_a_sparse_walker_continues_last_sweeps_solid_object() -> None:
    whole, sparse, again = label(walking_sweeps(), PARAMS)
    assert (whole.points["prelabel_cue"][:20] == Cue.OPAQUE).all()
    assert (whole.points["label"][20:25] == LABEL_DUST).all()
    assert sparse.points["label"][:3].tolist() == [LABEL_NONDUST] * 3
    assert (sparse.points["prelabel_cue"][:3] == Cue.CONTINUED_OBJECT).all()
    assert sparse.points["prelabel_score"][:3].tolist() == pytest.approx([PARAMS.solid_score] * 3)
    assert (sparse.points["label"][3:9] == LABEL_DUST).all()  # see-through next to the walker, and the plume
    # what the cue continued is not carried on: it does not feed on itself
    assert (again.points["label"][:3] == LABEL_DUST).all()


def test_without_continuity_the_sparse_walker_is_dust() -> None:
    _, sparse, _ = label(walking_sweeps(), replace(PARAMS, map_continuity=False))
    assert (sparse.points["label"][:3] == LABEL_DUST).all()
    _, short, _ = label(walking_sweeps(), replace(PARAMS, continuity_radius_m=0.09))
    assert (short.points["label"][:3] == LABEL_DUST).all()  # it stepped 0.1 m, farther than the radius


def test_continuity_parameters_are_validated(tmp_path: Path) -> None:
    old = "prelabel = { delta = 3 }"
    changed = "prelabel = { delta = 3, map_continuity = false, continuity_radius_m = 0.3 }"
    moving = load_config(write(tmp_path, ISSUE_EXAMPLE.replace(old, changed, 1))).recordings[1].params.prelabel
    assert moving.map_continuity is False
    assert moving.continuity_radius_m == 0.3
    bad_values = ("continuity_radius_m = 0", "continuity_see_through_share = 1.5", "continuity_behind_share = -0.1")
    for bad in (*bad_values, 'map_continuity = "yes"'):
        config = write(tmp_path, ISSUE_EXAMPLE.replace(old, f"prelabel = {{ {bad} }}", 1))
        with pytest.raises(ConfigError, match=r"recordings\[1\]\.prelabel\.(continuity_|map_continuity)"):
            load_config(config)


def found_sweep(see_through: int) -> tuple[Frame, np.ndarray]:
    """Ten returns found solid (one component), ``see_through`` of them first returns with a second return behind."""
    y, z = np.meshgrid(np.linspace(-0.2, 0.2, 5), np.array([-0.5, -0.4]))
    found = np.stack([np.full(y.size, 4.0), y.ravel(), z.ravel()], axis=1)
    behind = found[:see_through] * 1.5
    xyz = np.concatenate([found, behind])
    pixel = np.concatenate([np.arange(10), np.arange(see_through)])
    echo = np.concatenate([np.zeros(10, int), np.ones(see_through, int)])
    return cloud(xyz, ring=pixel, column=pixel, echo=echo), found


def carried_on(frame: Frame, found: np.ndarray, params: PrelabelParams) -> bool:
    """Whether ``found`` (the frame's first ten points, one component, found solid) continues into a step on."""
    objects = ContinuedObjects(params)
    decided = np.full(frame.n_points, Cue.NONE, dtype=np.uint8)
    decided[:10] = Cue.MAP_COHERENCE
    objects(frame, np.arange(10), found, decided, np.zeros(10, dtype=np.int32), seen_through(frame, np.arange(10)))
    step = cloud(found[:2] + STEP, ring=np.arange(2), column=np.arange(2))
    after = np.full(2, Cue.NONE, dtype=np.uint8)
    objects(step, np.arange(2), found[:2] + STEP, after, np.zeros(2, np.int32), seen_through(step, np.arange(2)))
    return bool((after == Cue.CONTINUED_OBJECT).all())


def test_a_found_component_seen_only_behind_something_is_not_carried_on() -> None:
    _, found = found_sweep(0)
    front = found[:8] * 0.5  # first returns in front of eight of the found (their second returns): not candidates
    xyz = np.concatenate([found, front])
    pixel = np.concatenate([np.arange(10), np.arange(8)])
    echo = np.concatenate([np.ones(8, int), np.zeros(2, int), np.zeros(8, int)])
    frame = cloud(xyz, ring=pixel, column=pixel, echo=echo)
    assert not carried_on(frame, found, PARAMS)  # 8 of 10 second returns: more than continuity_behind_share
    assert carried_on(frame, found, replace(PARAMS, continuity_behind_share=0.8))


@pytest.mark.parametrize(("see_through", "continued"), [(1, True), (5, False)])
def test_a_found_component_seen_through_is_not_carried_on(see_through: int, continued: bool) -> None:
    frame, found = found_sweep(see_through)
    assert carried_on(frame, found, PARAMS) is continued  # 1 in 10 seen through is within the share, 5 are not


def test_seen_through_is_a_finite_second_return_gap() -> None:
    rng = np.random.default_rng(6)
    count = 400
    ring, column = rng.integers(0, 8, count), rng.integers(0, 16, count)
    echo = rng.integers(0, 2, count)
    ring[:20] = UNKNOWN_INDEX
    xyz = rng.uniform(1.0, 5.0, (count, 3))
    frame = cloud(xyz, ring=ring, column=column, echo=echo)
    index = np.flatnonzero(rng.uniform(size=count) < 0.5)
    gap = second_return_gap(frame, frame.points["range_mm"] / 1000.0, frame.points["echo"] == 1)
    assert np.array_equal(seen_through(frame, index), ~np.isnan(gap[index]))
    assert seen_through(frame, index).any()
