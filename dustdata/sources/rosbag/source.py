"""ROS bags as a :class:`~dustdata.sources.base.Source`: point clouds or raw Ouster packets, with poses.

Reads ROS 1 ``.bag`` files (one, or a directory of split files), ROS 2 bag directories
(sqlite3, MCAP) and bare ``.mcap``/``.db3`` files through rosbags' ``AnyReader``.
Lidar data is either ``sensor_msgs/PointCloud2`` (any layout, see
:mod:`dustdata.formats.ros.pointcloud2`; a second-return cloud of the same stamp becomes
echo 1) or raw ``ouster_ros/msg/PacketMsg`` packets decoded by the PCAP source's code.

Each frame's pose is ``world <- sensor`` at ``t_start_ns`` from the bag's odometry
(:mod:`dustdata.sources.rosbag.poses`); frames outside the odometry span are dropped with a
warning (an error with ``strict``). Lidar and odometry stamps on different clocks are an
error that points to ``time_source="receive"`` (the bag's receive time for both).

Reading speed: message bytes come through :mod:`dustdata.formats.ros.bag_read` where it
can (single ROS 1 bags, MCAP, sqlite3: no per-message copies, sparse topics through the
index), clouds, odometry and transforms are parsed from their bytes
(:mod:`dustdata.formats.ros.wire`), a pair of returns becomes one frame in one pass
(:func:`~dustdata.formats.ros.pointcloud2.build_columns`), and the reader opened for the
bag's metadata and odometry serves the first pass over the lidar data.
"""

from __future__ import annotations

import warnings
import weakref
from contextlib import ExitStack, closing, contextmanager
from dataclasses import dataclass, replace
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from rosbags.highlevel import AnyReader

from dustdata.errors import BagError, ConfigError, DustdataError, MetadataError, OdometryError
from dustdata.formats.ros.bag_read import fast_messages, map_sqlite
from dustdata.formats.ros.messages import register_missing, typestore_for
from dustdata.formats.ros.pointcloud2 import BeamTable, ValidPoints, build_columns, select_points
from dustdata.formats.ros.wire import parse_odometry, parse_pointcloud2, parse_tf, same_cloud, same_odometry, same_tf
from dustdata.frame import Frame
from dustdata.poses import deskew as deskew_frame
from dustdata.sources.rosbag.poses import BagTrajectory, build_trajectory, stamp_ns
from dustdata.sources.rosbag.topics import (
    CLOUD_TYPE,
    NO_ODOMETRY,
    ODOMETRY_TYPE,
    TF_STATIC_TOPIC,
    TF_TYPE,
    TopicPlan,
    plan_topics,
    topic_listing,
)

if TYPE_CHECKING:
    from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence

    import numpy.typing as npt
    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore

    from dustdata.formats.ouster.metadata import SensorInfo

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
    """One cloud waiting to become a frame: its valid points are found, their columns not yet built."""

    stamp_ns: int
    receive_ns: int
    seq: int
    coord_frame: str
    valid: ValidPoints

    @property
    def time_shift_ns(self) -> int:
        """Receive minus stamp time (added to the point times when the receive time is the clock)."""
        return self.receive_ns - self.stamp_ns


_WIRE_PARSERS: dict[str, tuple[Callable[..., Any], Callable[[Any, object], bool]]] = {
    CLOUD_TYPE: (parse_pointcloud2, same_cloud),
    ODOMETRY_TYPE: (parse_odometry, same_odometry),
    TF_TYPE: (parse_tf, same_tf),
}


@cache
def _reference_store(*, ros2: bool) -> Typestore:
    """The standard message definitions the wire parsers implement (read only)."""
    return typestore_for(ros2=ros2)


def _definitions(store: Typestore, msgtype: str) -> dict[str, Any]:
    """``msgtype``'s field definitions and those of every type it nests."""
    found: dict[str, Any] = {}
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in found or name not in store.fielddefs:
            continue
        found[name] = store.fielddefs[name]
        stack: list[Any] = [found[name]]
        while stack:
            item = stack.pop()
            if isinstance(item, str):
                todo.append(item)
            elif isinstance(item, tuple | list):
                stack.extend(item)
    return found


