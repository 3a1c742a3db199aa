"""Opening bags cheaply: typestores reused across bags with the same definitions, standard definitions by hash."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dustdata.errors import BagError
from dustdata.formats.ros.bag_read import open_reader
from dustdata.formats.ros.bag_write import open_bag, ouster_points
from dustdata.formats.ros.decode import STANDARD_HASHES, definition_hash
from dustdata.formats.ros.messages import stamp_ns, typestore_for
from dustdata.formats.ros.wire import parse_odometry, parse_odometry_batch
from dustdata.sources.rosbag.source import BagSource

T0 = 1_700_000_000_000_000_000


def write_bag(path: Path, storage: str, *, odometry: int = 20) -> Path:
    """A small bag: two organized clouds, ``odometry`` poses, a static transform."""
    rows, columns = 4, 16
    x = np.full((rows, columns), 5.0, np.float32)
    y = np.tile(np.linspace(-1, 1, columns, dtype=np.float32), (rows, 1))
    z = np.tile(np.linspace(-0.5, 0.5, rows, dtype=np.float32)[:, None], (1, columns))
    t = np.zeros((rows, columns), np.uint32)
    with open_bag(path, storage) as bag:  # type: ignore[arg-type]
        bag.write_tf(T0, "base_link", "os_sensor", [0, 0, 0.5], [0, 0, 0, 1], static=True, receive_ns=T0)
        for index in range(odometry):
            when = T0 + index * 20_000_000
            bag.write_odometry("/odom", when, [0.1 * index, 0.0, 0.0], [0, 0, 0, 1], receive_ns=when + 1000)
        for index in range(2):
            stamp = T0 + 50_000_000 + index * 100_000_000
            cloud = ouster_points(x, y, z, t=t, intensity=10.0)
            bag.write_cloud("/ouster/points", stamp, cloud, frame_id="os_sensor", receive_ns=stamp + 5000, seq=index)
    return path


def test_standard_hashes_are_those_of_the_standard_definitions():
    for ros2 in (False, True):
        store = typestore_for(ros2=ros2)
        for (is_ros2, msgtype), expected in STANDARD_HASHES.items():
            if is_ros2 == ros2:
                assert definition_hash(store, msgtype, ros2=ros2) == expected, (ros2, msgtype)
    assert definition_hash(typestore_for(ros2=True), "no_msgs/msg/Missing", ros2=True) is None


@pytest.mark.parametrize("storage", ["rosbag1", "mcap", "sqlite3"])
def test_bags_with_the_same_definitions_share_a_typestore_and_read_the_same(tmp_path, storage):
    suffix = ".bag" if storage == "rosbag1" else ""
    first = write_bag(tmp_path / f"a{suffix}", storage)
    second = write_bag(tmp_path / f"b{suffix}", storage, odometry=30)
    with open_reader([first], "a") as reader_a, open_reader([second], "b") as reader_b:
        assert reader_a.typestore is reader_b.typestore
        connection = next(item for item in reader_b.connections if item.topic == "/odom")
        _, _, raw = next(iter(reader_b.messages(connections=[connection])))
        message = reader_b.deserialize(raw, connection.msgtype)
        assert message.pose.pose.position.x == 0.0
    other = "mcap" if storage == "rosbag1" else "rosbag1"
    third = write_bag(tmp_path / ("c.bag" if other == "rosbag1" else "c"), other)
    with open_reader([first], "a") as reader_a, open_reader([third], "c") as reader_c:
        assert reader_a.typestore is not reader_c.typestore
    frames = [list(BagSource(path, odometry_topic="/odom").frames("r")) for path in (first, second)]
    assert len(frames[0]) == len(frames[1]) == 2
    for mine, theirs in zip(*frames, strict=True):
        np.testing.assert_array_equal(mine.pose, theirs.pose)
        np.testing.assert_array_equal(mine.points["x"], theirs.points["x"])


def test_a_definition_whose_hash_the_bag_contradicts_is_a_one_line_error(tmp_path):
    good = write_bag(tmp_path / "good", "sqlite3")
    bad = write_bag(tmp_path / "bad", "sqlite3")
    metadata = bad / "metadata.yaml"
    text = metadata.read_text(encoding="utf-8")
    expected = STANDARD_HASHES[(True, "nav_msgs/msg/Odometry")]
    assert expected in text
    metadata.write_text(text.replace(expected, "RIHS01_" + "0" * 64), encoding="utf-8")
    BagSource(good, odometry_topic="/odom")  # its typestore is kept: the bad bag must not get it
    with pytest.raises(BagError) as failure:
        BagSource(bad, odometry_topic="/odom")
    message = str(failure.value)
    assert message.startswith(f"{bad}: cannot read bag:")
    assert "hash mismatch" in message
    assert "\n" not in message


def _odometry_raws(path: Path) -> tuple[list[bytes], bool]:
    with open_reader([path], str(path)) as reader:
        connections = [item for item in reader.connections if item.topic == "/odom"]
        return [bytes(raw) for _, _, raw in reader.messages(connections=connections)], reader.is2


@pytest.mark.parametrize("storage", ["rosbag1", "mcap"])
def test_odometry_batch_reads_what_the_per_message_parser_reads(tmp_path, storage):
    path = write_bag(tmp_path / ("o.bag" if storage == "rosbag1" else "o"), storage, odometry=7)
    raws, ros2 = _odometry_raws(path)
    batch = parse_odometry_batch(raws, ros2=ros2)
    assert batch is not None
    singles = [parse_odometry(raw, ros2=ros2) for raw in raws]
    assert all(single is not None for single in singles)
    assert batch.stamps_ns.tolist() == [stamp_ns(single.header.stamp) for single in singles if single]
    positions = [[s.pose.pose.position.x, s.pose.pose.position.y, s.pose.pose.position.z] for s in singles if s]
    assert batch.positions.tolist() == positions
    assert batch.orientations.tolist() == [
        [s.pose.pose.orientation.x, s.pose.pose.orientation.y, s.pose.pose.orientation.z, s.pose.pose.orientation.w]
        for s in singles
        if s
    ]
    assert (batch.frame_id, batch.child_frame_id) == ("odom", "base_link")
    assert parse_odometry_batch([*raws, raws[0][:-8]], ros2=ros2) is None  # another length
    assert parse_odometry_batch([b"\0\1\0\0"], ros2=True) is None  # does not parse


def test_odometry_of_several_layouts_reads_message_by_message_to_the_same_trajectory(tmp_path):
    paths = {}
    for name, children in (("one", ["base_link"] * 20), ("mixed", ["base_link", "base_link"] * 10)):
        path = tmp_path / name
        with open_bag(path, "mcap") as bag:
            bag.write_tf(T0, "base_link", "os_sensor", [0, 0, 0.5], [0, 0, 0, 1], static=True, receive_ns=T0)
            for index, child in enumerate(children):
                when = T0 + index * 20_000_000
                frame = "odom" if name == "one" or index % 2 else "/odom"  # a second layout: another frame id
                bag.write_odometry(
                    "/odom",
                    when,
                    [0.1 * index, 0, 0],
                    [0, 0, 0, 1],
                    frame_id=frame,
                    child_frame_id=child,
                    receive_ns=when + 1000,
                )
            bag.write_cloud(
                "/ouster/points",
                T0 + 50_000_000,
                ouster_points(
                    np.full((2, 4), 5.0, np.float32),
                    np.zeros((2, 4), np.float32),
                    np.zeros((2, 4), np.float32),
                    t=np.zeros((2, 4), np.uint32),
                ),
                frame_id="os_sensor",
                receive_ns=T0 + 50_000_000,
            )
        paths[name] = path
    raws, ros2 = _odometry_raws(paths["mixed"])
    assert parse_odometry_batch(raws, ros2=ros2) is None
    one, mixed = (BagSource(paths[name], odometry_topic="/odom").trajectory for name in ("one", "mixed"))
    assert one is not None
    assert mixed is not None
    np.testing.assert_array_equal(one.trajectory.times_ns, mixed.trajectory.times_ns)
    np.testing.assert_array_equal(
        one.trajectory.pose_at(one.trajectory.times_ns), mixed.trajectory.pose_at(one.trajectory.times_ns)
    )
    assert (
        (one.clock_offset_ns, one.base_to_sensor)
        == (mixed.clock_offset_ns, mixed.base_to_sensor)
        == (-1000, "tf_static")
    )
