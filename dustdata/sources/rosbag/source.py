"""ROS bags as a :class:`~dustdata.sources.base.Source`: point clouds or raw Ouster packets, with poses.

Reads ROS 1 ``.bag`` files (one, or a directory of split files), ROS 2 bag directories
(sqlite3, MCAP) and bare ``.mcap``/``.db3`` files through rosbags' ``AnyReader``
(:mod:`dustdata.formats.ros.bag_read`). :class:`BagSource` opens the bag, plans its
topics (:mod:`~dustdata.sources.rosbag.topics`) and reads its metadata and odometry
(:mod:`~dustdata.sources.rosbag.poses`); the lidar data becomes frames in
:mod:`~dustdata.sources.rosbag.clouds` (``sensor_msgs/PointCloud2``, a second return
paired as echo 1) or :mod:`~dustdata.sources.rosbag.packets` (``ouster_ros/msg/PacketMsg``),
which are then posed and numbered (:func:`~dustdata.sources.rosbag.poses.posed_frames`).

Lidar and odometry stamps on different clocks are an error that points to
``time_source="receive"`` (the bag's receive time for both). The reader opened for the
bag's metadata and odometry serves the first pass over the lidar data: opening one
costs as much as reading many frames. ``nav_msgs/Odometry`` messages of one layout are
read as arrays at once (:func:`~dustdata.formats.ros.wire.parse_odometry_batch`), any
other odometry message by message.
"""

from __future__ import annotations

import weakref
from contextlib import ExitStack, closing, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import BagError, ConfigError, OdometryError
from dustdata.formats.ros.bag_read import (
    BagTopics,
    bag_paths,
    map_sqlite,
    open_reader,
    read_errors,
    read_messages,
    require_definitions,
    topic_connections,
)
from dustdata.formats.ros.decode import MessageDecoder
from dustdata.formats.ros.messages import ODOMETRY_TYPE, stamp_ns
from dustdata.formats.ros.pointcloud2 import BeamTable
from dustdata.sources.rosbag.clouds import CloudTopics, cloud_frames
from dustdata.sources.rosbag.describe import plan_lines, topic_lines
from dustdata.sources.rosbag.packets import packet_frames, sensor_info
from dustdata.sources.rosbag.poses import (
    BagTrajectory,
    PoseTopic,
    build_trajectory,
    odometry_trajectory,
    posed_frames,
)
from dustdata.sources.rosbag.topics import NO_ODOMETRY, TF_STATIC_TOPIC, plan_topics

if TYPE_CHECKING:
    from collections.abc import Generator, Iterator

    import numpy.typing as npt
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import Connection

    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.frame import Frame

TIME_SOURCES = ("header", "receive")


