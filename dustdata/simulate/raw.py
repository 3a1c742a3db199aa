"""Raw recordings as the real sensor stack writes them: Ouster PCAPs, and ouster-ros style bags.

Static recordings become a PCAP of Ethernet/IPv4/UDP lidar and IMU packets,
fragmented at a 1500-byte MTU, with the capture host's clock; moving ones a
ROS bag of organized PointClouds (first and second return), 50 Hz odometry,
``/tf`` and ``/tf_static``. Each sweep is handed to ``on_sweep`` as it is
written, so ground truth is streamed in the same pass.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.files import atomic_path
from dustdata.formats.ouster.encode import encode_sweep
from dustdata.formats.pcap.records import Datagram
from dustdata.formats.pcap.write import write_capture
from dustdata.formats.ros.bag_write import open_bag, ouster_points
from dustdata.simulate.drive import wheel_odometry
from dustdata.simulate.recording import BASE_TO_SENSOR, FIRST_SWEEP_S, simulate_sweeps
from dustdata.simulate.sweep import profile_fields

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.formats.ros.bag_write import BagWriter
    from dustdata.poses import Trajectory
    from dustdata.simulate.recording import RecordingPlan
    from dustdata.simulate.sweep import Sweep

#: Host receive latency after the last column of a packet (ns), plus up to this much jitter.
PACKET_LATENCY_NS = 180_000
PACKET_JITTER_NS = 60_000
#: The sensor's source UDP port.
SENSOR_PORT = 7502
#: IMU packets per second.
IMU_HZ = 100
#: Bag receive time of a cloud after its stamp: the sweep, then the driver's processing (ns).
CLOUD_LATENCY_NS = 100_000_000 + 12_000_000
ODOMETRY_LATENCY_NS = 2_000_000
POINTS_TOPIC = "/ouster/points"
SECOND_TOPIC = "/ouster/points2"
ODOMETRY_TOPIC = "/odom"
METADATA_TOPIC = "/ouster/metadata"


def _imu_packet(sensor_ns: int, rng: np.random.Generator) -> bytes:
    """A 48-byte IMU packet of a sensor at rest: 1 g up, small gyro noise."""
    accel = np.array([0.0, 0.0, 1.0]) + rng.normal(0.0, 0.002, 3)
    gyro = rng.normal(0.0, 0.05, 3)
    return struct.pack("<QQQ3f3f", sensor_ns, sensor_ns, sensor_ns, *accel, *gyro)


def _capture_datagrams(plan: RecordingPlan, on_sweep: Callable[[Sweep], None]) -> Iterator[Datagram]:
    """Lidar and IMU datagrams of the whole recording in receive order."""
    info = plan.sensor.info
    lidar_port = info.udp_port_lidar or 7502
    imu_port = info.udp_port_imu or 7503
    per_packet = info.columns_per_packet
    to_wall = plan.wall_start_ns - plan.clock_start_ns
    imu_step = 1_000_000_000 // IMU_HZ
    next_imu = plan.clock_start_ns
    for sweep in simulate_sweeps(plan):
        on_sweep(sweep)
        rng = np.random.default_rng([plan.seed, 2, sweep.index])
        packets = encode_sweep(info, profile_fields(info, sweep), sweep.column_timestamp_ns, sweep.frame_id)
        last_column = sweep.column_timestamp_ns[per_packet - 1 :: per_packet]
        arrival = last_column + to_wall + PACKET_LATENCY_NS + rng.integers(0, PACKET_JITTER_NS, len(packets))
        arrival = np.maximum.accumulate(arrival)
        sweep_end = int(sweep.column_timestamp_ns[-1])
        imu: list[tuple[int, Datagram]] = []
        while next_imu <= sweep_end:
            wall = next_imu + to_wall + PACKET_LATENCY_NS
            imu.append((wall, Datagram(wall, SENSOR_PORT, imu_port, _imu_packet(next_imu, rng))))
            next_imu += imu_step
        lidar = [
            (int(wall), Datagram(int(wall), SENSOR_PORT, lidar_port, packet.tobytes()))
            for wall, packet in zip(arrival, packets, strict=True)
        ]
        for _, datagram in sorted(imu + lidar, key=lambda item: item[0]):
            yield datagram


def write_pcap_recording(plan: RecordingPlan, capture: Path, meta: Path, on_sweep: Callable[[Sweep], None]) -> None:
    """Write the metadata JSON and the PCAP of a static recording."""
    with atomic_path(meta) as tmp:
        tmp.write_text(plan.sensor.metadata_text(), encoding="utf-8")
    write_capture(capture, _capture_datagrams(plan, on_sweep), fmt="pcap", mtu=1500)


def _cloud_points(plan: RecordingPlan, sweep: Sweep, echo: int) -> np.ndarray[tuple[int, int], np.dtype[np.void]]:
    """The ouster-ros "original" organized cloud of one return of a sweep (NaN where no return)."""
    sensor = plan.sensor
    range_mm = sweep.range_mm[echo]
    valid = range_mm > 0
    xyz = range_mm[:, :, None].astype(np.float64) / 1000.0 * sensor.direction + sensor.offset
    xyz = np.where(valid[:, :, None], xyz, np.nan).astype(np.float32)
    column_time = sweep.column_timestamp_ns[sensor.measurement_id]
    return ouster_points(
        xyz[:, :, 0],
        xyz[:, :, 1],
        xyz[:, :, 2],
        intensity=sweep.signal[echo].astype(np.float32),
        t=(column_time - sweep.column_timestamp_ns[0]).astype(np.uint32),
        reflectivity=sweep.reflectivity[echo],
        ambient=sweep.near_ir,
        range_mm=range_mm,
    )


#: Diagonal pose and twist covariances of the wheel odometry (x, y, z, roll, pitch, yaw).
POSE_VARIANCE = (1e-3, 1e-3, 1e6, 1e6, 1e6, 3e-3)
TWIST_VARIANCE = (1e-4, 1e-4, 1e6, 1e6, 1e6, 4e-4)


@dataclass
class _OdometryStream:
    """Writes odometry and its ``odom -> base_link`` transform up to a receive time."""

    bag: BagWriter
    poses: Trajectory  # odom <- base_link at the odometry stamps
    speed_mps: npt.NDArray[np.float64]  # the measured twist: forward speed and turn rate
    yaw_rate: npt.NDArray[np.float64]
    written: int = 0

    def _message(self, index: int) -> Any:
        types = self.bag.typestore.types
        poses = self.poses
        x, y, z = (float(value) for value in poses.translations[index])
        qx, qy, qz, qw = (float(value) for value in poses.quaternions[index])
        sec, nanosec = divmod(int(poses.times_ns[index]), 1_000_000_000)
        stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        header_type = types["std_msgs/msg/Header"]
        if self.bag.ros2:
            header = header_type(stamp=stamp, frame_id=poses.parent_frame)
        else:
            header = header_type(seq=index, stamp=stamp, frame_id=poses.parent_frame)
        pose = types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )
        twist = types["geometry_msgs/msg/Twist"](
            linear=types["geometry_msgs/msg/Vector3"](x=float(self.speed_mps[index]), y=0.0, z=0.0),
            angular=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(self.yaw_rate[index])),
        )
        return types["nav_msgs/msg/Odometry"](
            header=header,
            child_frame_id=poses.child_frame,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](
                pose=pose, covariance=np.diag(POSE_VARIANCE).reshape(-1)
            ),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=twist, covariance=np.diag(TWIST_VARIANCE).reshape(-1)
            ),
        )

    def until(self, receive_limit_ns: int) -> None:
        """Write every sample received by ``receive_limit_ns``."""
        poses = self.poses
        while self.written < len(poses.times_ns):
            index = self.written
            stamp = int(poses.times_ns[index])
            receive = stamp + ODOMETRY_LATENCY_NS
            if receive > receive_limit_ns:
                return
            self.bag.write(ODOMETRY_TOPIC, "nav_msgs/msg/Odometry", self._message(index), receive)
            position = tuple(float(value) for value in poses.translations[index])
            self.bag.write_tf(
                stamp, poses.parent_frame, poses.child_frame, position, poses.quaternions[index], receive_ns=receive
            )
            self.written += 1


def write_bag_recording(plan: RecordingPlan, path: Path, on_sweep: Callable[[Sweep], None]) -> None:
    """Write the ROS bag of a moving recording (storage from the recording's raw format)."""
    assert plan.motion is not None
    storage = plan.spec.raw_format
    if storage == "pcap":
        raise ValueError("a moving recording is written as a bag")
    odometry = wheel_odometry(
        plan.motion, FIRST_SWEEP_S + plan.spec.duration_s + 0.3, np.random.default_rng([plan.seed, 3])
    )
    poses = odometry.trajectory(plan.clock_ns(odometry.t_s), origin=f"{path}:{ODOMETRY_TOPIC}", parent_frame="odom")
    stamps = poses.times_ns
    identity = (0.0, 0.0, 0.0, 1.0)
    with open_bag(path, storage) as bag:
        start = int(stamps[0])
        bag.write_tf(start, "base_link", "os_sensor", BASE_TO_SENSOR, identity, static=True, receive_ns=start)
        bag.write_string(METADATA_TOPIC, start, plan.sensor.metadata_text())
        stream = _OdometryStream(bag, poses, odometry.speed, odometry.yaw_rate)
        for sweep in simulate_sweeps(plan):
            on_sweep(sweep)
            stamp = int(sweep.column_timestamp_ns[0])
            receive = stamp + CLOUD_LATENCY_NS
            stream.until(receive)
            bag.write_cloud(POINTS_TOPIC, stamp, _cloud_points(plan, sweep, 0), receive_ns=receive, seq=sweep.index)
            if plan.sensor.dual:
                bag.write_cloud(SECOND_TOPIC, stamp, _cloud_points(plan, sweep, 1), receive_ns=receive, seq=sweep.index)
        stream.until(int(stamps[-1]) + ODOMETRY_LATENCY_NS)
