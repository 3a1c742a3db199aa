"""Temporal features against a brute-force nearest-neighbour search; in a build through the config."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from dustdata.build.pipeline import build_dataset
from dustdata.dataset.config import load_config
from dustdata.dataset.store import iter_frames
from dustdata.errors import ConfigError
from dustdata.frame import Frame, make_points
from dustdata.poses import invert_pose
from dustdata.steps.temporal import TemporalFeatures, TemporalParams, temporal_column_names, temporal_columns

import build_scene


def random_frame(rng: np.random.Generator, count: int, index: int, pose: np.ndarray | None = None) -> Frame:
    xyz = rng.uniform(-5, 5, (count, 3))
    points = make_points(count, x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], intensity=rng.uniform(0, 300, count))
    return Frame(
        recording="r",
        frame=index,
        frame_id=index,
        t_start_ns=index,
        t_end_ns=index + 1,
        points=points,
        pose=np.eye(4) if pose is None else pose,
    )


def xyz_of(frame: Frame) -> np.ndarray:
    return np.stack([frame.points[axis] for axis in "xyz"], axis=1).astype(np.float64)


def brute_force(frame: Frame, previous: Frame, params: TemporalParams) -> dict[str, np.ndarray]:
    """Every pair's distance, previous points moved into the frame by the poses, then sorted."""
    relative = invert_pose(frame.pose) @ previous.pose
    moved = xyz_of(previous) @ relative[:3, :3].T + relative[:3, 3]
    current = xyz_of(frame)
    distance = np.linalg.norm(current[:, np.newaxis] - moved[np.newaxis], axis=2)
    order = np.argsort(distance, axis=1)[:, : params.k]
    nearest = np.take_along_axis(distance, order, axis=1)
    raw = params.beta * params.alpha_m / np.minimum(np.maximum(nearest, 1e-6), params.alpha_m)
    weights = np.exp(raw) / np.exp(raw).sum(axis=1, keepdims=True)
    columns = {
        "prev_dx": current[:, 0] - moved[order[:, 0], 0],
        "prev_dy": current[:, 1] - moved[order[:, 0], 1],
        "prev_dz": current[:, 2] - moved[order[:, 0], 2],
        "prev_distance": nearest[:, 0],
    }
    for neighbour in range(params.k):
        columns[f"prev_knn_distance_{neighbour}"] = nearest[:, neighbour]
        columns[f"prev_knn_intensity_{neighbour}"] = previous.points["intensity"][order[:, neighbour]]
        columns[f"prev_knn_weight_{neighbour}"] = weights[:, neighbour]
    return columns


