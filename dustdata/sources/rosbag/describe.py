"""What ``dustdata info`` prints for a bag: its topics with counts and rates, and what a source reads from it."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from dustdata.formats.ros.bag_read import BagTopics, bag_paths, open_reader
from dustdata.sources.rosbag.poses import CLOCK_TOLERANCE_NS

if TYPE_CHECKING:
    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.sources.rosbag.poses import BagTrajectory
    from dustdata.sources.rosbag.topics import TopicPlan


def topic_lines(path: Path, contents: BagTopics, *, files: int) -> list[str]:
    """The bag part of ``dustdata info``: kind, time span, and every topic with count, rate and type."""
    start_ns, end_ns = contents.start_ns, contents.end_ns
    duration_s = max(end_ns - start_ns, 0) / 1e9
    kind = "ROS 2" if contents.ros2 else "ROS 1"
    lines = [
        f"{path}: {kind} bag, {files} file(s)",
        f"  time span: {start_ns} .. {end_ns} ns ({duration_s:.3f} s), {sum(contents.counts.values())} msgs",
        "  topics:",
    ]
    width = max((len(topic) for topic in contents.types), default=0)
    for topic, msgtype in sorted(contents.types.items()):
        count = contents.counts.get(topic, 0)
        rate = f"{count / duration_s:8.2f} Hz" if duration_s > 0 else "       - Hz"
        lines.append(f"    {topic:<{width}}  {count:7d}  {rate}  {msgtype}")
    return lines


def plan_lines(
    plan: TopicPlan,
    *,
    sensor_frame: str,
    meta: Path | None,
    sensor_info: SensorInfo | None,
    trajectory: BagTrajectory | None,
    first_cloud_offset_ns: int | None,
    time_source: str,
) -> list[str]:
    """What a bag source reads: the lidar topics, the sensor, the odometry and the clock."""
    if plan.points is not None:
        second = f" + second return {plan.second_return}" if plan.second_return else ""
        lines = [f"  lidar: point clouds on {plan.points}{second} (frame {sensor_frame})"]
    else:
        lines = [f"  lidar: Ouster packets on {plan.packets}, metadata {plan.metadata or meta}"]
    if sensor_info is not None:
        lines.append(f"  sensor: {sensor_info.describe().splitlines()[0]}")
    if trajectory is None:
        lines.append("  odometry: none (poses are identity)")
    else:
        first, last = trajectory.trajectory.span
        lines.append(
            f"  odometry: {trajectory.source} on {trajectory.topic}, {first} .. {last} ns, "
            f"base -> sensor: {trajectory.base_to_sensor}"
        )
        offset = first_cloud_offset_ns
        if offset is not None and abs(offset - trajectory.clock_offset_ns) > CLOCK_TOLERANCE_NS:
            lines.append("  clocks: lidar and odometry stamps differ; ingest needs --time-source receive")
    lines.append(f"  time source: {time_source}")
    return lines


def describe_topics(path: Path) -> str:
    """``dustdata info`` for a bag without lidar data: its topics, and that nothing can be ingested."""
    paths = bag_paths(Path(path))
    with open_reader(paths, str(path)) as reader:
        listing = topic_lines(Path(path), BagTopics.of(reader), files=len(paths))
    return "\n".join([*listing, "  lidar: none (no point clouds or Ouster packets: nothing to ingest)"])
