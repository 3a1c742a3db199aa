"""A bag's sensor trajectory (``nav_msgs/Odometry`` or ``/tf`` with ``base_link <- sensor``) and frames posed on it.

The static ``base_link <- sensor`` transform comes from the config when given, else from
``/tf_static``; a sensor frame equal to the odometry child frame needs none. The per-topic
``stamp - receive time`` offset is kept so that lidar and odometry stamps on different
clocks are an error (:func:`posed_frames`) that points to the receive time.

Each frame's pose is ``world <- sensor`` at ``t_start_ns``; frames outside the odometry
span are dropped with a warning (an error with ``strict``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import OdometryError
from dustdata.formats.ros.messages import ODOMETRY_TYPE, stamp_ns
from dustdata.poses import Trajectory, deskew, from_odometry_messages, from_tf, static_transform
from dustdata.sources.rosbag.topics import TF_STATIC_TOPIC

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    import numpy.typing as npt
    from rosbags.interfaces import Connection

    from dustdata.formats.ros.wire import OdometryBatch
    from dustdata.frame import Frame

#: Preferred (parent, child) of the moving transform in ``/tf`` (REP 105).
TF_PREFERRED = (("odom", "base_link"), ("odom", "base_footprint"), ("map", "base_link"))

#: Lidar and odometry stamps whose offsets to the receive time differ more than this are on different clocks.
CLOCK_TOLERANCE_NS = 1_000_000_000


@dataclass(frozen=True)
class BagTrajectory:
    """The sensor trajectory and how it was built.

    ``clock_offset_ns`` is the median ``header stamp - receive time`` of the pose
    messages; ``source`` says ``odometry`` or ``tf``; ``base_to_sensor`` how the static
    part was found (``config``, ``tf_static``, ``same frame`` or ``assumed identity``).
    """

    trajectory: Trajectory
    topic: str
    source: str
    clock_offset_ns: int
    base_to_sensor: str


def _static_tail(
    static: list[Any],
    base: str,
    sensor: str,
    configured: npt.NDArray[np.float64] | None,
    *,
    strict: bool,
    origin: str,
) -> tuple[npt.NDArray[np.float64], str]:
    if configured is not None:
        return configured, "config"
    if base.lstrip("/") == sensor.lstrip("/") or not base:
        return np.eye(4), "same frame"
    found = static_transform(static, base, sensor, origin=f"{origin}:{TF_STATIC_TOPIC}")
    if found is not None:
        return found, "tf_static"
    message = f"{origin}: no static transform {base} -> {sensor} in {TF_STATIC_TOPIC} or the config"
    if strict:
        raise OdometryError(message)
    warnings.warn(f"{message}; assuming identity", stacklevel=2)
    return np.eye(4), "assumed identity"


def _pick_tf_pair(pairs: set[tuple[str, str]], origin: str) -> tuple[str, str]:
    for pair in TF_PREFERRED:
        if pair in pairs:
            return pair
    if len(pairs) == 1:
        return next(iter(pairs))
    listing = ", ".join(f"{parent} -> {child}" for parent, child in sorted(pairs)) or "none"
    raise OdometryError(f"{origin}: cannot tell the odometry transform in /tf among: {listing}")


@dataclass(frozen=True, slots=True)
class PoseTopic:
    """Where a bag's sensor poses come from and how they are read: one for every way of reading them."""

    topic: str
    sensor_frame: str
    use_receive_time: bool
    base_to_sensor: npt.NDArray[np.float64] | None
    strict: bool
    origin: str

    @property
    def where(self) -> str:
        """The bag and topic, for messages."""
        return f"{self.origin}:{self.topic}"

    def sensor_trajectory(
        self, motion: Trajectory, static: list[Any], source: str, clock_offset_ns: int
    ) -> BagTrajectory:
        """``motion`` (``world <- base``) with the ``base <- sensor`` tail: the config's or ``static``'s (tf_static)."""
        tail, how = _static_tail(
            static, motion.child_frame, self.sensor_frame, self.base_to_sensor, strict=self.strict, origin=self.origin
        )
        return BagTrajectory(motion.with_tail(tail), self.topic, source, clock_offset_ns, how)


