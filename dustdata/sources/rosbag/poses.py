"""Sensor trajectory of a bag: ``nav_msgs/Odometry`` or ``/tf``, composed with ``base_link <- sensor``.

The static ``base_link <- sensor`` transform comes from the config when given, else from
``/tf_static``; a sensor frame equal to the odometry child frame needs none. The per-topic
``stamp - receive time`` offset is kept so the source can tell when lidar and odometry
stamps are on different clocks.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import OdometryError
from dustdata.poses import Trajectory, from_odometry_messages, from_tf, static_transform
from dustdata.sources.rosbag.topics import ODOMETRY_TYPE, TF_STATIC_TOPIC

if TYPE_CHECKING:
    from collections.abc import Iterable

    import numpy.typing as npt

#: Preferred (parent, child) of the moving transform in ``/tf`` (REP 105).
TF_PREFERRED = (("odom", "base_link"), ("odom", "base_footprint"), ("map", "base_link"))


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time``."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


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


def build_trajectory(
    messages: Iterable[tuple[int, Any]],
    static: list[Any],
    *,
    topic: str,
    msgtype: str,
    sensor_frame: str,
    use_receive_time: bool,
    base_to_sensor: npt.NDArray[np.float64] | None,
    strict: bool,
    origin: str,
) -> BagTrajectory:
    """The ``world <- sensor`` trajectory of ``(receive_ns, message)`` pairs of one pose topic.

    ``static`` holds the ``TransformStamped`` items of ``/tf_static``.
    """
    where = f"{origin}:{topic}"
    samples: list[tuple[int, Any]] = []
    offsets: list[int] = []
    for receive_ns, message in messages:
        items = [message] if msgtype == ODOMETRY_TYPE else list(message.transforms)
        for item in items:
            stamp = stamp_ns(item.header.stamp)
            offsets.append(stamp - receive_ns)
            samples.append((receive_ns if use_receive_time else stamp, item))
    if not samples:
        raise OdometryError(f"{where}: no odometry messages")
    if msgtype == ODOMETRY_TYPE:
        motion = from_odometry_messages(samples, origin=where)
        source = "odometry"
    else:
        pairs = {(item.header.frame_id.lstrip("/"), item.child_frame_id.lstrip("/")) for _, item in samples}
        parent, child = _pick_tf_pair(pairs, where)
        motion = from_tf(samples, parent=parent, child=child, origin=where)
        source = "tf"
    tail, how = _static_tail(static, motion.child_frame, sensor_frame, base_to_sensor, strict=strict, origin=origin)
    return BagTrajectory(motion.with_tail(tail), topic, source, int(np.median(offsets)), how)
