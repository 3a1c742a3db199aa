"""Trajectory interpolation, transform chains, deskew and frame-to-frame transforms."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dustdata.errors import OdometryError
from dustdata.frame import Frame, make_points
from dustdata.poses import (
    Trajectory,
    deskew,
    from_odometry_messages,
    from_tf,
    invert_pose,
    matrix_to_quaternion,
    pose_matrix,
    quaternion_to_matrix,
    static_transform,
    yaw_quaternion,
    yaw_rotation,
)
from dustdata.steps.odometry import transform_into

T0 = 1_700_000_000_000_000_000
AXIS = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0])
VELOCITY = np.array([1.0, 0.5, 0.1])
RATE = 0.8  # rad/s about AXIS


def true_pose(times_ns):
    """Constant velocity, constant rotation rate about a fixed axis: what lerp + SLERP reproduce exactly."""
    tau = (np.asarray(times_ns, dtype=np.int64) - T0).astype(np.float64) / 1e9
    angle = 0.3 + RATE * tau
    quaternion = np.concatenate([np.sin(angle / 2)[:, None] * AXIS, np.cos(angle / 2)[:, None]], axis=1)
    translation = np.array([2.0, -1.0, 0.5]) + tau[:, None] * VELOCITY
    return translation, quaternion


def sample_trajectory(start_s=0.0, end_s=1.2, rate_hz=50):
    times = T0 + np.rint(np.arange(start_s, end_s + 1e-9, 1 / rate_hz) * 1e9).astype(np.int64)
    translation, quaternion = true_pose(times)
    return times, translation, quaternion


def test_pose_at_matches_analytic_trajectory_between_samples():
    times, translation, quaternion = sample_trajectory()
    trajectory = Trajectory.from_arrays(times, translation, quaternion, origin="test")
    query = T0 + np.array([3_000_000, 517_123_457, 1_199_999_999, 1_200_000_000])
    poses = trajectory.pose_at(query)
    expected = pose_matrix(*true_pose(query))
    np.testing.assert_allclose(poses, expected, atol=1e-9)
    np.testing.assert_allclose(trajectory.pose_at(int(query[1])), expected[1], atol=1e-12)


def test_pose_at_refuses_to_extrapolate():
    times, translation, quaternion = sample_trajectory(0.1, 0.5)
    trajectory = Trajectory.from_arrays(times, translation, quaternion, origin="bag.bag:/odom")
    assert trajectory.covers([times[0], times[-1]]).all()
    assert not trajectory.covers([times[0] - 1, times[-1] + 1]).any()
    with pytest.raises(OdometryError, match=r"bag.bag:/odom: no pose at .* \(no extrapolation\)"):
        trajectory.pose_at(times[-1] + 1)
    with pytest.raises(OdometryError):
        trajectory.pose_at([times[0], times[0] - 1])


def test_from_arrays_sorts_drops_duplicates_and_aligns_hemispheres():
    times, translation, quaternion = sample_trajectory()
    flipped = quaternion.copy()
    flipped[1::2] *= -1  # same rotations, alternating sign: SLERP must still take the short way
    order = np.random.default_rng(1).permutation(len(times))
    shuffled = Trajectory.from_arrays(
        np.append(times[order], times[0]),
        np.vstack([translation[order], translation[:1]]),
        np.vstack([flipped[order], flipped[:1]]),
        origin="test",
    )
    reference = Trajectory.from_arrays(times, translation, quaternion, origin="test")
    assert len(shuffled.times_ns) == len(times)
    query = T0 + np.arange(10_000_000, 1_190_000_000, 7_777_777)
    np.testing.assert_allclose(shuffled.pose_at(query), reference.pose_at(query), atol=1e-9)


def test_from_arrays_rejects_bad_samples():
    with pytest.raises(OdometryError, match="at least two poses"):
        Trajectory.from_arrays([5, 5], [[0, 0, 0]] * 2, [[0, 0, 0, 1]] * 2, origin="x")
    with pytest.raises(OdometryError, match="invalid quaternions"):
        Trajectory.from_arrays([1, 2], [[0, 0, 0]] * 2, [[0, 0, 0, 0]] * 2, origin="x")


def test_tail_is_applied_after_interpolation():
    times, translation, quaternion = sample_trajectory()
    tail = pose_matrix([0.2, 0.0, 0.5], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    trajectory = Trajectory.from_arrays(times, translation, quaternion, origin="t").with_tail(tail)
    query = T0 + np.array([123_456_789, 876_543_210])
    np.testing.assert_allclose(trajectory.pose_at(query), pose_matrix(*true_pose(query)) @ tail, atol=1e-9)


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(3)
    quaternions = rng.normal(size=(50, 4))
    quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
    for quaternion in quaternions:
        recovered = matrix_to_quaternion(quaternion_to_matrix(quaternion))
        np.testing.assert_allclose(recovered, quaternion * np.sign(quaternion[3]), atol=1e-12)
    pose = pose_matrix([1, 2, 3], quaternions[0])
    np.testing.assert_allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-12)


def _stamped(parent, child, translation, quaternion, stamp_ns=0):
    return SimpleNamespace(
        header=SimpleNamespace(frame_id=parent, stamp=SimpleNamespace(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)),
        child_frame_id=child,
        transform=SimpleNamespace(
            translation=SimpleNamespace(x=translation[0], y=translation[1], z=translation[2]),
            rotation=SimpleNamespace(x=quaternion[0], y=quaternion[1], z=quaternion[2], w=quaternion[3]),
        ),
    )


def test_static_transform_composes_a_chain():
    yaw = [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    items = [
        _stamped("base_link", "mount", [1, 0, 0], yaw),
        _stamped("/mount", "os_sensor", [0, 0, 2], [0, 0, 0, 1]),
        _stamped("base_link", "imu", [5, 5, 5], [0, 0, 0, 1]),
    ]
    chain = static_transform(items, "base_link", "os_sensor", origin="t")
    expected = pose_matrix([1, 0, 0], yaw) @ pose_matrix([0, 0, 2], [0, 0, 0, 1])
    assert chain is not None
    np.testing.assert_allclose(chain, expected, atol=1e-12)
    assert static_transform(items, "base_link", "camera", origin="t") is None


def test_from_tf_and_odometry_messages_agree():
    times, translation, quaternion = sample_trajectory(0, 0.2)
    tf_items = [
        (int(t), _stamped("odom", "base_link", p, q)) for t, p, q in zip(times, translation, quaternion, strict=True)
    ]
    tf_items.append((int(times[0]), _stamped("odom", "other", [9, 9, 9], [0, 0, 0, 1])))
    odometry = [
        (
            int(t),
            SimpleNamespace(
                header=SimpleNamespace(frame_id="odom"),
                child_frame_id="base_link",
                pose=SimpleNamespace(
                    pose=SimpleNamespace(
                        position=SimpleNamespace(x=p[0], y=p[1], z=p[2]),
                        orientation=SimpleNamespace(x=q[0], y=q[1], z=q[2], w=q[3]),
                    )
                ),
            ),
        )
        for t, p, q in zip(times, translation, quaternion, strict=True)
    ]
    from_transforms = from_tf(tf_items, parent="odom", child="base_link", origin="t")
    from_odometry = from_odometry_messages(odometry, origin="t")
    assert from_odometry.child_frame == "base_link"
    query = T0 + np.array([5_000_000, 150_000_000])
    np.testing.assert_allclose(from_transforms.pose_at(query), from_odometry.pose_at(query), atol=1e-12)
    with pytest.raises(OdometryError, match="no odom -> missing transforms"):
        from_tf(tf_items, parent="odom", child="missing", origin="t")


def _spinning_scan(n_columns=256, n_rows=16):
    """A static cylinder wall seen by a sensor moving and turning during a 100 ms sweep."""
    times, translation, quaternion = sample_trajectory()
    trajectory = Trajectory.from_arrays(times, translation, quaternion, origin="t")
    column_times = T0 + 200_000_000 + np.arange(n_columns, dtype=np.int64) * (100_000_000 // n_columns)
    poses = trajectory.pose_at(column_times)
    azimuth = 2 * np.pi * (1 - np.arange(n_columns) / n_columns)
    elevation = np.deg2rad(np.linspace(-15, 15, n_rows))
    direction = np.stack(
        [
            np.cos(elevation)[:, None] * np.cos(azimuth)[None],
            np.cos(elevation)[:, None] * np.sin(azimuth)[None],
            np.broadcast_to(np.sin(elevation)[:, None], (n_rows, n_columns)),
        ],
        axis=-1,
    )
    world_direction = np.einsum("cij,rcj->rci", poses[:, :3, :3], direction)
    origin = np.broadcast_to(poses[:, :3, 3], world_direction.shape)
    radius = 15.0
    a = (world_direction[..., :2] ** 2).sum(-1)
    b = 2 * (origin[..., :2] * world_direction[..., :2]).sum(-1)
    c = (origin[..., :2] ** 2).sum(-1) - radius**2
    distance = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    world = origin + distance[..., None] * world_direction
    sensor = distance[..., None] * direction
    t_ns = np.broadcast_to(column_times[None], (n_rows, n_columns)).reshape(-1)
    points = make_points(
        n_rows * n_columns,
        x=sensor[..., 0].reshape(-1),
        y=sensor[..., 1].reshape(-1),
        z=sensor[..., 2].reshape(-1),
        t_ns=t_ns,
        range_mm=np.rint(distance.reshape(-1) * 1000),
    )
    frame = Frame("r", 0, 0, int(column_times[0]), int(column_times[-1]), points)
    return frame.with_meta(pose=trajectory.pose_at(frame.t_start_ns)), trajectory, world.reshape(-1, 3)


def _world(frame):
    xyz = np.stack([frame.points[axis] for axis in "xyz"], axis=1).astype(np.float64)
    return xyz @ frame.pose[:3, :3].T + frame.pose[:3, 3]


def test_deskew_recovers_a_static_scene_to_a_centimetre():
    frame, trajectory, world = _spinning_scan()
    skewed_error = np.linalg.norm(_world(frame) - world, axis=1).max()
    corrected = deskew(frame, trajectory)
    error = np.linalg.norm(_world(corrected) - world, axis=1).max()
    assert skewed_error > 0.5  # the motion during the sweep is large ...
    assert error < 0.01  # ... and deskew removes it
    assert corrected.attrs["deskewed"] == "true"
    assert corrected.attrs["deskew_ref_ns"] == str(frame.t_start_ns)
    np.testing.assert_array_equal(corrected.points["range_mm"], frame.points["range_mm"])


def test_deskew_outside_the_trajectory_is_an_error():
    frame, trajectory, _ = _spinning_scan()
    short = Trajectory.from_arrays(
        trajectory.times_ns[:12], trajectory.translations[:12], trajectory.quaternions[:12], origin="short"
    )
    with pytest.raises(OdometryError, match="short: no pose"):
        deskew(frame, short)


def test_transform_into_keeps_world_positions():
    frame, trajectory, _ = _spinning_scan()
    later = frame.with_meta(frame=1, pose=trajectory.pose_at(frame.t_start_ns + 100_000_000))
    later = Frame("r", 1, 1, later.t_start_ns, later.t_end_ns, later.points, pose=later.pose, coord_frame="os_lidar")
    moved = transform_into(frame, later)
    assert moved.frame == 0
    assert moved.coord_frame == "os_lidar"
    np.testing.assert_allclose(moved.pose, later.pose)
    np.testing.assert_allclose(_world(moved), _world(frame), atol=2e-5 * 20)
    relative = invert_pose(later.pose) @ frame.pose
    assert np.linalg.norm(relative[:3, 3]) > 0.05  # the two frames really differ


def test_single_time_pose_matches_the_vectorized_path():
    times = np.arange(0, 2_000_000_000, 100_000_000, dtype=np.int64)
    angles = np.linspace(0, 3.0, len(times))
    translations = np.stack([np.cos(angles), np.sin(angles), angles], axis=1)
    quaternions = np.stack([np.zeros_like(angles), np.zeros_like(angles), np.sin(angles / 2), np.cos(angles / 2)], 1)
    trajectory = Trajectory.from_arrays(times, translations, quaternions, origin="t").with_tail(
        pose_matrix([0.1, 0.2, 0.3], [0, 0, np.sin(0.2), np.cos(0.2)])
    )
    query = np.linspace(times[0], times[-1], 57).astype(np.int64)
    vectorized = trajectory.pose_at(query)
    for when, expected in zip(query, vectorized, strict=True):
        np.testing.assert_allclose(trajectory.pose_at(int(when)), expected, atol=1e-12)
    with pytest.raises(OdometryError, match="no pose at"):
        trajectory.pose_at(int(times[-1]) + 1)


def test_planar_trajectory_turns_about_z_and_keeps_its_samples():
    times = T0 + np.arange(0, 2_000_000_000, 20_000_000, dtype=np.int64)
    tau = (times - T0) / 1e9
    x, y, yaw = 3.0 * np.cos(tau), 3.0 * np.sin(tau), 0.5 + 4.0 * tau  # the heading turns past 2 pi
    trajectory = Trajectory.from_planar(times, x, y, yaw, origin="sim", parent_frame="world")
    assert (trajectory.parent_frame, trajectory.child_frame) == ("world", "base_link")
    np.testing.assert_array_equal(trajectory.translations, np.stack([x, y, np.zeros_like(x)], axis=1))
    np.testing.assert_array_equal(trajectory.quaternions, yaw_quaternion(yaw))  # kept bit for bit
    poses = trajectory.pose_at(times)
    np.testing.assert_allclose(poses[:, :3, :3], yaw_rotation(yaw), atol=1e-12)
    middle = (times[:-1] + times[1:]) // 2  # SLERP about a fixed axis: the heading in between is the mean
    np.testing.assert_allclose(
        trajectory.pose_at(middle)[:, :3, :3], yaw_rotation((yaw[:-1] + yaw[1:]) / 2), atol=1e-12
    )
    wrapped = Trajectory.from_planar(times, x, y, np.angle(np.exp(1j * yaw)), origin="sim")  # jumps at +-pi
    assert np.all(np.einsum("ij,ij->i", wrapped.quaternions[1:], wrapped.quaternions[:-1]) > 0)
    np.testing.assert_allclose(wrapped.pose_at(middle), trajectory.pose_at(middle), atol=1e-12)
    with pytest.raises(OdometryError, match="strictly increasing"):
        Trajectory.from_planar(times[::-1], x, y, yaw, origin="sim")
    with pytest.raises(OdometryError, match="non-finite"):
        Trajectory.from_planar(times, x, y, np.full_like(yaw, np.nan), origin="sim")
