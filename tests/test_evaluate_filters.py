"""Dust filters on hand-made frames, against brute force; metrics against brute force; grids."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from dustdata import cli
from dustdata.evaluate.filters import (
    ANGULAR_RESOLUTION_RAD,
    METHODS,
    Dror,
    DustFilter,
    Lidror,
    Lior,
    PointCloud,
    Prelabel,
    Ror,
    Sor,
    reserve_for,
)
from dustdata.evaluate.grid import GRIDS, SELECT_SCORES, best_index, candidates, parse_params
from dustdata.evaluate.metrics import Confusion
from dustdata.frame import Frame, make_points


def frame_of(xyz: np.ndarray, intensity: np.ndarray | float = 100.0, **columns: np.ndarray) -> Frame:
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    count = len(xyz)
    points = make_points(
        count,
        x=xyz[:, 0],
        y=xyz[:, 1],
        z=xyz[:, 2],
        intensity=np.broadcast_to(intensity, (count,)),
        **columns,
    )
    return Frame(recording="r", frame=0, frame_id=0, t_start_ns=0, t_end_ns=1, points=points)


def dust(method: DustFilter, xyz: np.ndarray, intensity: np.ndarray | float = 100.0) -> list[bool]:
    return method.dust(PointCloud(frame_of(xyz, intensity))).tolist()


# --------------------------------------------------------------------------- known decisions


CLUSTER = [[5.0, 0.0, 0.0], [5.01, 0.0, 0.0], [5.0, 0.01, 0.0], [5.0, 0.0, 0.01], [5.01, 0.01, 0.0]]
LONER = [[0.0, 5.0, 0.0]]
PAIR = [[0.0, -5.0, 0.0], [0.0, -5.0, 0.02]]


def test_ror_marks_points_with_too_few_neighbours() -> None:
    xyz = np.array(CLUSTER + LONER + PAIR)
    assert dust(Ror(radius=0.05, n=3), xyz) == [False] * 5 + [True] + [True, True]
    assert dust(Ror(radius=0.05, n=1), xyz) == [False] * 5 + [True] + [False, False]
    assert dust(Ror(radius=0.015, n=1), xyz) == [False] * 5 + [True] + [True, True]
    assert dust(Ror(radius=0.05, n=0), xyz) == [False] * 8  # zero neighbours are always enough


def test_a_neighbour_at_exactly_the_radius_counts() -> None:
    xyz = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [9.0, 0.0, 0.0]])
    assert dust(Ror(radius=0.5, n=1), xyz) == [False, False, True]
    assert dust(Ror(radius=0.4999, n=1), xyz) == [True, True, True]


def test_sor_marks_the_far_point() -> None:
    grid = np.array([[x, y, 0.0] for x in np.arange(10) * 0.1 for y in np.arange(10) * 0.1])
    xyz = np.vstack([grid, [[0.5, 0.5, 5.0]]])
    decided = dust(Sor(k=4, std_ratio=1.0), xyz)
    assert decided == [False] * 100 + [True]
    assert dust(Sor(k=4), xyz[:1]) == [False]  # one point: nothing to compare with


def test_dror_radius_grows_with_range() -> None:
    # the same pair 5 cm apart: near the sensor the radius (3 * 2 m * alpha = 3.7 cm) misses the partner
    near = [[2.0, 0.0, 0.0], [2.0, 0.05, 0.0]]
    far = [[20.0, 0.0, 0.0], [20.0, 0.05, 0.0]]
    xyz = np.array(near + far)
    assert dust(Dror(beta=3.0, r_min=0.01, n=1), xyz) == [True, True, False, False]
    assert dust(Dror(beta=3.0, r_min=0.06, n=1), xyz) == [False] * 4  # R_min rules near the sensor


def test_lior_needs_low_intensity_and_sparseness() -> None:
    xyz = np.array(CLUSTER + LONER + LONER)
    xyz[-1, 2] = 3.0
    intensity = np.array([10.0] * 5 + [10.0, 500.0])
    assert dust(Lior(mu=100.0, radius=0.05, n=3), xyz, intensity) == [False] * 5 + [True, False]
    assert dust(Lior(mu=5.0, radius=0.05, n=3), xyz, intensity) == [False] * 7


def test_lidror_needs_low_intensity_and_sparseness_within_the_dynamic_radius() -> None:
    near = [[2.0, 0.0, 0.0], [2.0, 0.05, 0.0]]
    far = [[20.0, 0.0, 0.0], [20.0, 0.05, 0.0]]
    xyz = np.array(near + far + near)
    xyz[4:, 2] = 1.0
    intensity = np.array([50.0, 50.0, 50.0, 50.0, 200.0, 200.0])
    decided = dust(Lidror(mu=90.0, r_min=0.01, phi=3.0, n=1), xyz, intensity)
    assert decided == [True, True, False, False, False, False]
    # the paper's parameters: radius max(0.001, 0.01 * r * alpha) is 1 mm here, every dim point is alone
    assert dust(Lidror(), xyz, intensity) == [True, True, True, True, False, False]


def test_prelabel_is_the_score_above_one_half() -> None:
    score = np.array([0.2, 0.5, 0.51, 0.9], dtype=np.float32)
    cloud = PointCloud(frame_of(np.zeros((4, 3)), prelabel_score=score))
    assert Prelabel().dust(cloud).tolist() == [False, False, True, True]
    with pytest.raises(ValueError, match="prelabel_score"):
        Prelabel().dust(PointCloud(frame_of(np.zeros((4, 3)))))


def test_empty_frame() -> None:
    cloud = PointCloud(frame_of(np.zeros((0, 3))))
    for method in (Ror(), Sor(), Dror(), Lior(), Lidror()):
        assert method.dust(cloud).shape == (0,)


# --------------------------------------------------------------------------- brute force


def brute_sparse(xyz: np.ndarray, radius: np.ndarray, n: int, wanted: np.ndarray) -> np.ndarray:
    distance = np.linalg.norm(xyz[:, np.newaxis] - xyz[np.newaxis], axis=2)
    others = (distance <= radius[:, np.newaxis]).sum(axis=1) - 1
    return wanted & (others < n)


def brute_sor(xyz: np.ndarray, k: int, ratio: float) -> np.ndarray:
    distance = np.sort(np.linalg.norm(xyz[:, np.newaxis] - xyz[np.newaxis], axis=2), axis=1)[:, 1 : k + 1]
    mean = distance.mean(axis=1)
    return mean > mean.mean() + ratio * mean.std()


@pytest.fixture(scope="module")
def random_cloud() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    surface = rng.uniform(-1, 1, (500, 3)) * [8.0, 8.0, 0.05]
    blob = rng.normal([2.0, 1.0, 0.5], 0.3, (100, 3))
    xyz = np.vstack([surface, blob])
    intensity = rng.uniform(0, 200, len(xyz))
    return xyz, intensity


def test_filters_match_brute_force(random_cloud: tuple[np.ndarray, np.ndarray]) -> None:
    xyz, intensity = random_cloud
    range_m = np.linalg.norm(xyz, axis=1)
    everything = np.ones(len(xyz), dtype=bool)
    cases = [
        (Ror(radius=0.3, n=3), brute_sparse(xyz, np.full(len(xyz), 0.3), 3, everything)),
        (
            Dror(beta=10.0, r_min=0.1, n=2),
            brute_sparse(xyz, np.maximum(0.1, 10.0 * range_m * ANGULAR_RESOLUTION_RAD), 2, everything),
        ),
        (Lior(mu=100.0, radius=0.4, n=4), brute_sparse(xyz, np.full(len(xyz), 0.4), 4, intensity < 100.0)),
        (
            Lidror(mu=110.0, r_min=0.2, phi=20.0, n=3),
            brute_sparse(xyz, np.maximum(0.2, 20.0 * range_m * ANGULAR_RESOLUTION_RAD), 3, intensity < 110.0),
        ),
        (Sor(k=6, std_ratio=1.5), brute_sor(xyz, 6, 1.5)),
    ]
    frame = frame_of(xyz, intensity)
    for method, expected in cases:
        decided = method.dust(PointCloud(frame))
        assert 0 < expected.sum() < len(xyz), method
        np.testing.assert_array_equal(decided, expected, err_msg=str(method))


def test_one_query_for_a_whole_grid_gives_each_candidates_own_answer(
    random_cloud: tuple[np.ndarray, np.ndarray],
) -> None:
    xyz, intensity = random_cloud
    frame = frame_of(xyz * 0.05, intensity)  # shrunk so the paper's small radii find neighbours
    for method in ("lidror", "ror", "dror", "lior", "sor"):
        grid = candidates(method, {})
        shared = PointCloud(frame)
        reserve_for(shared, grid)
        for candidate in grid:
            np.testing.assert_array_equal(
                candidate.dust(shared), candidate.dust(PointCloud(frame)), err_msg=str(candidate)
            )


def test_metrics_match_brute_force() -> None:
    rng = np.random.default_rng(3)
    total = Confusion()
    all_predicted, all_actual = [], []
    for _ in range(5):
        predicted = rng.random(1000) < 0.2
        actual = rng.random(1000) < 0.1
        total = total + Confusion.of(predicted, actual)
        all_predicted += predicted.tolist()
        all_actual += actual.tolist()
    tp = fp = fn = tn = 0
    for guess, truth in zip(all_predicted, all_actual, strict=True):
        if guess and truth:
            tp += 1
        elif guess:
            fp += 1
        elif truth:
            fn += 1
        else:
            tn += 1
    assert (total.true_positive, total.false_positive, total.false_negative, total.true_negative) == (tp, fp, fn, tn)
    precision, recall = tp / (tp + fp), tp / (tp + fn)
    assert total.precision == pytest.approx(precision)
    assert total.recall == pytest.approx(recall)
    assert total.f1 == pytest.approx(2 * precision * recall / (precision + recall))
    assert total.accuracy == pytest.approx((tp / (tp + fn) + tn / (tn + fp)) / 2)
    assert total.accuracy != pytest.approx((tp + tn) / (tp + fp + fn + tn))  # balanced, not plain
    assert total.iou == pytest.approx(tp / (tp + fp + fn))
    assert total.points == 5000


def test_undefined_scores_are_none() -> None:
    no_dust = Confusion.of(np.zeros(4, dtype=bool), np.zeros(4, dtype=bool))
    assert no_dust.scores() == {"accuracy": None, "precision": None, "recall": None, "f1": None, "iou": None}
    missed = Confusion.of(np.zeros(4, dtype=bool), np.array([True, False, False, False]))
    assert missed.recall == 0.0
    assert missed.f1 == 0.0
    assert missed.precision is None
    assert missed.accuracy == pytest.approx(0.5)


# --------------------------------------------------------------------------- grids and parameters


def test_lidror_grid_is_the_papers() -> None:
    grid = candidates("lidror", {})
    assert len(grid) == 54
    seen = {(c.mu, c.r_min, c.phi, c.n, c.alpha) for c in grid}  # type: ignore[attr-defined]
    assert seen == set(itertools.product([90, 100, 110], [0.001, 0.01], [0.01, 0.05, 0.1], [4, 6, 8], [0.006134]))
    pinned = candidates("lidror", {"mu": 95.0, "n": 5})
    assert len(pinned) == 6
    assert {(c.mu, c.n) for c in pinned} == {(95.0, 5)}  # type: ignore[attr-defined]
    assert len(candidates("prelabel", {})) == 1


def test_every_method_has_a_grid_over_its_own_parameters() -> None:
    for name, method in METHODS.items():
        assert set(GRIDS[name]) <= set(method().params()), name
        for candidate in candidates(name, {}):
            assert type(candidate) is method


def test_parse_params() -> None:
    assert parse_params("lidror", ["mu=100", " n = 6", "r_min=0.01"]) == {"mu": 100.0, "n": 6, "r_min": 0.01}
    with pytest.raises(ValueError, match=r"no parameter 'radius'.*mu, r_min, phi, n, alpha"):
        parse_params("lidror", ["radius=1"])
    with pytest.raises(ValueError, match="not an integer"):
        parse_params("ror", ["n=2.5"])
    with pytest.raises(ValueError, match="not key=value"):
        parse_params("ror", ["n"])
    with pytest.raises(ValueError, match="negative"):
        parse_params("ror", ["radius=-1"])


def test_best_candidate_first_of_equals_and_undefined_loses() -> None:
    good = Confusion(8, 2, 2, 88)
    scores = [Confusion(), good, Confusion(8, 2, 2, 88), Confusion(1, 9, 9, 81)]
    assert best_index(scores, "f1") == 1
    assert best_index([Confusion(), Confusion()], "f1") == 0


def test_cli_choices_are_the_librarys() -> None:
    assert set(cli._METHODS) == set(METHODS)
    assert set(cli._SELECT) == set(SELECT_SCORES)
