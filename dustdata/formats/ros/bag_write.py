"""Write ROS bags (ROS 1, ROS 2 sqlite3 or MCAP) from numpy arrays: clouds, odometry, transforms.

For tests, benchmarks and the simulator. :func:`open_bag` writes to a temporary name and
renames it into place only when the ``with`` block succeeds, so a failed write leaves
nothing behind. Clouds use ouster-ros' "original" 48-byte point layout by default
(:func:`ouster_points`); any structured array becomes a PointCloud2 with its own fields.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2

from dustdata.files import atomic_path
from dustdata.formats.ros.messages import POINTFIELD_CODES, split_ns, typestore_for

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

    import numpy.typing as npt
    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore

BagStorage = Literal["rosbag1", "sqlite3", "mcap"]

#: ouster-ros "original" point: 48 bytes, padding after z and after range.
OUSTER_POINT_DTYPE = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
        "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2", "<u2", "<u2", "<u4"],
        "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
        "itemsize": 48,
    }
)


def ouster_points(
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    z: npt.ArrayLike,
    *,
    intensity: npt.ArrayLike = 0,
    t: npt.ArrayLike = 0,
    reflectivity: npt.ArrayLike = 0,
    ring: npt.ArrayLike | None = None,
    ambient: npt.ArrayLike = 0,
    range_mm: npt.ArrayLike | None = None,
) -> npt.NDArray[np.void]:
    """An ouster-ros style point array shaped like ``x`` ((rows, columns) for organized clouds).

    ``ring`` defaults to the row index, ``range_mm`` to the rounded norm of x, y, z (0 for NaN).
    """
    xs = np.asarray(x, dtype=np.float32)
    points = np.zeros(xs.shape, dtype=OUSTER_POINT_DTYPE)
    points["x"], points["y"], points["z"] = xs, y, z
    points["intensity"], points["t"], points["reflectivity"], points["ambient"] = intensity, t, reflectivity, ambient
    if ring is None:
        points["ring"] = np.arange(xs.shape[0])[:, None] if xs.ndim == 2 else 0
    else:
        points["ring"] = ring
    if range_mm is None:
        norm = np.sqrt(points["x"].astype(np.float64) ** 2 + points["y"] ** 2 + points["z"] ** 2)
        points["range"] = np.rint(np.nan_to_num(norm) * 1000.0).astype(np.uint32)
    else:
        points["range"] = range_mm
    return points


@dataclass
class BagWriter:
    """Serializes messages into an open rosbags writer; one connection per topic."""

    writer: Writer1 | Writer2
    typestore: Typestore
    ros2: bool
    connections: dict[str, Connection] = field(default_factory=dict)
    sequence: dict[str, int] = field(default_factory=dict)

    def _time(self, stamp_ns: int) -> Any:
        sec, nanosec = split_ns(stamp_ns)
        return self.typestore.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def _header(self, topic: str, stamp_ns: int, frame_id: str, seq: int | None) -> Any:
        header_type = self.typestore.types["std_msgs/msg/Header"]
        number = self.sequence.get(topic, 0) if seq is None else seq
        self.sequence[topic] = number + 1
        if self.ros2:
            return header_type(stamp=self._time(stamp_ns), frame_id=frame_id)
        return header_type(seq=number, stamp=self._time(stamp_ns), frame_id=frame_id)

    def write(self, topic: str, msgtype: str, message: Any, receive_ns: int) -> None:
        """Serialize one message and write it with bag (receive) time ``receive_ns``."""
        connection = self.connections.get(topic)
        if connection is None:
            connection = self.writer.add_connection(topic, msgtype, typestore=self.typestore)
            self.connections[topic] = connection
        if self.ros2:
            data = self.typestore.serialize_cdr(message, msgtype)
        else:
            data = self.typestore.serialize_ros1(message, msgtype)
        self.writer.write(connection, receive_ns, data)

    def cloud_message(
        self, topic: str, stamp_ns: int, points: npt.NDArray[np.void], frame_id: str, seq: int | None
    ) -> Any:
        """A PointCloud2 of a structured point array ((rows, columns) = organized)."""
        types = self.typestore.types
        array = points.reshape(1, -1) if points.ndim == 1 else points
        height, width = array.shape
        assert array.dtype.fields is not None
        fields = []
        for name, (dtype, offset, *_) in array.dtype.fields.items():
            base, count = (dtype.subdtype[0], int(np.prod(dtype.subdtype[1]))) if dtype.subdtype else (dtype, 1)
            code = POINTFIELD_CODES[f"{base.kind}{base.itemsize}"]
            fields.append(types["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=code, count=count))
        data = np.ascontiguousarray(array).view(np.uint8).reshape(-1)
        return types["sensor_msgs/msg/PointCloud2"](
            header=self._header(topic, stamp_ns, frame_id, seq),
            height=height,
            width=width,
            fields=fields,
            is_bigendian=array.dtype.byteorder == ">",
            point_step=array.dtype.itemsize,
            row_step=array.dtype.itemsize * width,
            data=data,
            is_dense=False,
        )

    def write_cloud(
        self,
        topic: str,
        stamp_ns: int,
        points: npt.NDArray[np.void],
        *,
        frame_id: str = "os_sensor",
        receive_ns: int | None = None,
        seq: int | None = None,
    ) -> None:
        """Write a ``sensor_msgs/PointCloud2`` of a structured point array."""
        message = self.cloud_message(topic, stamp_ns, points, frame_id, seq)
        self.write(topic, "sensor_msgs/msg/PointCloud2", message, stamp_ns if receive_ns is None else receive_ns)

    def _pose_parts(self, translation: npt.ArrayLike, quaternion: npt.ArrayLike) -> tuple[Any, Any]:
        types = self.typestore.types
        tx, ty, tz = (float(value) for value in np.asarray(translation, dtype=np.float64).reshape(3))
        qx, qy, qz, qw = (float(value) for value in np.asarray(quaternion, dtype=np.float64).reshape(4))
        return (
            types["geometry_msgs/msg/Vector3"](x=tx, y=ty, z=tz),
            types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        )

    def write_odometry(
        self,
        topic: str,
        stamp_ns: int,
        translation: npt.ArrayLike,
        quaternion: npt.ArrayLike,
        *,
        frame_id: str = "odom",
        child_frame_id: str = "base_link",
        receive_ns: int | None = None,
    ) -> None:
        """Write a ``nav_msgs/Odometry`` pose (quaternion x, y, z, w; zero twist and covariance)."""
        types = self.typestore.types
        vector, rotation = self._pose_parts(translation, quaternion)
        pose = types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=vector.x, y=vector.y, z=vector.z), orientation=rotation
        )
        zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        message = types["nav_msgs/msg/Odometry"](
            header=self._header(topic, stamp_ns, frame_id, None),
            child_frame_id=child_frame_id,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
            ),
        )
        self.write(topic, "nav_msgs/msg/Odometry", message, stamp_ns if receive_ns is None else receive_ns)

    def write_tf(
        self,
        stamp_ns: int,
        parent: str,
        child: str,
        translation: npt.ArrayLike,
        quaternion: npt.ArrayLike,
        *,
        static: bool = False,
        receive_ns: int | None = None,
    ) -> None:
        """Write one ``parent <- child`` transform to ``/tf`` (or ``/tf_static``)."""
        types = self.typestore.types
        topic = "/tf_static" if static else "/tf"
        vector, rotation = self._pose_parts(translation, quaternion)
        stamped = types["geometry_msgs/msg/TransformStamped"](
            header=self._header(topic, stamp_ns, parent, None),
            child_frame_id=child,
            transform=types["geometry_msgs/msg/Transform"](translation=vector, rotation=rotation),
        )
        message = types["tf2_msgs/msg/TFMessage"](transforms=[stamped])
        self.write(topic, "tf2_msgs/msg/TFMessage", message, stamp_ns if receive_ns is None else receive_ns)

    def write_string(self, topic: str, receive_ns: int, text: str) -> None:
        """Write a ``std_msgs/String`` (e.g. the Ouster metadata JSON)."""
        self.write(topic, "std_msgs/msg/String", self.typestore.types["std_msgs/msg/String"](data=text), receive_ns)

    def write_packet(self, topic: str, receive_ns: int, packet: bytes) -> None:
        """Write an ``ouster_ros/msg/PacketMsg`` holding one raw UDP packet."""
        message = self.typestore.types["ouster_ros/msg/PacketMsg"](buf=np.frombuffer(packet, dtype=np.uint8))
        self.write(topic, "ouster_ros/msg/PacketMsg", message, receive_ns)


@contextmanager
def open_bag(path: Path, storage: BagStorage = "rosbag1", *, ros2_version: Literal[8, 9] = 9) -> Iterator[BagWriter]:
    """A :class:`BagWriter` for a new bag at ``path`` (a ``.bag`` file, or a ROS 2 directory).

    ``ros2_version`` 8 writes sqlite3 bags without embedded message definitions, as
    older ROS 2 recorders did.
    """
    ros2 = storage != "rosbag1"
    with atomic_path(path) as tmp:
        writer: Writer1 | Writer2
        if ros2:
            # rosbags names the storage file after the bag directory: write inside a
            # scratch directory under the final name, then lift the files out.
            tmp.mkdir()
            inner = tmp / path.name
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer2(inner, version=ros2_version, storage_plugin=plugin)
        else:
            writer = Writer1(tmp)
        writer.open()
        try:
            yield BagWriter(writer, typestore_for(ros2=ros2), ros2)
        finally:
            writer.close()
        if ros2:
            for item in sorted(inner.iterdir()):
                item.rename(tmp / item.name)
            inner.rmdir()