class _WireReader:
    """Deserializes messages, reading PointCloud2 (points not copied) and Odometry from their bytes.

    A type whose definitions in the bag are the standard ones is read by the wire
    parser; otherwise its first message is also deserialized generically, and if the
    two disagree (an unusual definition) every message of the type goes through the
    generic deserializer. The verdicts are kept for the source's later passes.
    """

    def __init__(self, *, ros2: bool) -> None:
        self.ros2 = ros2
        self.trusted: dict[str, bool] = {}

    def read(self, reader: AnyReader, raw: bytes | memoryview, msgtype: str) -> Any:
        parsers = _WIRE_PARSERS.get(msgtype)
        trusted = self.trusted.get(msgtype)
        if parsers is None or trusted is False:
            return reader.deserialize(bytes(raw) if isinstance(raw, memoryview) else raw, msgtype)
        parse, same = parsers
        wire = parse(raw, ros2=self.ros2)
        if trusted is None:
            standard = _definitions(reader.typestore, msgtype) == _definitions(
                _reference_store(ros2=self.ros2), msgtype
            )
            if standard and wire is not None:
                self.trusted[msgtype] = True
                return wire
            message = reader.deserialize(bytes(raw), msgtype)
            self.trusted[msgtype] = wire is not None and same(wire, message)
            return message
        return wire if wire is not None else reader.deserialize(bytes(raw), msgtype)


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
            map_sqlite(reader)
            self.ros2 = reader.is2
            self._wire = _WireReader(ros2=reader.is2)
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
        except BaseException:
            stack.close()
            raise
        if self.deskew and self.trajectory is None:
            stack.close()
            raise OdometryError(f"{self.origin}: deskew needs odometry, and the bag has none in use")
        # The first pass over the lidar data reuses this reader: opening one costs as much as reading many frames.
        self._kept: tuple[ExitStack, AnyReader] | None = (stack, reader)
        self._release = weakref.finalize(self, stack.close)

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
        self,
        reader: AnyReader,
        connections: list[Connection],
        *,
        sparse: bool = False,
        select: bool = False,
    ) -> Generator[tuple[Connection, int, Any], None, None]:
        """Deserialized messages in receive-time order; read errors name the bag.

        Close this generator before closing ``reader``. ``sparse`` topics (a small part
        of the bag's bytes) are read through the bag's message index. With ``select``
        each message is a PointCloud2 and comes as ``(message, its valid points)``:
        finding them touches every byte of the cloud, which is cheapest right where the
        bytes were just read. (A background reading thread was measured slower here.)
        """
        fast = fast_messages(reader, connections, indexed=sparse)
        raw_items: Iterator[tuple[Connection, int, bytes | memoryview]] = (
            reader.messages(connections=connections) if fast is None else fast
        )
        wire = self._wire

        def decoded() -> Iterator[tuple[Connection, int, Any]]:
            for connection, receive_ns, raw in raw_items:
                message = wire.read(reader, raw, connection.msgtype)
                if select:
                    message = (message, select_points(message, origin=f"{self.origin}:{connection.topic}"))
                yield connection, int(receive_ns), message

        iterator = decoded()
        try:
            while True:
                try:
                    item = next(iterator, None)
                    if item is None:
                        return
                    connection, receive_ns, message = item
                except DustdataError:
                    raise
                except Exception as error:  # noqa: BLE001 - corrupt chunks fail in struct, zlib, lz4, ...
                    raise BagError(f"{self.origin}: corrupt or unreadable bag: {_one_line(error)}") from None
                yield connection, receive_ns, message
        finally:
            close = getattr(iterator, "close", None)
            if close is not None:
                close()

    def _sensor_info(self, reader: AnyReader) -> SensorInfo | None:
        from dustdata.formats.ouster.metadata import parse_metadata, parse_metadata_text  # noqa: PLC0415 - packets only

        if self.meta is not None:
            return parse_metadata(self.meta)
        if self.plan.metadata is None:
            return None
        for _, _, message in self._messages(reader, self._connections(reader, self.plan.metadata), sparse=True):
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
            reader, self._connections(reader, plan.odometry, static_topic), sparse=True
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

    def progress_fraction(self) -> float | None:
        """Share of the bag's lidar messages read so far by :meth:`frames`; None when the bag has no count."""
        topic = self.plan.points or self.plan.packets
        total = self.counts.get(topic, 0) if topic is not None else 0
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
        raw = self._packet_frames(recording, keep_partial) if self.plan.packets else self._cloud_frames(recording)
        yield from self._posed(raw)

    # ------------------------------------------------------------------ clouds

    def _decode(self, receive_ns: int, message: Any, valid: ValidPoints, index: int) -> _Cloud:
        stamp = stamp_ns(message.header.stamp)
        seq = index if self.ros2 else int(message.header.seq)  # ROS 2 headers carry no sequence number
        return _Cloud(stamp, receive_ns, seq, str(message.header.frame_id), valid)

    def _cloud_frames(self, recording: str) -> Iterator[tuple[Frame, int]]:
        first_topic, second_topic = self.plan.points, self.plan.second_return
        dual = second_topic is not None
        counts = {first_topic: 0, second_topic: 0}
        self._lidar_read = 0
        pending: list[tuple[int, _Cloud]] = []
        with self._reader() as reader:
            connections = self._connections(reader, first_topic, second_topic)
            # Read in this thread: with a background reader (prefetch) the two threads mostly wait for each
            # other's GIL and caches (measured slower on two loaded cores); the reads release the GIL anyway.
            with closing(self._messages(reader, connections, select=True)) as messages:
                for connection, receive_ns, (message, valid) in messages:
                    echo = 0 if connection.topic == first_topic else 1
                    pending.append((echo, self._decode(receive_ns, message, valid, counts[connection.topic])))
                    counts[connection.topic] += 1
                    self._lidar_read = counts[first_topic]
                    for first, second in _pair_returns(pending, dual=dual, final=False):
                        yield self._frame(recording, first, second, paired=dual)
        for first, second in _pair_returns(pending, dual=dual, final=True):
            yield self._frame(recording, first, second, paired=dual)

    def _frame(self, recording: str, first: _Cloud, second: _Cloud | None, *, paired: bool) -> tuple[Frame, int]:
        receive = self.time_source == "receive"
        clouds = [first] if second is None else [first, second]
        parts = [(cloud.valid, echo, cloud.time_shift_ns if receive else 0) for echo, cloud in enumerate(clouds)]
        points = build_columns(parts, beam_table=self.beam_table)
        times = points["t_ns"]
        shift = first.time_shift_ns if receive else 0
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
        from dustdata.sources.ouster_frames import frames_from_packets  # noqa: PLC0415 - packets only

        assert self.sensor_info is not None
        last_receive = [0]
        self._lidar_read = 0

        def packets(reader: AnyReader) -> Iterable[bytes]:
            for _, receive_ns, message in self._messages(reader, self._connections(reader, self.plan.packets)):
                last_receive[0] = receive_ns
                self._lidar_read += 1
                yield np.asarray(message.buf, dtype=np.uint8).tobytes()

        with self._reader() as reader:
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
                    f"{bag_trajectory.topic} ({dropped} frames); without poses: --odometry-topic none"
                )
            warnings.warn(
                f"{self.origin}: dropped {dropped} frames outside the odometry span {first}..{last} ns", stacklevel=2
            )

    # ------------------------------------------------------------------ info

    def describe(self) -> str:
        """Topics with types, counts and rates, the time span, and what will be read."""
        listing = topic_lines(
            self.path,
            ros2=self.ros2,
            files=len(self.input_files()),
            topics=self.topics,
            counts=self.counts,
            span_ns=(self.start_ns, self.end_ns),
        )
        return "\n".join([*listing, *self._describe_plan(self.plan)])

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


