"""BagSource on the shared real bags and on generated bags of a known trajectory (ROS 1, sqlite3, MCAP)."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from dustdata.build.ingest import ingest_recording
from dustdata.cli import cli
from dustdata.errors import BagError, OdometryError
from dustdata.formats.ros.bag_read import open_reader
from dustdata.formats.ros.bag_write import open_bag, ouster_points
from dustdata.formats.ros.wire import WIRE_PARSERS, parse_pointcloud2, same_message
from dustdata.frame import UNKNOWN_INDEX
from dustdata.poses import Trajectory, pose_matrix
from dustdata.sources import open_source
from dustdata.sources.rosbag.source import BagSource

ROSBAG = Path(__file__).resolve().parents[2] / "shared" / "data" / "rosbag"
LUMINAR = ROSBAG / "luminar_pointcloud2_odom.bag"
PACKETS = ROSBAG / "ouster_512x10_packets.bag"
ODOMETRY_IMU = ROSBAG / "odometry_imu.bag"

# Vendor reference for ouster_512x10_packets.bag, made once by hand with ouster-sdk 1.0.1
# (/work/ouster-venv): the bag's /os_node0/lidar_packets fed to core.ScanBatcher with the
# metadata from /os_node0/metadata, RANGE destaggered with core.destagger. One complete
# sweep; these are its frame id, count of nonzero ranges, range sum (mm) and
# sum(range * (row * 512 + column)) over the destaggered image.
VENDOR_SWEEPS = 1
VENDOR_FRAME_ID = 1798
VENDOR_NONZERO = 28751
VENDOR_RANGE_SUM = 31513672
VENDOR_WEIGHTED_SUM = 1037748580792

LUMINAR_COUNTS = [35707, 36055, 36267, 36457, 36336]

T0 = 1_700_000_000_000_000_000
AXIS = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])
BASE_TO_SENSOR = pose_matrix([0.2, 0.0, 0.5], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
ROWS, COLUMNS, N_FRAMES = 8, 64, 10
SWEEP_NS = 100_000_000


def base_pose(times_ns):
    """odom <- base_link: constant velocity and rotation rate (lerp + SLERP reproduce it exactly)."""
    tau = (np.asarray(times_ns, dtype=np.int64) - T0).astype(np.float64) / 1e9
    angle = 0.3 + 0.8 * tau
    quaternion = np.concatenate([np.sin(angle / 2)[:, None] * AXIS, np.cos(angle / 2)[:, None]], axis=1)
    return np.array([2.0, -1.0, 0.5]) + tau[:, None] * np.array([1.0, 0.5, 0.1]), quaternion


def sensor_pose(times_ns):
    return pose_matrix(*base_pose(times_ns)) @ BASE_TO_SENSOR


def scan(stamp_ns):
    """A 100 ms sweep of a static cylinder wall (radius 15 m) by the moving sensor: sensor and world points."""
    column_offsets = np.arange(COLUMNS, dtype=np.int64) * (SWEEP_NS // COLUMNS)
    poses = sensor_pose(stamp_ns + column_offsets)
    azimuth = 2 * np.pi * (1 - np.arange(COLUMNS) / COLUMNS)
    elevation = np.deg2rad(np.linspace(20, -20, ROWS))
    direction = np.stack(
        [
            np.cos(elevation)[:, None] * np.cos(azimuth)[None],
            np.cos(elevation)[:, None] * np.sin(azimuth)[None],
            np.broadcast_to(np.sin(elevation)[:, None], (ROWS, COLUMNS)),
        ],
        axis=-1,
    )
    world_direction = np.einsum("cij,rcj->rci", poses[:, :3, :3], direction)
    origin = np.broadcast_to(poses[:, :3, 3], world_direction.shape)
    a = (world_direction[..., :2] ** 2).sum(-1)
    b = 2 * (origin[..., :2] * world_direction[..., :2]).sum(-1)
    c = (origin[..., :2] ** 2).sum(-1) - 15.0**2
    distance = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    sensor = (distance[..., None] * direction).astype(np.float32)
    world = origin + distance[..., None] * world_direction
    t = np.broadcast_to(column_offsets[None], (ROWS, COLUMNS))
    return sensor, world, t


def write_moving_bag(
    path,
    storage="rosbag1",
    *,
    odometry="odometry",
    odometry_span_s=(0.0, 1.3),
    dual=True,
    stamp_offset_ns=0,
):
    """A bag of N_FRAMES organized ouster-style clouds (+ second return), odometry at 50 Hz, static tf."""
    messages = []
    stamps = T0 + 100_000_000 + np.arange(N_FRAMES, dtype=np.int64) * SWEEP_NS
    worlds = []
    for index, stamp in enumerate(stamps):
        sensor, world, t = scan(int(stamp))
        first = ouster_points(sensor[..., 0], sensor[..., 1], sensor[..., 2], t=t, intensity=100.0)
        first[0, 3]["x"] = np.nan
        first[2, 5]["range"] = 0
        keep = np.ones((ROWS, COLUMNS), bool)
        keep[0, 3] = keep[2, 5] = False
        worlds.append(world[keep])
        lidar_stamp = int(stamp) + stamp_offset_ns
        receive = int(stamp) + 3_000_000
        messages.append((receive, "cloud", ("/ouster/points", lidar_stamp, first, index)))
        if dual:
            second = first.copy()
            second["intensity"] = 7.0
            second["x"][:, 1::2] = np.nan
            messages.append((receive + 1000, "cloud", ("/ouster/points2", lidar_stamp, second, index)))
    odometry_times = T0 + np.rint(np.arange(*odometry_span_s, 0.02) * 1e9).astype(np.int64)
    translations, quaternions = base_pose(odometry_times)
    for when, translation, quaternion in zip(odometry_times, translations, quaternions, strict=True):
        messages.append((int(when) + 1_000_000, odometry, (int(when), translation, quaternion)))
    with open_bag(path, storage) as bag:
        t, q = BASE_TO_SENSOR[:3, 3], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
        bag.write_tf(T0 - 1, "base_link", "os_sensor", t, q, static=True, receive_ns=T0 - 1)
        for receive, kind, args in sorted(messages, key=lambda item: item[0]):
            if kind == "cloud":
                topic, stamp, cloud, seq = args
                bag.write_cloud(topic, stamp, cloud, frame_id="os_sensor", receive_ns=receive, seq=seq)
            elif kind == "odometry":
                bag.write_odometry("/odom", args[0], args[1], args[2], receive_ns=receive)
            else:
                bag.write_tf(args[0], "odom", "base_link", args[1], args[2], receive_ns=receive)
    return stamps, worlds


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    made = {}
    for storage, name in (("rosbag1", "moving.bag"), ("sqlite3", "moving_sqlite"), ("mcap", "moving_mcap")):
        made[storage] = (root / name, *write_moving_bag(root / name, storage))
    made["tf"] = (root / "tf.bag", *write_moving_bag(root / "tf.bag", odometry="tf", dual=False))
    return made


# ---------------------------------------------------------------- real bags


def test_luminar_bag_yields_five_frames_with_absolute_point_times():
    source = BagSource(LUMINAR, odometry_topic="none")
    frames = list(source.frames("luminar"))
    assert [frame.n_points for frame in frames] == LUMINAR_COUNTS
    assert [frame.frame for frame in frames] == list(range(5))
    assert [frame.frame_id for frame in frames] == list(range(10828, 10833))
    with open_reader([LUMINAR], str(LUMINAR)) as reader:
        connections = [c for c in reader.connections if c.topic == "/luminar_pointcloud"]
        stamps = [
            reader.deserialize(raw, c.msgtype).header.stamp for c, _, raw in reader.messages(connections=connections)
        ]
    for frame, stamp in zip(frames, stamps, strict=True):
        stamp_ns = stamp.sec * 10**9 + stamp.nanosec
        # Luminar stamps the end of the sweep; per-point time_sec/time_nsec are absolute.
        assert frame.t_end_ns == stamp_ns
        assert 80_000_000 < stamp_ns - frame.t_start_ns < 100_000_000
        assert frame.coord_frame == "luminar_lidar"
        assert frame.attrs["pose"] == "none"
        assert set(frame.points["ring"]) == {UNKNOWN_INDEX}
        assert len(np.unique(frame.points["t_ns"])) > 10_000
        np.testing.assert_array_equal(frame.pose, np.eye(4))


NO_MOUNT = "no static transform base_link -> luminar_lidar in /tf_static or the config; assuming identity"


def test_luminar_bag_clocks_differ_and_the_error_offers_receive_time():
    with pytest.warns(UserWarning, match=NO_MOUNT):
        source = BagSource(LUMINAR)
    with pytest.raises(OdometryError, match=r"different clocks.*--time-source receive"):
        list(source.frames("luminar"))
    # On the receive clock the odometry (recorded 7 s later) does not cover the lidar at all.
    with pytest.warns(UserWarning, match=NO_MOUNT):
        source = BagSource(LUMINAR, time_source="receive")
    with pytest.raises(OdometryError, match="no lidar frame lies within the odometry span"):
        list(source.frames("luminar"))


def test_packet_bag_matches_the_vendor_decoder():
    frames = list(BagSource(PACKETS).frames("packets"))
    assert len(frames) == VENDOR_SWEEPS
    frame = frames[0]
    assert frame.frame_id == VENDOR_FRAME_ID
    assert frame.complete
    assert frame.n_points == VENDOR_NONZERO
    range_mm = frame.points["range_mm"].astype(np.int64)
    assert int(range_mm.sum()) == VENDOR_RANGE_SUM
    index = frame.points["ring"].astype(np.int64) * 512 + frame.points["column"]
    assert int((range_mm * index).sum()) == VENDOR_WEIGHTED_SUM
    assert frame.attrs["topic"] == "/os_node0/lidar_packets"


def test_packet_bag_on_receive_time_lands_in_the_bag_span():
    frame = next(iter(BagSource(PACKETS, time_source="receive").frames("p")))
    with open_reader([PACKETS], "p") as reader:
        start, end = reader.start_time, reader.end_time
    assert start - SWEEP_NS <= frame.t_start_ns < frame.t_end_ns <= end
    assert frame.t_end_ns - frame.t_start_ns == int(frame.points["t_ns"].max() - frame.points["t_ns"].min())


def test_odometry_imu_bag_interpolates_held_out_samples():
    with open_reader([ODOMETRY_IMU], "imu") as reader:
        connections = [c for c in reader.connections if c.topic == "/jackal_velocity_controller/odom"]
        rows = []
        for c, _, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, c.msgtype)
            pose = message.pose.pose
            stamp = message.header.stamp.sec * 10**9 + message.header.stamp.nanosec
            rows.append((stamp, pose.position.x, pose.position.y, pose.position.z, pose.orientation.x,
                         pose.orientation.y, pose.orientation.z, pose.orientation.w))  # fmt: skip
    samples = np.array(rows, dtype=np.float64)
    times = np.array([row[0] for row in rows], dtype=np.int64)
    assert len(times) == 3060
    fitted = Trajectory.from_arrays(times[::2], samples[::2, 1:4], samples[::2, 4:], origin="imu")
    held_out = times[1:-1:2]
    poses = fitted.pose_at(held_out)
    truth = pose_matrix(samples[1:-1:2, 1:4], samples[1:-1:2, 4:])
    position_error = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    cos_angle = (np.einsum("nij,nij->n", poses[:, :3, :3], truth[:, :3, :3]) - 1) / 2
    angle_error = np.arccos(np.clip(cos_angle, -1, 1))
    travelled = np.linalg.norm(np.diff(samples[:, 1:4], axis=0), axis=1).sum()
    assert travelled > 1.0  # the robot really moves
    assert position_error.max() < 0.005
    assert angle_error.max() < 0.005


def test_bag_without_point_clouds_lists_its_topics(tmp_path):
    with pytest.raises(BagError, match=r"no point clouds.*/jackal_velocity_controller/odom \(nav_msgs/msg/Odometry\)"):
        BagSource(ODOMETRY_IMU)
    with pytest.raises(BagError):
        ingest_recording(ODOMETRY_IMU, tmp_path / "store")
    assert not (tmp_path / "store").exists()


# ---------------------------------------------------------------- generated bags


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap", "tf"])
def test_generated_bag_poses_match_the_trajectory(bags, storage):
    path, stamps, _ = bags[storage]
    source = open_source(path)
    frames = list(source.frames("moving"))
    assert len(frames) == N_FRAMES
    assert [frame.t_start_ns for frame in frames] == stamps.tolist()
    assert [frame.frame_id for frame in frames] == list(range(N_FRAMES))  # ROS 1 seq, ROS 2 message index
    truth = sensor_pose(stamps)
    for frame, expected in zip(frames, truth, strict=True):
        assert frame.attrs["pose"] == ("tf" if storage == "tf" else "odometry")
        assert frame.attrs["base_to_sensor"] == "tf_static"
        assert frame.coord_frame == "os_sensor"
        np.testing.assert_allclose(frame.pose[:3, 3], expected[:3, 3], atol=1e-6)
        rotation_error = np.linalg.norm(frame.pose[:3, :3] - expected[:3, :3])
        assert rotation_error < 1e-6
        assert frame.t_end_ns == frame.t_start_ns + (COLUMNS - 1) * (SWEEP_NS // COLUMNS)


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap"])
def test_generated_dual_return_pairs_by_stamp(bags, storage):
    path, _, worlds = bags[storage]
    frames = list(BagSource(path).frames("moving"))
    for frame, world in zip(frames, worlds, strict=True):
        echo = frame.points["echo"]
        first, second = echo == 0, echo == 1
        assert first.sum() == len(world)
        assert second.sum() == ROWS * COLUMNS // 2  # odd columns of the second return are NaN
        assert frame.attrs["second_return"] == "paired"
        assert set(frame.points["intensity"][second]) == {7.0}
        assert set(frame.points["column"][second] % 2) == {0}
        ring, column = frame.points["ring"][first], frame.points["column"][first]
        assert ring.max() == ROWS - 1
        assert column.max() == COLUMNS - 1


def test_bare_mcap_and_split_rosbag1_read_the_same(bags, tmp_path):
    path, stamps, _ = bags["mcap"]
    bare = next(path.glob("*.mcap"))
    assert [frame.t_start_ns for frame in BagSource(bare).frames("m")] == stamps.tolist()
    split = tmp_path / "split"
    split.mkdir()
    early = write_moving_bag(split / "a_0.bag", dual=False, odometry_span_s=(0.0, 0.65))[0]
    assert len(early) == N_FRAMES
    shutil.copy(bags["rosbag1"][0], split / "b_1.bag")
    source = BagSource(split, points_topic="/ouster/points", odometry_topic="none")
    assert len(source.input_files()) == 2
    assert len(list(source.frames("s"))) == 2 * N_FRAMES  # the clouds of both files


def test_deskew_recovers_the_static_scene(bags):
    path, _, worlds = bags["rosbag1"]
    frames = list(BagSource(path, deskew=True).frames("moving"))
    raw = list(BagSource(path).frames("moving"))
    for frame, plain, world in zip(frames, raw, worlds, strict=True):
        first = frame.points["echo"] == 0
        xyz = np.stack([frame.points[a][first] for a in "xyz"], axis=1).astype(np.float64)
        in_world = xyz @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        assert np.linalg.norm(in_world - world, axis=1).max() < 0.01
        plain_xyz = np.stack([plain.points[a][first] for a in "xyz"], axis=1).astype(np.float64)
        skewed = plain_xyz @ plain.pose[:3, :3].T + plain.pose[:3, 3]
        assert np.linalg.norm(skewed - world, axis=1).max() > 0.2
        assert frame.attrs["deskewed"] == "true"
    with pytest.raises(OdometryError, match="deskew needs odometry"):
        BagSource(path, deskew=True, odometry_topic="none")


def test_odometry_shorter_than_the_lidar_drops_frames_or_fails_strict(tmp_path):
    path = tmp_path / "short.bag"
    stamps, _ = write_moving_bag(path, dual=False, odometry_span_s=(0.0, 0.62))
    covered = stamps[stamps <= T0 + 600_000_000]
    with pytest.warns(UserWarning, match=f"dropped {N_FRAMES - len(covered)} frames outside the odometry span"):
        frames = list(BagSource(path).frames("short"))
    assert [frame.t_start_ns for frame in frames] == covered.tolist()
    assert [frame.frame for frame in frames] == list(range(len(covered)))
    with pytest.raises(OdometryError, match="outside the odometry span"):
        ingest_recording(path, tmp_path / "store", strict=True)
    assert not (tmp_path / "store").exists()
    late = tmp_path / "late.bag"
    write_moving_bag(late, dual=False, odometry_span_s=(1.5, 2.0))
    with pytest.raises(OdometryError, match="no lidar frame lies within the odometry span"):
        list(BagSource(late).frames("late"))


def test_lidar_on_another_clock_is_detected_and_receive_time_recovers(tmp_path):
    path = tmp_path / "boot_clock.bag"
    boot_offset = -(T0 - 5_000_000_000)  # sensor time since boot: ~5 s
    write_moving_bag(path, dual=False, stamp_offset_ns=boot_offset)
    with pytest.raises(OdometryError, match=r"different clocks .*--time-source receive"):
        list(BagSource(path).frames("b"))
    frames = list(BagSource(path, time_source="receive").frames("b"))
    assert len(frames) == N_FRAMES
    assert all(frame.attrs["time_source"] == "receive" for frame in frames)


def test_missing_odometry_topic_and_unknown_topics_are_named(bags):
    path = bags["rosbag1"][0]
    with pytest.raises(BagError, match=r"no topic '/nope' for odometry; topics: .*/odom \(nav_msgs/msg/Odometry\)"):
        BagSource(path, odometry_topic="/nope")
    with pytest.raises(BagError, match=r"topic /odom is nav_msgs/msg/Odometry, not usable as the lidar data"):
        BagSource(path, points_topic="/odom")


def test_corrupt_bag_fails_cleanly(bags, tmp_path):
    data = bags["rosbag1"][0].read_bytes()
    broken = tmp_path / "broken.bag"
    broken.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError, match=r"broken.bag: cannot read bag"):
        ingest_recording(broken, tmp_path / "store")
    garbled = tmp_path / "garbled.bag"
    middle = bytearray(data)
    middle[4110 : 4110 + 64] = bytes(64)  # the first chunk's record header
    garbled.write_bytes(bytes(middle))
    with pytest.raises(BagError, match=r"garbled\.bag"):
        ingest_recording(garbled, tmp_path / "store2")
    assert not (tmp_path / "store").exists()
    assert not (tmp_path / "store2").exists()


def _packet_bag_without_definitions(tmp_path, packet_type):
    path = tmp_path / packet_type.split("/")[0]
    with open_reader([PACKETS], "p") as reader:
        items = [
            (c.topic, t, reader.deserialize(raw, c.msgtype))
            for c, t, raw in reader.messages()
            if c.topic != "/os_node0/imu_packets"
        ]
    with open_bag(path, "sqlite3") as bag:
        if packet_type not in bag.typestore.fielddefs:
            from rosbags.typesys import get_types_from_msg

            bag.typestore.register(get_types_from_msg("uint8[] buf", packet_type))
        for topic, receive, message in items:
            if topic.endswith("metadata"):
                bag.write_string(topic, receive, message.data)
            else:
                packet = bag.typestore.types[packet_type](buf=message.buf)
                bag.write(topic, packet_type, packet, receive)
    database = next(path.glob("*.db3"))
    with sqlite3.connect(database) as connection:
        connection.execute("DELETE FROM message_definitions")
    return path


def test_packet_type_without_definition_uses_the_shipped_one(tmp_path):
    path = _packet_bag_without_definitions(tmp_path, "ouster_ros/msg/PacketMsg")
    frames = list(BagSource(path).frames("p"))
    assert [frame.n_points for frame in frames] == [VENDOR_NONZERO]


def test_unknown_message_type_without_definition_is_an_error(tmp_path):
    path = _packet_bag_without_definitions(tmp_path, "acme_msgs/msg/PacketMsg")
    with pytest.raises(BagError, match=r"acme_msgs/msg/PacketMsg with no definition in the bag"):
        ingest_recording(path, tmp_path / "store")
    assert not (tmp_path / "store").exists()


def test_cli_info_and_ingest_write_poses(bags, tmp_path):
    path, stamps, _ = bags["sqlite3"]
    runner = CliRunner()
    info = runner.invoke(cli, ["info", str(path)])
    assert info.exit_code == 0, info.output
    assert "/ouster/points2" in info.output
    assert "nav_msgs/msg/Odometry" in info.output
    assert "odometry: odometry on /odom" in info.output
    out = tmp_path / "store"
    result = runner.invoke(cli, ["ingest", str(path), "--out", str(out)])
    assert result.exit_code == 0, result.output
    table = pq.read_table(out / "frames.parquet").to_pylist()
    assert [row["t_start_ns"] for row in table] == stamps.tolist()
    poses = np.array([row["pose"] for row in table]).reshape(-1, 4, 4)
    np.testing.assert_allclose(poses, sensor_pose(stamps), atol=1e-6)


def test_cli_bag_options_reach_the_source(tmp_path):
    runner = CliRunner()
    with pytest.warns(UserWarning, match=NO_MOUNT):
        failed = runner.invoke(cli, ["ingest", str(LUMINAR), "--out", str(tmp_path / "a")])
    assert isinstance(failed.exception, OdometryError)
    assert not (tmp_path / "a").exists()
    out = tmp_path / "b"
    result = runner.invoke(cli, ["ingest", str(LUMINAR), "--out", str(out), "--odometry-topic", "none"])
    assert result.exit_code == 0, result.output
    rows = pq.read_table(out / "frames.parquet").to_pylist()
    assert [row["n_points"] for row in rows] == LUMINAR_COUNTS
    strict = runner.invoke(cli, ["info", str(LUMINAR), "--strict"])
    assert isinstance(strict.exception, OdometryError)
    assert "no static transform base_link -> luminar_lidar" in str(strict.exception)


def test_unorganized_cloud_gets_ring_and_column_from_the_metadata_topic(tmp_path):
    stem = "OS-0-128-U1_v2.3.0_1024x10"
    ouster = ROSBAG.parent / "ouster"
    frame = next(iter(open_source(ouster / f"{stem}.pcap").frames("r", keep_partial=True)))
    p = frame.points
    cloud = ouster_points(p["x"], p["y"], p["z"], range_mm=p["range_mm"], ring=0)[["x", "y", "z", "range"]]
    path = tmp_path / "flat.bag"
    with open_bag(path) as bag:
        bag.write_string("/ouster/metadata", T0, (ouster / f"{stem}.json").read_text())
        bag.write_cloud("/ouster/points", T0, cloud, receive_ns=T0 + 1)
    (decoded,) = BagSource(path).frames("flat")
    assert decoded.n_points == frame.n_points
    assert np.mean(decoded.points["ring"] == p["ring"]) == 1.0
    assert np.mean(decoded.points["column"] == p["column"]) > 0.9999
    assert "sensor: OS-0-128" in BagSource(path).describe()


def test_configured_base_to_sensor_replaces_tf_static(bags):
    path, stamps, _ = bags["rosbag1"]
    mount = pose_matrix([0, 0, 1.5], [0, 0, 0, 1])
    frames = list(BagSource(path, base_to_sensor=mount).frames("m"))
    assert {frame.attrs["base_to_sensor"] for frame in frames} == {"config"}
    expected = pose_matrix(*base_pose(stamps)) @ mount
    np.testing.assert_allclose(np.array([frame.pose for frame in frames]), expected, atol=1e-6)


@pytest.mark.parametrize("storage", ["luminar", "rosbag1", "sqlite3", "mcap"])
def test_wire_parsed_clouds_equal_the_generic_deserializer(bags, storage):
    path = LUMINAR if storage == "luminar" else bags[storage][0]
    with open_reader([path], str(path)) as reader:
        connections = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        checked = 0
        for connection, _, raw in reader.messages(connections=connections):
            wire = parse_pointcloud2(raw, ros2=reader.is2)
            assert wire is not None
            assert same_message(wire, reader.deserialize(raw, connection.msgtype))
            assert parse_pointcloud2(raw[: len(raw) // 2], ros2=reader.is2) is None
            checked += 1
    assert checked >= 5


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap"])
def test_open_bag_leaves_nothing_behind_on_failure(tmp_path, storage):
    path = tmp_path / ("failed.bag" if storage == "rosbag1" else "failed")

    def fail_while_writing():
        with open_bag(path, storage) as bag:
            bag.write_odometry("/odom", T0, [0, 0, 0], [0, 0, 0, 1])
            raise RuntimeError("simulated failure")

    with pytest.raises(RuntimeError, match="simulated failure"):
        fail_while_writing()
    assert list(tmp_path.iterdir()) == []
    with open_bag(path, storage) as bag:
        bag.write_odometry("/odom", T0, [0, 0, 0], [0, 0, 0, 1])
    assert sorted(item.name for item in tmp_path.iterdir()) == [path.name]


def test_ambiguous_topics_ask_for_a_choice(tmp_path):
    path = tmp_path / "two.bag"
    cloud = ouster_points(np.ones((2, 4)), np.ones((2, 4)), np.ones((2, 4)))
    with open_bag(path) as bag:
        bag.write_cloud("/left/cloud", T0, cloud)
        bag.write_cloud("/right/cloud", T0, cloud)
        bag.write_odometry("/odom_a", T0, [0, 0, 0], [0, 0, 0, 1])
        bag.write_odometry("/odom_b", T0, [0, 0, 0], [0, 0, 0, 1])
    with pytest.raises(BagError, match=r"several point cloud topics \(/left/cloud, /right/cloud\).*--points-topic"):
        BagSource(path)
    with pytest.raises(BagError, match=r"several odometry topics \(/odom_a, /odom_b\).*--odometry-topic"):
        BagSource(path, points_topic="/left/cloud")
    source = BagSource(path, points_topic="/right/cloud", odometry_topic="none")
    assert source.plan.second_return is None
    assert [frame.n_points for frame in source.frames("two")] == [8]


def test_cloud_with_inconsistent_layout_fails_mid_stream_and_writes_nothing(tmp_path):
    path = tmp_path / "bad_cloud.bag"
    cloud = ouster_points(np.ones((2, 4)), np.ones((2, 4)), np.ones((2, 4)))
    with open_bag(path) as bag:
        bag.write_cloud("/ouster/points", T0, cloud)
        broken = bag.cloud_message("/ouster/points", T0 + SWEEP_NS, cloud, "os_sensor", None)
        broken.width, broken.row_step = 5, 5 * 48  # claims more points than the data holds
        bag.write("/ouster/points", "sensor_msgs/msg/PointCloud2", broken, T0 + SWEEP_NS)
    with pytest.raises(BagError, match=r"bad_cloud\.bag:/ouster/points: cloud of 2x5 points needs 480 bytes"):
        ingest_recording(path, tmp_path / "store")
    assert not (tmp_path / "store").exists()


# ---------------------------------------------------------------- fast storage reads and wire parsing


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap", "tf"])
@pytest.mark.parametrize("indexed", [False, True])
def test_fast_storage_reads_yield_what_anyreader_yields(bags, storage, indexed):
    from dustdata.formats.ros.bag_read import fast_messages, map_sqlite

    path = bags[storage][0]
    with open_reader([path], str(path)) as reader:
        map_sqlite(reader)
        for topics in ({"/ouster/points", "/ouster/points2"}, {"/odom", "/tf", "/tf_static"}):
            connections = [c for c in reader.connections if c.topic in topics]
            fast = fast_messages(reader, connections, indexed=indexed)
            assert fast is not None
            views = list(fast)  # every view kept alive: buffer reuse must not overwrite any
            expected = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(connections=connections)]
            assert [(c.topic, t, bytes(raw)) for c, t, raw in views] == expected
        assert fast_messages(reader, []) is None  # AnyReader's "every topic" stays with rosbags


@pytest.mark.parametrize("storage", ["rosbag1", "sqlite3", "mcap", "tf"])
def test_wire_parsers_agree_with_the_generic_deserializer(bags, storage):
    path = bags[storage][0]
    with open_reader([path], str(path)) as reader:
        seen = set()
        for connection, _, raw in reader.messages():
            parse = WIRE_PARSERS.get(connection.msgtype)
            if parse is None:
                continue
            wire = parse(raw, ros2=reader.is2)
            assert wire is not None
            assert same_message(wire, reader.deserialize(raw, connection.msgtype))
            seen.add(connection.msgtype)
        assert seen >= {"sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage"}  # clouds, /tf_static (and /tf)
        assert ("nav_msgs/msg/Odometry" in seen) == (storage != "tf")
        assert parse(b"\x00\x01\x00\x00\x01", ros2=reader.is2) is None  # truncated: the caller falls back


def test_first_pass_reuses_the_opening_reader_and_sources_pickle(bags):
    import pickle

    path, stamps, _ = bags["mcap"]
    source = BagSource(path)
    assert source._kept is not None
    first = [frame.t_start_ns for frame in source.frames("m")]
    assert source._kept is None  # handed to the first pass, closed with it
    again = [frame.t_start_ns for frame in source.frames("m")]
    assert first == again == stamps.tolist()
    copy = pickle.loads(pickle.dumps(BagSource(path)))
    assert [frame.t_start_ns for frame in copy.frames("m")] == first


# ---------------------------------------------------------------- rosbags releases outside the tested range


def test_only_the_tested_rosbags_releases_have_their_internals_read():
    from dustdata.formats.ros.bag_read import TESTED_ROSBAGS, reads_internals, rosbags_version

    assert TESTED_ROSBAGS == ((0, 11), (0, 12))  # the pin in pyproject.toml: rosbags>=0.11,<0.12
    assert reads_internals(rosbags_version())  # the installed release is the tested one: the fast path is in use
    assert reads_internals("0.11.0")
    assert reads_internals("0.11.9")
    for other in ("0.10.3", "0.12.0", "0.12.0rc1", "1.0.0", "garbage", "", None):
        assert not reads_internals(other), other


def _raw(messages):
    return [(connection.topic, receive_ns, bytes(raw)) for connection, receive_ns, raw in messages]


@pytest.mark.parametrize("path", [LUMINAR, PACKETS, ODOMETRY_IMU], ids=lambda path: path.name)
@pytest.mark.parametrize("indexed", [False, True])
def test_untested_rosbags_release_falls_back_to_anyreader_with_the_same_messages(path, indexed, monkeypatch):
    from dustdata.formats.ros import bag_read

    with open_reader([path], str(path)) as reader:
        bag_read.map_sqlite(reader)
        per_topic = [[c for c in reader.connections if c.topic == topic] for topic in sorted(reader.topics)]
        for connections in [list(reader.connections), *per_topic]:
            fast = bag_read.fast_messages(reader, connections, indexed=indexed)
            assert fast is not None
            expected = _raw(fast)
            with monkeypatch.context() as patched:
                patched.setattr(bag_read, "rosbags_version", lambda: "0.12.0")
                assert bag_read.fast_messages(reader, connections, indexed=indexed) is None
                assert _raw(bag_read.raw_messages(reader, connections, indexed=indexed)) == expected
            assert expected


@pytest.mark.parametrize(
    ("path", "options"),
    [(LUMINAR, {"odometry_topic": "none"}), (PACKETS, {}), (PACKETS, {"time_source": "receive"})],
    ids=["luminar", "packets", "packets-receive"],
)
def test_untested_rosbags_release_gives_the_same_frames(path, options, monkeypatch):
    from dustdata.formats.ros import bag_read

    fast = list(BagSource(path, **options).frames("r"))
    monkeypatch.setattr(bag_read, "rosbags_version", lambda: "0.12.0")
    slow = list(BagSource(path, **options).frames("r"))
    assert len(fast) == len(slow) > 0
    for mine, theirs in zip(fast, slow, strict=True):
        assert (mine.frame, mine.frame_id, mine.t_start_ns, mine.t_end_ns) == (
            theirs.frame,
            theirs.frame_id,
            theirs.t_start_ns,
            theirs.t_end_ns,
        )
        assert mine.attrs == theirs.attrs
        np.testing.assert_array_equal(mine.pose, theirs.pose)
        assert list(mine.points) == list(theirs.points)
        for name in mine.points:
            np.testing.assert_array_equal(mine.points[name], theirs.points[name])
