"""ROS bags as a :class:`~dustdata.sources.base.Source`: point clouds or raw Ouster packets, with poses.

Reads ROS 1 ``.bag`` files (one, or a directory of split files), ROS 2 bag directories
(sqlite3, MCAP) and bare ``.mcap``/``.db3`` files through rosbags' ``AnyReader``.
Lidar data is either ``sensor_msgs/PointCloud2`` (any layout, see
:mod:`dustdata.sources.pointcloud2`; a second-return cloud of the same stamp becomes
echo 1) or raw ``ouster_ros/msg/PacketMsg`` packets decoded by the PCAP source's code.

Each frame's pose is ``world <- sensor`` at ``t_start_ns`` from the bag's odometry
(:mod:`dustdata.sources.bagposes`); frames outside the odometry span are dropped with a
warning (an error with ``strict``). Lidar and odometry stamps on different clocks are an
error that points to ``time_source="receive"`` (the bag's receive time for both).
"""

from __future__ import annotations

import warnings
from contextlib import closing, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rosbags.highlevel import AnyReader

from dustdata.errors import BagError, ConfigError, DustdataError, MetadataError, OdometryError
from dustdata.frame import Frame
from dustdata.sources.bagposes import BagTrajectory, build_trajectory, stamp_ns
from dustdata.sources.bagtopics import (
    CLOUD_TYPE,
    NO_ODOMETRY,
    TF_STATIC_TOPIC,
    TopicPlan,
    plan_topics,
    topic_listing,
)
from dustdata.sources.cloudwire import parse_pointcloud2, same_cloud
from dustdata.sources.pointcloud2 import BeamTable, cloud_points
from dustdata.sources.prefetch import prefetched
from dustdata.sources.rosmsgs import register_missing, typestore_for
from dustdata.steps.odometry import deskew as deskew_frame

if TYPE_CHECKING:
    from collections.abc import Generator, Iterable, Iterator, Sequence

    import numpy.typing as npt
    from rosbags.interfaces import Connection

    from dustdata.sources.ouster import SensorInfo

TIME_SOURCES = ("header", "receive")

#: Lidar and odometry stamps whose offsets to the receive time differ more than this are on different clocks.
CLOCK_TOLERANCE_NS = 1_000_000_000

#: First-return clouds held back while waiting for their second return.
PAIR_WINDOW = 4


def bag_paths(path: Path) -> list[Path]:
    """The files or directory AnyReader opens for ``path``."""
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if not path.is_dir() or (path / "metadata.yaml").is_file():
        return [path]
    bags = sorted(path.glob("*.bag"))
    if bags:
        return bags
    singles = sorted([*path.glob("*.mcap"), *path.glob("*.db3")])
    if len(singles) == 1:
        return singles
    raise BagError(f"{path}: not a ROS bag directory (no metadata.yaml, .bag files or single .mcap/.db3)")


@contextmanager
def open_reader(paths: Sequence[Path], origin: str) -> Iterator[AnyReader]:
    """An open AnyReader; rosbags' errors become one-line :class:`BagError`."""
    try:
        reader = AnyReader(list(paths), default_typestore=typestore_for(ros2=True))
        reader.open()
    except Exception as error:  # noqa: BLE001 - rosbags raises many types on bad files
        raise BagError(f"{origin}: cannot read bag: {_one_line(error)}") from None
    try:
        yield reader
    finally:
        reader.close()


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return text[:300]


@dataclass(frozen=True)
class _Cloud:
    """One decoded cloud waiting to become a frame."""

    stamp_ns: int
    receive_ns: int
    seq: int
    coord_frame: str
    points: dict[str, npt.NDArray[Any]]


