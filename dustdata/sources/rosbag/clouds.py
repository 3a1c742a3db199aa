"""PointCloud2 messages to Frames: one cloud per frame, or a first and a second return paired by stamp.

A second-return cloud of the same stamp as a first-return cloud becomes echo 1 of the
first one's frame; the pair's columns are built in one pass
(:func:`dustdata.sources.rosbag.columns.build_columns`). A first return waits up to
:data:`PAIR_WINDOW` newer first returns for its second; one that never comes leaves the
frame marked ``second_return = missing``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from dustdata.formats.ros.messages import stamp_ns
from dustdata.frame import Frame
from dustdata.sources.rosbag.columns import build_columns

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    from rosbags.interfaces import Connection

    from dustdata.formats.ros.pointcloud2 import BeamTable, ValidPoints

#: First-return clouds held back while waiting for their second return.
PAIR_WINDOW = 4


@dataclass(frozen=True)
class Cloud:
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


@dataclass(frozen=True)
class CloudTopics:
    """How a bag's clouds become frames: the topics, the clock and the beam table of unorganized clouds."""

    points: str
    second_return: str | None
    time_source: str
    ros2: bool
    beam_table: BeamTable | None = None


def cloud_frames(
    messages: Iterable[tuple[Connection, int, tuple[Any, ValidPoints]]], recording: str, topics: CloudTopics
) -> Iterator[tuple[Frame, int]]:
    """``(frame, stamp minus receive time)`` of each cloud (pair), from ``(connection, receive_ns, (cloud, valid))``.

    Frames are numbered 0; ``frame_id`` is the header's ``seq`` (ROS 1) or the cloud's index on its topic (ROS 2).
    """
    dual = topics.second_return is not None
    counts = {topics.points: 0, topics.second_return: 0}
    pending: list[tuple[int, Cloud]] = []
    for connection, receive_ns, (message, valid) in messages:
        echo = 0 if connection.topic == topics.points else 1
        seq = counts[connection.topic] if topics.ros2 else int(message.header.seq)  # ROS 2 headers have no seq
        stamp = stamp_ns(message.header.stamp)
        pending.append((echo, Cloud(stamp, receive_ns, seq, str(message.header.frame_id), valid)))
        counts[connection.topic] += 1
        for first, second in pair_returns(pending, dual=dual, final=False):
            yield cloud_frame(recording, first, second, topics)
    for first, second in pair_returns(pending, dual=dual, final=True):
        yield cloud_frame(recording, first, second, topics)


def cloud_frame(recording: str, first: Cloud, second: Cloud | None, topics: CloudTopics) -> tuple[Frame, int]:
    """The frame of a first return (and its second), with the first's stamp minus receive time."""
    receive = topics.time_source == "receive"
    clouds = [first] if second is None else [first, second]
    parts = [(cloud.valid, echo, cloud.time_shift_ns if receive else 0) for echo, cloud in enumerate(clouds)]
    points = build_columns(parts, beam_table=topics.beam_table)
    times = points["t_ns"]
    shift = first.time_shift_ns if receive else 0
    start = int(times.min()) if len(times) else first.stamp_ns + shift
    end = int(times.max()) if len(times) else first.stamp_ns + shift
    attrs = {"source": "rosbag", "topic": topics.points, "time_source": topics.time_source}
    if topics.second_return is not None:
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


def pair_returns(pending: list[tuple[int, Cloud]], *, dual: bool, final: bool) -> Iterator[tuple[Cloud, Cloud | None]]:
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