def build_trajectory(
    messages: Iterable[tuple[Connection, int, Any]], *, msgtype: str, pose: PoseTopic
) -> BagTrajectory:
    """The ``world <- sensor`` trajectory of ``pose.topic`` among ``(connection, receive_ns, message)``.

    Messages of any other topic are ``/tf_static`` ones, for the ``base_link <- sensor`` transform.
    """
    samples: list[tuple[int, Any]] = []
    offsets: list[int] = []
    static: list[Any] = []
    for connection, receive_ns, message in messages:
        if connection.topic != pose.topic:
            static.extend(message.transforms)
            continue
        items = [message] if msgtype == ODOMETRY_TYPE else list(message.transforms)
        for item in items:
            stamp = stamp_ns(item.header.stamp)
            offsets.append(stamp - receive_ns)
            samples.append((receive_ns if pose.use_receive_time else stamp, item))
    if not samples:
        raise OdometryError(f"{pose.where}: no odometry messages")
    if msgtype == ODOMETRY_TYPE:
        return pose.sensor_trajectory(
            from_odometry_messages(samples, origin=pose.where), static, "odometry", int(np.median(offsets))
        )
    pairs = {(item.header.frame_id.lstrip("/"), item.child_frame_id.lstrip("/")) for _, item in samples}
    parent, child = _pick_tf_pair(pairs, pose.where)
    motion = from_tf(samples, parent=parent, child=child, origin=pose.where)
    return pose.sensor_trajectory(motion, static, "tf", int(np.median(offsets)))


def odometry_trajectory(
    batch: OdometryBatch, receive_ns: npt.NDArray[np.int64], static: Iterable[Any], *, pose: PoseTopic
) -> BagTrajectory:
    """The ``world <- sensor`` trajectory of Odometry messages read as arrays, as :func:`build_trajectory` makes it.

    ``static`` holds the ``/tf_static`` transforms for the ``base_link <- sensor`` transform.
    """
    motion = Trajectory.from_arrays(
        receive_ns if pose.use_receive_time else batch.stamps_ns,
        batch.positions,
        batch.orientations,
        origin=pose.where,
        parent_frame=batch.frame_id or "odom",
        child_frame=batch.child_frame_id or "base_link",
    )
    return pose.sensor_trajectory(motion, list(static), "odometry", int(np.median(batch.stamps_ns - receive_ns)))


def _check_clock(lidar_offset_ns: int, trajectory: BagTrajectory, *, lidar_topic: str | None, origin: str) -> None:
    if abs(lidar_offset_ns - trajectory.clock_offset_ns) <= CLOCK_TOLERANCE_NS:
        return
    raise OdometryError(
        f"{origin}: lidar stamps ({lidar_topic}) and odometry stamps ({trajectory.topic}) are on different "
        f"clocks (stamp minus receive time: lidar {lidar_offset_ns / 1e9:.3f} s, odometry "
        f"{trajectory.clock_offset_ns / 1e9:.3f} s); use the bag's receive time instead (--time-source receive)"
    )


def posed_frames(
    frames: Iterable[tuple[Frame, int]],
    bag_trajectory: BagTrajectory | None,
    *,
    lidar_topic: str | None,
    receive_time: bool,
    deskew_sweeps: bool,
    strict: bool,
    origin: str,
) -> Iterator[Frame]:
    """``(frame, stamp minus receive time)`` pairs as posed frames, renumbered after those outside the odometry.

    The first frame's offset is checked against the odometry's (unless the receive time is the clock).
    """
    kept = dropped = 0
    checked = receive_time
    for frame, offset in frames:
        if bag_trajectory is None:
            yield frame.with_meta(frame=kept, attrs={**frame.attrs, "pose": "none"})
            kept += 1
            continue
        if not checked:
            _check_clock(offset, bag_trajectory, lidar_topic=lidar_topic, origin=origin)
            checked = True
        trajectory = bag_trajectory.trajectory
        needed = [frame.t_start_ns, frame.t_end_ns] if deskew_sweeps else [frame.t_start_ns]
        if not np.all(trajectory.covers(needed)):
            first, last = trajectory.span
            if strict:
                raise OdometryError(
                    f"{origin}: frame at {frame.t_start_ns}..{frame.t_end_ns} ns lies outside the odometry "
                    f"span {first}..{last} ns of {bag_trajectory.topic}"
                )
            dropped += 1
            continue
        attrs = {**frame.attrs, "pose": bag_trajectory.source, "base_to_sensor": bag_trajectory.base_to_sensor}
        posed = frame.with_meta(frame=kept, pose=trajectory.pose_at(frame.t_start_ns), attrs=attrs)
        yield deskew(posed, trajectory) if deskew_sweeps else posed
        kept += 1
    if dropped and bag_trajectory is not None:
        first, last = bag_trajectory.trajectory.span
        if not kept:
            raise OdometryError(
                f"{origin}: no lidar frame lies within the odometry span {first}..{last} ns of "
                f"{bag_trajectory.topic} ({dropped} frames); without poses: --odometry-topic none"
            )
        warnings.warn(f"{origin}: dropped {dropped} frames outside the odometry span {first}..{last} ns", stacklevel=2)