class _WireReader:
    """Deserializes messages, reading PointCloud2 from its bytes without copying the points.

    The first cloud is also deserialized generically; if the two disagree (an unusual
    definition in the bag), every cloud goes through the generic deserializer.
    """

    def __init__(self, *, ros2: bool) -> None:
        self.ros2 = ros2
        self.trusted: bool | None = None

    def read(self, reader: AnyReader, raw: bytes, msgtype: str) -> Any:
        if msgtype != CLOUD_TYPE or self.trusted is False:
            return reader.deserialize(raw, msgtype)
        cloud = parse_pointcloud2(raw, ros2=self.ros2)
        if self.trusted is None:
            message = reader.deserialize(raw, msgtype)
            self.trusted = cloud is not None and same_cloud(cloud, message)
            return message
        return cloud if cloud is not None else reader.deserialize(raw, msgtype)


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
        with open_reader(self.paths, self.origin) as reader:
            self.ros2 = reader.is2
            self.topics = {topic: info.msgtype or "" for topic, info in reader.topics.items()}
            self.counts = {topic: info.msgcount for topic, info in reader.topics.items()}
            self.start_ns, self.end_ns = int(reader.start_time), int(reader.end_time)
            self.plan = plan_topics(
                self.topics,
                origin=self.origin,
                points_topic=points_topic,
                second_return_topic=second_return_topic,
                odometry_topic=odometry_topic,
                have_meta=meta is not None,
            )
            self._check_definitions(reader)
            self.sensor_info = self._sensor_info(reader)
            self.beam_table = None if self.sensor_info is None else BeamTable.from_sensor_info(self.sensor_info)
            first = self._first_cloud(reader)
            self.sensor_frame = "os_sensor" if first is None else str(first.header.frame_id)
            self.trajectory: BagTrajectory | None = self._read_trajectory(reader)
        if self.deskew and self.trajectory is None:
            raise OdometryError(f"{self.origin}: deskew needs odometry, and the bag has none in use")

    # ------------------------------------------------------------------ opening

    def _connections(self, reader: AnyReader, *topics: str | None) -> list[Connection]:
        wanted = {topic for topic in topics if topic is not None}
        return [connection for connection in reader.connections if connection.topic in wanted]

    def _check_definitions(self, reader: AnyReader) -> None:
        plan = self.plan
        needed = [plan.points, plan.second_return, plan.packets, plan.metadata, plan.odometry]
        if plan.odometry is not None:
            needed.append(TF_STATIC_TOPIC if TF_STATIC_TOPIC in self.topics else None)
        for connection in self._connections(reader, *needed):
            if connection.msgtype not in reader.typestore.fielddefs:
                register_missing(reader.typestore, {connection.msgtype})
            if connection.msgtype not in reader.typestore.fielddefs:
                raise BagError(
                    f"{self.origin}: topic {connection.topic} has message type {connection.msgtype} "
                    "with no definition in the bag and none shipped with dustdata"
                )

    def _messages(
        self, reader: AnyReader, connections: list[Connection], *, prefetch: bool = False
    ) -> Generator[tuple[Connection, int, Any], None, None]:
        """Deserialized messages in receive-time order; read errors name the bag.

        With ``prefetch`` the bag is read in a background thread while the caller
        decodes; close this generator before closing ``reader``.
        """
        raw_items = reader.messages(connections=connections)
        iterator = prefetched(raw_items) if prefetch else raw_items
        wire = _WireReader(ros2=reader.is2)
        try:
            while True:
                try:
                    item = next(iterator, None)
                    if item is None:
                        return
                    connection, receive_ns, raw = item
                    message = wire.read(reader, raw, connection.msgtype)
                except DustdataError:
                    raise
                except Exception as error:  # noqa: BLE001 - corrupt chunks fail in struct, zlib, lz4, ...
                    raise BagError(f"{self.origin}: corrupt or unreadable bag: {_one_line(error)}") from None
                yield connection, int(receive_ns), message
        finally:
            close = getattr(iterator, "close", None)
            if close is not None:
                close()

    def _sensor_info(self, reader: AnyReader) -> SensorInfo | None:
        from dustdata.sources.ouster import parse_metadata, parse_metadata_text  # noqa: PLC0415 - packets only

        if self.meta is not None:
            return parse_metadata(self.meta)
        if self.plan.metadata is None:
            return None
        for _, _, message in self._messages(reader, self._connections(reader, self.plan.metadata)):
            origin = f"{self.origin}:{self.plan.metadata}"
            if self.plan.packets is not None:
                return parse_metadata_text(str(message.data), origin=origin)
            try:  # clouds only need it to index unorganized points
                return parse_metadata_text(str(message.data), origin=origin)
            except MetadataError as error:
                warnings.warn(f"{error}; ring/column of unorganized clouds stay unknown", stacklevel=2)
                return None
        return None

    def _first_cloud(self, reader: AnyReader) -> Any:
        if self.plan.points is None:
            return None
        for _, receive_ns, message in self._messages(reader, self._connections(reader, self.plan.points)):
            self.first_cloud_offset_ns = stamp_ns(message.header.stamp) - receive_ns
            return message
        raise BagError(f"{self.origin}: topic {self.plan.points} has no messages")

    def _read_trajectory(self, reader: AnyReader) -> BagTrajectory | None:
        plan = self.plan
        if plan.odometry is None or plan.odometry_type is None:
            return None
        # One pass for both topics: MCAP and split bags read every chunk whatever the topic.
        static_topic = TF_STATIC_TOPIC if self.base_to_sensor is None and plan.odometry != TF_STATIC_TOPIC else None
        static: list[Any] = []
        poses: list[tuple[int, Any]] = []
        for connection, receive, message in self._messages(
            reader, self._connections(reader, plan.odometry, static_topic)
        ):
            if connection.topic == plan.odometry:
                poses.append((receive, message))
            else:
                static.extend(message.transforms)
        return build_trajectory(
            poses,
            static,
            topic=plan.odometry,
            msgtype=plan.odometry_type,
            sensor_frame=self.sensor_frame,
            use_receive_time=self.time_source == "receive",
            base_to_sensor=self.base_to_sensor,
            strict=self.strict,
            origin=self.origin,
        )

    # ------------------------------------------------------------------ Source protocol

    def input_files(self) -> list[Path]:
        """The bag files (a ROS 2 directory's storage files and metadata)."""
        files: list[Path] = []
        for path in self.paths:
            files.extend(sorted(item for item in path.iterdir() if item.is_file()) if path.is_dir() else [path])
        return files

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
        raw = self._packet_frames(recording, keep_partial) if self.plan.packets else self._cloud_frames(recording)
        yield from self._posed(raw)

    # ------------------------------------------------------------------ clouds

    def _decode(self, connection: Connection, receive_ns: int, message: Any, echo: int, index: int) -> _Cloud:
        stamp = stamp_ns(message.header.stamp)
        shift = receive_ns - stamp if self.time_source == "receive" else 0
        points = cloud_points(
            message,
            origin=f"{self.origin}:{connection.topic}",
            echo=echo,
            time_shift_ns=shift,
            beam_table=self.beam_table,
        )
        seq = index if self.ros2 else int(message.header.seq)  # ROS 2 headers carry no sequence number
        return _Cloud(stamp, receive_ns, seq, str(message.header.frame_id), points)

    def _cloud_frames(self, recording: str) -> Iterator[tuple[Frame, int]]:
        first_topic, second_topic = self.plan.points, self.plan.second_return
        dual = second_topic is not None
        counts = {first_topic: 0, second_topic: 0}
        pending: list[tuple[int, _Cloud]] = []
        with open_reader(self.paths, self.origin) as reader:
            connections = self._connections(reader, first_topic, second_topic)
            with closing(self._messages(reader, connections, prefetch=True)) as messages:
                for connection, receive_ns, message in messages:
                    echo = 0 if connection.topic == first_topic else 1
                    pending.append(
                        (echo, self._decode(connection, receive_ns, message, echo, counts[connection.topic]))
                    )
                    counts[connection.topic] += 1
                    for first, second in _pair_returns(pending, dual=dual, final=False):
                        yield self._frame(recording, first, second, paired=dual)
        for first, second in _pair_returns(pending, dual=dual, final=True):
            yield self._frame(recording, first, second, paired=dual)

    def _frame(self, recording: str, first: _Cloud, second: _Cloud | None, *, paired: bool) -> tuple[Frame, int]:
        points = first.points
        if second is not None:
            points = {name: np.concatenate([points[name], second.points[name]]) for name in points}
        times = points["t_ns"]
        shift = first.receive_ns - first.stamp_ns if self.time_source == "receive" else 0
        start = int(times.min()) if len(times) else first.stamp_ns + shift
        end = int(times.max()) if len(times) else first.stamp_ns + shift
        attrs = {"source": "rosbag", "topic": str(self.plan.points), "time_source": self.time_source}
        if paired:
            attrs["second_return"] = "paired" if second is not None else "missing"
        frame = Frame(
            recording=recording,
            frame=0,
            frame_id=first.seq,
            t_start_ns=start,
            t_end_ns=end,
            points=points,
            coord_frame=first.coord_frame,
            attrs=attrs,
        )
        return frame, first.stamp_ns - first.receive_ns

    # ------------------------------------------------------------------ packets

    def _packet_frames(self, recording: str, keep_partial: bool) -> Iterator[tuple[Frame, int]]:
        from dustdata.sources.ouster import frames_from_packets  # noqa: PLC0415 - packets only

        assert self.sensor_info is not None
        last_receive = [0]

        def packets(reader: AnyReader) -> Iterable[tuple[int, bytes]]:
            for _, receive_ns, message in self._messages(reader, self._connections(reader, self.plan.packets)):
                last_receive[0] = receive_ns
                yield receive_ns, np.asarray(message.buf, dtype=np.uint8).tobytes()

        with open_reader(self.paths, self.origin) as reader:
            for frame in frames_from_packets(self.sensor_info, packets(reader), recording, keep_partial=keep_partial):
                # The sweep closes on the next sweep's first packet: its receive time stands for the sweep end.
                offset = frame.t_end_ns - last_receive[0]
                shifted = _shift_times(frame, -offset) if self.time_source == "receive" else frame
                attrs = {**frame.attrs, "source": "rosbag", "topic": str(self.plan.packets)}
                yield shifted.with_meta(attrs={**attrs, "time_source": self.time_source}), offset

    # ------------------------------------------------------------------ poses

    def _check_clock(self, lidar_offset_ns: int, trajectory: BagTrajectory) -> None:
        if self.time_source == "receive":
            return
        if abs(lidar_offset_ns - trajectory.clock_offset_ns) <= CLOCK_TOLERANCE_NS:
            return
        lidar = self.plan.points or self.plan.packets
        raise OdometryError(
            f"{self.origin}: lidar stamps ({lidar}) and odometry stamps ({trajectory.topic}) are on different "
            f"clocks (stamp minus receive time: lidar {lidar_offset_ns / 1e9:.3f} s, odometry "
            f"{trajectory.clock_offset_ns / 1e9:.3f} s); use the bag's receive time instead (--time-source receive)"
        )

    def _posed(self, frames: Iterable[tuple[Frame, int]]) -> Iterator[Frame]:
        bag_trajectory = self.trajectory
        kept = dropped = 0
        checked = False
        for frame, offset in frames:
            if bag_trajectory is None:
                yield frame.with_meta(frame=kept, attrs={**frame.attrs, "pose": "none"})
                kept += 1
                continue
            if not checked:
                self._check_clock(offset, bag_trajectory)
                checked = True
            trajectory = bag_trajectory.trajectory
            needed = [frame.t_start_ns, frame.t_end_ns] if self.deskew else [frame.t_start_ns]
            if not np.all(trajectory.covers(needed)):
                first, last = trajectory.span
                if self.strict:
                    raise OdometryError(
                        f"{self.origin}: frame at {frame.t_start_ns}..{frame.t_end_ns} ns lies outside the odometry "
                        f"span {first}..{last} ns of {bag_trajectory.topic}"
                    )
                dropped += 1
                continue
            attrs = {**frame.attrs, "pose": bag_trajectory.source, "base_to_sensor": bag_trajectory.base_to_sensor}
            posed = frame.with_meta(frame=kept, pose=trajectory.pose_at(frame.t_start_ns), attrs=attrs)
            yield deskew_frame(posed, trajectory) if self.deskew else posed
            kept += 1
        if dropped and bag_trajectory is not None:
            first, last = bag_trajectory.trajectory.span
            if not kept:
                raise OdometryError(
                    f"{self.origin}: no lidar frame lies within the odometry span {first}..{last} ns of "
                    f"{bag_trajectory.topic} ({dropped} frames)"
                )
            warnings.warn(
                f"{self.origin}: dropped {dropped} frames outside the odometry span {first}..{last} ns", stacklevel=2
            )

    # ------------------------------------------------------------------ info

    def describe(self) -> str:
        """Topics with types, counts and rates, the time span, and what will be read."""
        duration_s = max(self.end_ns - self.start_ns, 0) / 1e9
        kind = "ROS 2" if self.ros2 else "ROS 1"
        lines = [
            f"{self.path}: {kind} bag, {len(self.input_files())} file(s)",
            f"  time span: {self.start_ns} .. {self.end_ns} ns ({duration_s:.3f} s), {sum(self.counts.values())} msgs",
            "  topics:",
        ]
        width = max((len(topic) for topic in self.topics), default=0)
        for topic, msgtype in sorted(self.topics.items()):
            count = self.counts.get(topic, 0)
            rate = f"{count / duration_s:8.2f} Hz" if duration_s > 0 else "       - Hz"
            lines.append(f"    {topic:<{width}}  {count:7d}  {rate}  {msgtype}")
        lines.extend(self._describe_plan(self.plan))
        return "\n".join(lines)

    def _describe_plan(self, plan: TopicPlan) -> list[str]:
        if plan.points is not None:
            second = f" + second return {plan.second_return}" if plan.second_return else ""
            lines = [f"  lidar: point clouds on {plan.points}{second} (frame {self.sensor_frame})"]
        else:
            lines = [f"  lidar: Ouster packets on {plan.packets}, metadata {plan.metadata or self.meta}"]
        if self.sensor_info is not None:
            lines.append(f"  sensor: {self.sensor_info.describe().splitlines()[0]}")
        if self.trajectory is None:
            lines.append("  odometry: none (poses are identity)")
        else:
            first, last = self.trajectory.trajectory.span
            lines.append(
                f"  odometry: {self.trajectory.source} on {self.trajectory.topic}, {first} .. {last} ns, "
                f"base -> sensor: {self.trajectory.base_to_sensor}"
            )
            offset = self.first_cloud_offset_ns
            if offset is not None and abs(offset - self.trajectory.clock_offset_ns) > CLOCK_TOLERANCE_NS:
                lines.append("  clocks: lidar and odometry stamps differ; ingest needs --time-source receive")
        lines.append(f"  time source: {self.time_source}")
        return lines