class BagSource:
    """A ROS bag holding lidar data and optionally odometry.

    ``odometry_topic="none"`` ignores odometry; ``time_source`` is ``header`` (stamps,
    default) or ``receive`` (bag time); ``deskew`` motion-compensates each sweep;
    ``base_to_sensor`` (4x4) replaces the ``/tf_static`` lookup.
    """

    def __init__(
        self,
        path: Path,
        *,
        meta: Path | None = None,
        points_topic: str | None = None,
        second_return_topic: str | None = None,
        odometry_topic: str | None = None,
        time_source: str | None = None,
        strict: bool | None = None,
        deskew: bool | None = None,
        base_to_sensor: npt.ArrayLike | None = None,
    ) -> None:
        """Open the bag, choose its topics and read its odometry (the clouds are read by :meth:`frames`)."""
        self.path = Path(path)
        self.origin = str(self.path)
        self.meta = meta
        self.time_source = time_source or "header"
        if self.time_source not in TIME_SOURCES:
            raise ConfigError(f"{self.origin}: time source must be one of {', '.join(TIME_SOURCES)}")
        self.strict = bool(strict)
        self.deskew = bool(deskew)
        self.base_to_sensor = None if base_to_sensor is None else _matrix(base_to_sensor, self.origin)
        self.paths = bag_paths(self.path)
        self.first_cloud_offset_ns: int | None = None
        self._lidar_read = 0
        stack = ExitStack()
        reader = stack.enter_context(open_reader(self.paths, self.origin))
        try:
            self._open(reader, points_topic, second_return_topic, odometry_topic)
        except BaseException:
            stack.close()
            raise
        if self.deskew and self.trajectory is None:
            stack.close()
            raise OdometryError(f"{self.origin}: deskew needs odometry, and the bag has none in use")
        self._kept: tuple[ExitStack, AnyReader] | None = (stack, reader)
        self._release = weakref.finalize(self, stack.close)

    def _open(
        self, reader: AnyReader, points_topic: str | None, second_return_topic: str | None, odometry_topic: str | None
    ) -> None:
        map_sqlite(reader)
        self.contents = BagTopics.of(reader)
        self.ros2 = self.contents.ros2
        self._decoder = MessageDecoder(ros2=self.ros2)
        self.plan = plan_topics(
            self.contents.types,
            origin=self.origin,
            points_topic=points_topic,
            second_return_topic=second_return_topic,
            odometry_topic=odometry_topic,
            have_meta=self.meta is not None,
        )
        plan = self.plan
        needed = [plan.points, plan.second_return, plan.packets, plan.metadata, plan.odometry]
        if plan.odometry is not None and TF_STATIC_TOPIC in self.contents.types:
            needed.append(TF_STATIC_TOPIC)
        require_definitions(reader, topic_connections(reader, needed), origin=self.origin)
        self.sensor_info = self._sensor_info(reader)
        self.beam_table = None if self.sensor_info is None else BeamTable.from_sensor_info(self.sensor_info)
        self.sensor_frame = self._first_cloud_frame(reader)
        self.trajectory: BagTrajectory | None = self._read_trajectory(reader)

    def __getstate__(self) -> dict[str, Any]:
        """Picklable state: without the reader kept open from opening."""
        state = self.__dict__.copy()
        state["_kept"] = None
        state.pop("_release", None)
        return state

    @contextmanager
    def _reader(self) -> Iterator[AnyReader]:
        """The reader kept open from opening the source (the first time), else a newly opened one."""
        kept, self._kept = self._kept, None
        if kept is None:
            with open_reader(self.paths, self.origin) as reader:
                map_sqlite(reader)
                yield reader
            return
        self._release.detach()
        stack, reader = kept
        with stack:
            yield reader

    def _messages(
        self,
        reader: AnyReader,
        *topics: str | None,
        sparse: bool = False,
        select: bool = False,
        undecoded: str | None = None,
    ) -> Generator[tuple[Connection, int, Any], None, None]:
        """The decoded messages of ``topics`` (see :func:`~dustdata.formats.ros.bag_read.read_messages`)."""
        connections = topic_connections(reader, topics)
        return read_messages(
            reader, connections, self._decoder, origin=self.origin, sparse=sparse, select=select, undecoded=undecoded
        )

    # ------------------------------------------------------------------ opening

    def _sensor_info(self, reader: AnyReader) -> SensorInfo | None:
        if self.meta is not None:
            from dustdata.formats.ouster.metadata import parse_metadata  # noqa: PLC0415 - Ouster bags only

            return parse_metadata(self.meta)
        if self.plan.metadata is None:
            return None
        messages = self._messages(reader, self.plan.metadata, sparse=True)
        return sensor_info(
            messages, packets=self.plan.packets is not None, origin=f"{self.origin}:{self.plan.metadata}"
        )

    def _first_cloud_frame(self, reader: AnyReader) -> str:
        """The first cloud's coordinate frame (its stamp offset noted for ``describe``); ``os_sensor`` for packets."""
        if self.plan.points is None:
            return "os_sensor"
        for _, receive_ns, message in self._messages(reader, self.plan.points):
            self.first_cloud_offset_ns = stamp_ns(message.header.stamp) - receive_ns
            return str(message.header.frame_id)
        raise BagError(f"{self.origin}: topic {self.plan.points} has no messages")

    def _read_trajectory(self, reader: AnyReader) -> BagTrajectory | None:
        plan = self.plan
        if plan.odometry is None or plan.odometry_type is None:
            return None
        # One pass for both topics: MCAP and split bags read every chunk whatever the topic.
        static_topic = TF_STATIC_TOPIC if self.base_to_sensor is None and plan.odometry != TF_STATIC_TOPIC else None
        pose = PoseTopic(
            topic=plan.odometry,
            sensor_frame=self.sensor_frame,
            use_receive_time=self.time_source == "receive",
            base_to_sensor=self.base_to_sensor,
            strict=self.strict,
            origin=self.origin,
        )
        if plan.odometry_type != ODOMETRY_TYPE:
            messages = self._messages(reader, plan.odometry, static_topic, sparse=True)
            return build_trajectory(messages, msgtype=plan.odometry_type, pose=pose)
        raws, static = self._odometry_bytes(reader, plan.odometry, static_topic)
        with read_errors(self.origin):
            batch = self._decoder.odometry_batch(reader, [raw for _, _, raw in raws])
            if batch is None:  # an unusual layout: every message decoded on its own
                decoded = [(item, when, self._decoder.read(reader, raw, ODOMETRY_TYPE)) for item, when, raw in raws]
        if batch is None:
            return build_trajectory([*static, *decoded], msgtype=ODOMETRY_TYPE, pose=pose)
        receive_ns = np.array([when for _, when, _ in raws], dtype=np.int64)
        transforms = [transform for _, _, message in static for transform in message.transforms]
        return odometry_trajectory(batch, receive_ns, transforms, pose=pose)

    def _odometry_bytes(
        self, reader: AnyReader, odometry: str, static_topic: str | None
    ) -> tuple[list[tuple[Connection, int, bytes]], list[tuple[Connection, int, Any]]]:
        """The odometry messages (their bytes) and the decoded ``/tf_static`` messages, in one pass."""
        raws: list[tuple[Connection, int, bytes]] = []
        static: list[tuple[Connection, int, Any]] = []
        messages = self._messages(reader, odometry, static_topic, sparse=True, undecoded=odometry)
        with closing(messages):
            for connection, receive_ns, message in messages:
                if connection.topic == odometry:
                    raws.append((connection, receive_ns, bytes(message)))
                else:
                    static.append((connection, receive_ns, message))
        return raws, static

    # ------------------------------------------------------------------ Source protocol

    def input_files(self) -> list[Path]:
        """The bag files (a ROS 2 directory's storage files and metadata)."""
        files: list[Path] = []
        for path in self.paths:
            files.extend(sorted(item for item in path.iterdir() if item.is_file()) if path.is_dir() else [path])
        return files

    def progress_fraction(self) -> float | None:
        """Share of the bag's lidar messages read so far by :meth:`frames`; None when the bag has no count."""
        topic = self.plan.points or self.plan.packets
        total = self.contents.counts.get(topic, 0) if topic is not None else 0
        return min(self._lidar_read / total, 1.0) if total else None

    def odometry_span(self) -> tuple[int, int] | None:
        """First and last odometry time (in the frames' clock), or None without odometry."""
        return None if self.trajectory is None else self.trajectory.trajectory.span

    def poses_at(self, times_ns: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """``world <- sensor`` at the given times (n x 4 x 4); error outside the odometry span."""
        if self.trajectory is None:
            raise OdometryError(f"{self.origin}: the bag has no odometry")
        return self.trajectory.trajectory.pose_at(np.asarray(times_ns, dtype=np.int64).reshape(-1))

    def frames(self, recording: str, *, keep_partial: bool = False) -> Iterator[Frame]:
        """The bag's sweeps as Frames with poses, renumbered after frames outside the odometry are dropped."""
        plan = self.plan
        lidar_topic = plan.points or plan.packets
        self._lidar_read = 0
        with self._reader() as reader:
            # Read in this thread: with a background reader (prefetch) the two threads mostly wait for each
            # other's GIL and caches (measured slower on two loaded cores); the reads release the GIL anyway.
            messages = self._messages(
                reader, plan.points, plan.second_return, plan.packets, select=plan.packets is None
            )
            with closing(messages):
                counted = self._counted(messages, lidar_topic)
                if plan.packets is not None:
                    assert self.sensor_info is not None
                    raw = packet_frames(
                        counted,
                        recording,
                        self.sensor_info,
                        topic=plan.packets,
                        time_source=self.time_source,
                        keep_partial=keep_partial,
                    )
                else:
                    assert plan.points is not None
                    topics = CloudTopics(plan.points, plan.second_return, self.time_source, self.ros2, self.beam_table)
                    raw = cloud_frames(counted, recording, topics)
                yield from posed_frames(
                    raw,
                    self.trajectory,
                    lidar_topic=lidar_topic,
                    receive_time=self.time_source == "receive",
                    deskew_sweeps=self.deskew,
                    strict=self.strict,
                    origin=self.origin,
                )

    def _counted(self, messages: Iterator[tuple[Connection, int, Any]], topic: str | None) -> Iterator[Any]:
        """``messages``, counting those of ``topic`` for :meth:`progress_fraction`."""
        for item in messages:
            if item[0].topic == topic:
                self._lidar_read += 1
            yield item

    # ------------------------------------------------------------------ info

    def describe(self) -> str:
        """Topics with types, counts and rates, the time span, and what will be read."""
        listing = topic_lines(self.path, self.contents, files=len(self.input_files()))
        plan = plan_lines(
            self.plan,
            sensor_frame=self.sensor_frame,
            meta=self.meta,
            sensor_info=self.sensor_info,
            trajectory=self.trajectory,
            first_cloud_offset_ns=self.first_cloud_offset_ns,
            time_source=self.time_source,
        )
        return "\n".join([*listing, *plan])


def _matrix(values: npt.ArrayLike, origin: str) -> npt.NDArray[np.float64]:
    matrix = np.asarray(values, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ConfigError(f"{origin}: base_to_sensor must be a finite 4x4 matrix, got shape {matrix.shape}")
    return matrix


__all__ = ["NO_ODOMETRY", "BagSource"]