def assert_columns(got: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    assert list(got) == list(expected)
    for name, values in expected.items():
        np.testing.assert_allclose(got[name], values, rtol=1e-5, atol=1e-5, err_msg=name)
        assert got[name].dtype == np.float32


@pytest.mark.parametrize("k", [1, 3, 8])
def test_static_features_match_brute_force(k: int) -> None:
    rng = np.random.default_rng(k)
    previous, frame = random_frame(rng, 300, 0), random_frame(rng, 250, 1)
    params = TemporalParams(k=k, alpha_m=0.5, beta=2.0)
    assert_columns(temporal_columns(frame, previous, params), brute_force(frame, previous, params))


def test_moving_sensor_projects_the_previous_frame_with_the_poses() -> None:
    rng = np.random.default_rng(11)
    angle = 0.3
    pose_prev = np.eye(4)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    pose[:3, 3] = [1.0, -0.5, 0.2]
    previous, frame = random_frame(rng, 300, 0, pose_prev), random_frame(rng, 300, 1, pose)
    params = TemporalParams(k=4)
    got = temporal_columns(frame, previous, params)
    assert_columns(got, brute_force(frame, previous, params))
    unmoved = temporal_columns(frame, previous.with_meta(pose=pose), params)
    assert not np.allclose(unmoved["prev_distance"], got["prev_distance"])


def test_the_same_scene_twice_has_zero_difference_and_the_nearest_takes_the_weight() -> None:
    rng = np.random.default_rng(2)
    frame = random_frame(rng, 200, 1)
    columns = temporal_columns(frame, frame.with_meta(frame=0), TemporalParams(k=3, alpha_m=0.1, beta=1.0))
    assert np.all(columns["prev_distance"] == 0)
    assert np.all(columns["prev_dx"] == 0)
    assert np.allclose(columns["prev_knn_weight_0"], 1.0)  # floored at 1 um: weight 1e5 against ~1
    np.testing.assert_array_equal(columns["prev_knn_intensity_0"], frame.points["intensity"])


def test_first_frame_and_missing_neighbours_are_nan() -> None:
    rng = np.random.default_rng(5)
    first, second = random_frame(rng, 10, 0), random_frame(rng, 40, 1)
    features = TemporalFeatures(TemporalParams(k=4))
    opened = features(first)
    assert all(np.isnan(opened.points[name]).all() for name in temporal_column_names(4))
    tiny = first.select(np.arange(2))
    columns = temporal_columns(second, tiny, TemporalParams(k=4))
    assert not np.isnan(columns["prev_knn_distance_1"]).any()
    assert np.isnan(columns["prev_knn_distance_2"]).all()
    assert np.isnan(columns["prev_knn_weight_3"]).all()
    np.testing.assert_allclose(columns["prev_knn_weight_0"] + columns["prev_knn_weight_1"], 1.0, rtol=1e-6)
    # the stream remembers frame t-1
    followed = features(second)
    assert_columns(
        {name: followed.points[name] for name in temporal_column_names(4)},
        brute_force(second, first, TemporalParams(k=4)),
    )
    assert TemporalFeatures(None)(second) is second


CONFIG = """
[dataset]
name = "temporal"
version = "1.0.0"

[defaults]
temporal = {temporal}

[[subsets]]
name = "yard"
kind = "moving"

[[recordings]]
subset = "yard"
name = "m1"
path = "raw/m1.scene"
reference = {{ path = "raw/m1_clean.scene" }}
"""


def write_dataset(root: Path, temporal: str) -> Path:
    raw = root / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    build_scene.write_scene(raw / "m1.scene", frames=5, seed=4, speed_m_s=0.5, rings=8, columns=128)
    build_scene.write_scene(
        raw / "m1_clean.scene", frames=5, seed=5, speed_m_s=0.5, dust_probability=0.0, rings=8, columns=128
    )
    path = root / "dataset.toml"
    path.write_text(CONFIG.format(temporal=temporal), encoding="utf-8")
    return path


def test_a_build_with_temporal_stores_the_columns(tmp_path: Path) -> None:
    config = write_dataset(tmp_path / "data", "{ k = 2, alpha_m = 0.2 }")
    result = build_dataset(config, tmp_path / "out", jobs=1, opener=build_scene.open_scene)
    assert result.ok, result.describe()
    frames = list(iter_frames(tmp_path / "out", "m1"))
    names = temporal_column_names(2)
    assert [name for name in frames[0].points if name.startswith("prev_")] == names
    assert all(np.isnan(frames[0].points[name]).all() for name in names)
    params = TemporalParams(k=2, alpha_m=0.2)
    assert not np.array_equal(frames[1].pose, frames[2].pose)  # the sensor moves
    for previous, frame in itertools.pairwise(frames):
        assert_columns({name: frame.points[name] for name in names}, brute_force(frame, previous, params))


def test_temporal_off_leaves_the_effective_config_as_it_was(tmp_path: Path) -> None:
    off = load_config(write_dataset(tmp_path / "off", "false")).recordings[0]
    on = load_config(write_dataset(tmp_path / "on", "true")).recordings[0]
    assert "temporal" not in off.effective()["params"]
    assert on.effective()["params"]["temporal"] == {"k": 3, "alpha_m": 0.1, "beta": 1.0}
    assert json.dumps(off.effective(), sort_keys=True) != json.dumps(on.effective(), sort_keys=True)


def test_temporal_k_is_bounded_by_the_store(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"defaults\.temporal"):
        load_config(write_dataset(tmp_path / "bad", "{ k = 9 }"))