def _pair_returns(
    pending: list[tuple[int, _Cloud]], *, dual: bool, final: bool
) -> Iterator[tuple[_Cloud, _Cloud | None]]:
    """Take (first, second-or-None) pairs off the front of ``pending`` (echo, cloud), in arrival order.

    A first return waits for the second return of the same stamp until
    ``PAIR_WINDOW`` newer first returns arrived (or the bag ended: ``final``);
    second returns whose first never came are dropped.
    """
    while pending:
        firsts = [index for index, (echo, _) in enumerate(pending) if echo == 0]
        if not firsts:
            if not (final or len(pending) > PAIR_WINDOW):
                return
            pending.pop(0)
            continue
        head = firsts[0]
        first = pending[head][1]
        if not dual:
            del pending[head]
            yield first, None
            continue
        match = next(
            (index for index, (echo, cloud) in enumerate(pending) if echo == 1 and cloud.stamp_ns == first.stamp_ns),
            None,
        )
        if match is not None:
            second = pending[match][1]
            for index in sorted((head, match), reverse=True):
                del pending[index]
            del pending[: min(head, match)]  # older second returns that lost their first
            yield first, second
        elif final or len(firsts) > PAIR_WINDOW:
            del pending[head]
            yield first, None
        else:
            return


def _matrix(values: npt.ArrayLike, origin: str) -> npt.NDArray[np.float64]:
    matrix = np.asarray(values, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise ConfigError(f"{origin}: base_to_sensor must be a finite 4x4 matrix, got shape {matrix.shape}")
    return matrix


def _shift_times(frame: Frame, shift_ns: int) -> Frame:
    points = {**frame.points, "t_ns": frame.points["t_ns"] + np.int64(shift_ns)}
    return replace(frame, points=points, t_start_ns=frame.t_start_ns + shift_ns, t_end_ns=frame.t_end_ns + shift_ns)


__all__ = ["NO_ODOMETRY", "BagSource", "bag_paths", "open_reader", "topic_listing"]
