"""The uchile-mini preset end to end: dust shares, the config, the bags, and decoding against the truth."""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rosbags.highlevel import AnyReader

from dustdata.dataset.config import load_config
from dustdata.frame import LABEL_DUST
from dustdata.simulate.presets import get_preset
from dustdata.simulate.writer import simulate
from dustdata.sources import open_source

PRESET = get_preset("uchile-mini")
CLOUD_TOPICS = ("/ouster/points", "/ouster/points2")
OUSTER_FIELDS = {
    "x": 0,
    "y": 4,
    "z": 8,
    "intensity": 16,
    "t": 20,
    "reflectivity": 24,
    "ring": 26,
    "ambient": 28,
    "range": 32,
}


@pytest.fixture(scope="module")
def mini(tmp_path_factory: pytest.TempPathFactory):
    """uchile-mini with seed 0 (about 750 MB, removed afterwards)."""
    root = tmp_path_factory.mktemp("mini") / "sim"
    yield root, simulate(root, seed=0)
    shutil.rmtree(root, ignore_errors=True)


def truth_keys(path: Path, frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    table = pq.read_table(path)
    frame = table.column("frame").to_numpy().astype(np.int64)
    keep = np.ones(len(frame), dtype=bool) if frames is None else frame < frames
    ring, column, echo = (table.column(name).to_numpy().astype(np.int64)[keep] for name in ("ring", "column", "echo"))
    keys = (frame[keep] << 32) | (ring << 16) | (column << 1) | echo
    return keys, table.column("label").to_numpy()[keep]


def test_dust_share_of_every_subset_is_in_the_uchile_dust_range(mini) -> None:
    _, report = mini
    subsets = report.subsets()
    assert set(subsets) == {subset.name for subset in PRESET.subsets}
    for name, row in subsets.items():
        assert 0.03 <= row["dust_share"] <= 0.12, (name, row["dust_share"])
        assert 2 <= row["recordings"] <= 4


def test_config_builds_the_recordings_and_lead_ins_are_dust_free(mini) -> None:
    root, report = mini
    config = load_config(root / "dataset.toml")
    assert config.name == "UCHILE-Dust-sim"
    dusty = {recording.name for recording in report.recordings if not recording.clean}
    assert {recording.name for recording in config.recordings} == dusty
    by_name = {recording.name: recording for recording in report.recordings}
    separate = 0
    for recording in config.recordings:
        assert recording.source.path.exists()
        assert recording.truth is not None
        assert recording.truth.is_file()
        keys, labels = truth_keys(recording.truth)
        frames = (keys >> 32).astype(np.int64)
        if recording.reference.path == recording.source.path:
            reference_frames = range(by_name[recording.name].sweeps)[recording.reference.selection()]
            assert len(reference_frames) >= 5
            assert not labels[np.isin(frames, list(reference_frames))].any()
            assert labels[frames >= reference_frames[-1] + 1].any()
        else:
            separate += 1
            assert recording.reference.path.exists()
            assert recording.reference.path != recording.source.path
    assert separate >= 4


def test_decoded_recordings_hold_exactly_the_truth_returns(mini) -> None:
    root, _ = mini
    config = load_config(root / "dataset.toml")
    checked = set()
    for recording in config.recordings:
        path = recording.source.path
        kind = path.suffix if path.is_file() else next(item.suffix for item in path.iterdir() if item.suffix != ".yaml")
        if kind in checked and recording.subset != "interior-2":  # interior-2 has the OS0-128
            continue
        checked.add(kind)
        source = open_source(recording.source.path, meta=recording.source.meta, **dict(recording.source.topics))
        frames = list(itertools.islice(source.frames(recording.name), 6))
        assert [frame.frame for frame in frames] == list(range(6))
        points = {name: np.concatenate([frame.points[name] for frame in frames]) for name in ("ring", "column", "echo")}
        index = np.concatenate([np.full(frame.n_points, frame.frame, dtype=np.int64) for frame in frames])
        keys = (index << 32) | (points["ring"].astype(np.int64) << 16) | (points["column"].astype(np.int64) << 1)
        keys |= points["echo"].astype(np.int64)
        expected, _ = truth_keys(recording.truth, frames=6)
        assert np.array_equal(np.sort(keys), np.sort(expected)), recording.name
    assert {".pcap", ".bag", ".mcap", ".db3"} <= checked


def _stamps(reader: AnyReader, topic: str) -> np.ndarray:
    connections = [connection for connection in reader.connections if connection.topic == topic]
    stamps = []
    for connection, _, raw in reader.messages(connections=connections):
        message = reader.deserialize(raw, connection.msgtype)
        header = message.transforms[0].header if topic.startswith("/tf") else message.header
        stamps.append(header.stamp.sec * 1_000_000_000 + header.stamp.nanosec)
    return np.asarray(stamps, dtype=np.int64)


@pytest.mark.parametrize("name", ["caren-r01", "caren-r02", "caren-r03"])
def test_bags_hold_the_advertised_topics_and_rates(mini, name: str) -> None:
    root, report = mini
    spec = PRESET.recording(name)
    recording = next(item for item in report.recordings if item.name == name)
    path = root / recording.path
    if spec.raw_format == "rosbag1":
        assert path.suffix == ".bag"
    else:
        suffix = ".mcap" if spec.raw_format == "mcap" else ".db3"
        assert any(item.suffix == suffix for item in path.iterdir())
    with AnyReader([path]) as reader:
        types = {topic: info.msgtype for topic, info in reader.topics.items()}
        assert types == {
            "/ouster/points": "sensor_msgs/msg/PointCloud2",
            "/ouster/points2": "sensor_msgs/msg/PointCloud2",
            "/odom": "nav_msgs/msg/Odometry",
            "/tf": "tf2_msgs/msg/TFMessage",
            "/tf_static": "tf2_msgs/msg/TFMessage",
            "/ouster/metadata": "std_msgs/msg/String",
        }
        counts = {topic: info.msgcount for topic, info in reader.topics.items()}
        assert counts["/ouster/points"] == counts["/ouster/points2"] == recording.sweeps
        clouds = _stamps(reader, "/ouster/points")
        odometry = _stamps(reader, "/odom")
        assert np.allclose(np.diff(clouds), 100_000_000, rtol=1e-3)
        assert np.allclose(np.diff(odometry), 20_000_000, rtol=1e-3)
        assert odometry[0] < clouds[0]
        assert odometry[-1] > clouds[-1] + 100_000_000
        assert len(_stamps(reader, "/tf")) == len(odometry)
        connections = [connection for connection in reader.connections if connection.topic in CLOUD_TOPICS]
        for connection, _, raw in itertools.islice(reader.messages(connections=connections), 2):
            cloud = reader.deserialize(raw, connection.msgtype)
            assert (cloud.height, cloud.width, cloud.point_step) == (32, 512, 48)
            assert {field.name: field.offset for field in cloud.fields} == OUSTER_FIELDS
            assert cloud.header.frame_id == "os_sensor"
        static = [
            reader.deserialize(raw, connection.msgtype)
            for connection, _, raw in reader.messages(
                connections=[connection for connection in reader.connections if connection.topic == "/tf_static"]
            )
        ]
        transform = static[0].transforms[0]
        assert (transform.header.frame_id, transform.child_frame_id) == ("base_link", "os_sensor")
    trajectory = pq.read_table(root / "truth" / f"{name.replace('-', '_')}_trajectory.parquet")
    assert trajectory.schema.names == ["t_ns", "x", "y", "z", "qx", "qy", "qz", "qw"]
    t_ns = trajectory.column("t_ns").to_numpy()
    assert t_ns[0] <= clouds[0]
    assert t_ns[-1] >= clouds[-1] + 100_000_000
    quaternion = np.stack([trajectory.column(name).to_numpy() for name in ("qx", "qy", "qz", "qw")], axis=1)
    assert np.allclose(np.linalg.norm(quaternion, axis=1), 1.0)
    # odometry: moving, with a twist, drifting from (but close to) the true trajectory
    with AnyReader([path]) as reader:
        connections = [connection for connection in reader.connections if connection.topic == "/odom"]
        messages = [reader.deserialize(raw, connection.msgtype) for connection, _, raw in reader.messages(connections)]
    last = messages[-1]
    assert last.twist.twist.linear.x > 0.3
    true_x = np.interp(odometry[-1], t_ns, trajectory.column("x").to_numpy())
    true_y = np.interp(odometry[-1], t_ns, trajectory.column("y").to_numpy())
    drift = np.hypot(last.pose.pose.position.x - true_x, last.pose.pose.position.y - true_y)
    assert 1e-4 < drift < 0.5
    assert np.hypot(true_x, true_y) > 2.0


def test_reference_recordings_see_the_same_scene_without_dust(mini) -> None:
    root, report = mini
    clean = next(item for item in report.recordings if item.name == "int1-clean")
    dusty = next(item for item in report.recordings if item.name == "int1-r03")
    assert clean.dust == 0
    assert dusty.dust > 0
    clean_keys, _ = truth_keys(root / "truth" / "int1_clean.parquet", frames=1)
    dusty_keys, dusty_labels = truth_keys(root / "truth" / "int1_r03.parquet", frames=1)
    overlap = np.isin(dusty_keys[dusty_labels != LABEL_DUST], clean_keys).mean()
    assert overlap > 0.97  # same sensor, same scene: the same pixels return