def topic_lines(
    path: Path,
    *,
    ros2: bool,
    files: int,
    topics: Mapping[str, str],
    counts: Mapping[str, int],
    span_ns: tuple[int, int],
) -> list[str]:
    """The bag part of ``dustdata info``: kind, time span, and every topic with count, rate and type."""
    start_ns, end_ns = span_ns
    duration_s = max(end_ns - start_ns, 0) / 1e9
    kind = "ROS 2" if ros2 else "ROS 1"
    lines = [
        f"{path}: {kind} bag, {files} file(s)",
        f"  time span: {start_ns} .. {end_ns} ns ({duration_s:.3f} s), {sum(counts.values())} msgs",
        "  topics:",
    ]
    width = max((len(topic) for topic in topics), default=0)
    for topic, msgtype in sorted(topics.items()):
        count = counts.get(topic, 0)
        rate = f"{count / duration_s:8.2f} Hz" if duration_s > 0 else "       - Hz"
        lines.append(f"    {topic:<{width}}  {count:7d}  {rate}  {msgtype}")
    return lines


def describe_topics(path: Path) -> str:
    """``dustdata info`` for a bag without lidar data: its topics, and that nothing can be ingested."""
    paths = bag_paths(Path(path))
    with open_reader(paths, str(path)) as reader:
        listing = topic_lines(
            Path(path),
            ros2=reader.is2,
            files=len(paths),
            topics={topic: info.msgtype or "" for topic, info in reader.topics.items()},
            counts={topic: info.msgcount for topic, info in reader.topics.items()},
            span_ns=(int(reader.start_time), int(reader.end_time)),
        )
    return "\n".join([*listing, "  lidar: none (no point clouds or Ouster packets: nothing to ingest)"])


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
