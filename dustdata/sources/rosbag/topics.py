"""Which topics of a bag hold the lidar data and the odometry: explicit choice or auto-detection.

When nothing is configured, a bag with one candidate of a kind uses it; ouster-ros'
``<ns>/points`` + ``<ns>/points2`` pair is recognised as first and second return. When
the choice is ambiguous or a configured topic is missing, the error lists the topics
that exist so the user can pick one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from dustdata.errors import BagError
from dustdata.formats.ros.messages import CLOUD_TYPE, ODOMETRY_TYPE, STRING_TYPE, TF_TYPE

if TYPE_CHECKING:
    from collections.abc import Mapping

PACKET_TYPE_SUFFIX = "/msg/PacketMsg"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"

#: ``odometry_topic`` value that turns odometry off.
NO_ODOMETRY = "none"


@dataclass(frozen=True)
class TopicPlan:
    """The topics a bag source reads.

    Either ``points`` (PointCloud2, with an optional ``second_return``) or ``packets``
    (raw Ouster lidar packets with their ``metadata`` String topic) is set.
    ``odometry`` is an Odometry topic or ``/tf``; ``metadata`` may accompany clouds too
    (ouster-ros publishes it), giving the beam table.
    """

    points: str | None
    second_return: str | None
    packets: str | None
    metadata: str | None
    odometry: str | None
    odometry_type: str | None


class NoLidarError(BagError):
    """The bag holds no lidar data: it cannot be ingested, but it can still be described."""


def topic_listing(topics: Mapping[str, str]) -> str:
    """``/a (type), /b (type)`` for error messages."""
    return ", ".join(f"{name} ({msgtype})" for name, msgtype in sorted(topics.items())) or "none"


def _of_type(topics: Mapping[str, str], msgtype: str) -> list[str]:
    return sorted(name for name, kind in topics.items() if kind == msgtype)


def _require(topics: Mapping[str, str], name: str, allowed: set[str], what: str, origin: str) -> str:
    msgtype = topics.get(name)
    if msgtype is None:
        raise BagError(f"{origin}: no topic {name!r} for {what}; topics: {topic_listing(topics)}")
    if msgtype not in allowed and not (msgtype.endswith(PACKET_TYPE_SUFFIX) and PACKET_TYPE_SUFFIX in allowed):
        raise BagError(f"{origin}: topic {name} is {msgtype}, not usable as {what} ({', '.join(sorted(allowed))})")
    return name


def _pick_points(topics: Mapping[str, str], second: str | None, origin: str) -> str | None:
    clouds = [name for name in _of_type(topics, CLOUD_TYPE) if name != second]
    firsts = [name for name in clouds if not (name.endswith("points2") and name[:-1] in clouds)]
    if len(firsts) == 1:
        return firsts[0]
    if not firsts:
        return None
    ouster = [name for name in firsts if name.endswith("/points")]
    if len(ouster) == 1:
        return ouster[0]
    raise BagError(
        f"{origin}: several point cloud topics ({', '.join(firsts)}); choose one with --points-topic; "
        f"topics: {topic_listing(topics)}"
    )


def _pick_packets(topics: Mapping[str, str], origin: str) -> str | None:
    packets = sorted(name for name, kind in topics.items() if kind.endswith(PACKET_TYPE_SUFFIX))
    lidar = [name for name in packets if "lidar" in name] or packets
    if len(lidar) > 1:
        raise BagError(
            f"{origin}: several lidar packet topics ({', '.join(lidar)}); choose one with --points-topic; "
            f"topics: {topic_listing(topics)}"
        )
    return lidar[0] if lidar else None


def _pick_metadata(topics: Mapping[str, str], near: str | None) -> str | None:
    strings = [name for name in _of_type(topics, STRING_TYPE) if name.rstrip("/").endswith("metadata")]
    if near is not None:
        namespace = near.rsplit("/", 1)[0]
        same = [name for name in strings if name.rsplit("/", 1)[0] == namespace]
        strings = same or strings
    return strings[0] if len(strings) == 1 else None


def _pick_odometry(topics: Mapping[str, str], chosen: str | None, origin: str) -> tuple[str | None, str | None]:
    if chosen == NO_ODOMETRY:
        return None, None
    allowed = {ODOMETRY_TYPE, TF_TYPE}
    if chosen is not None:
        name = _require(topics, chosen, allowed, "odometry", origin)
        return name, topics[name]
    odometry = _of_type(topics, ODOMETRY_TYPE)
    if len(odometry) > 1:
        raise BagError(
            f"{origin}: several odometry topics ({', '.join(odometry)}); choose one with --odometry-topic "
            f"(or --odometry-topic {NO_ODOMETRY})"
        )
    if odometry:
        return odometry[0], ODOMETRY_TYPE
    if topics.get(TF_TOPIC) == TF_TYPE:
        return TF_TOPIC, TF_TYPE
    return None, None


def plan_topics(
    topics: Mapping[str, str],
    *,
    origin: str,
    points_topic: str | None = None,
    second_return_topic: str | None = None,
    odometry_topic: str | None = None,
    have_meta: bool = False,
) -> TopicPlan:
    """Choose the topics to read from ``topics`` (name -> message type).

    Raises:
        BagError: a configured topic is missing or of the wrong type, the choice is
            ambiguous, or the bag holds neither point clouds nor lidar packets.
    """
    second = None
    if second_return_topic is not None:
        second = _require(topics, second_return_topic, {CLOUD_TYPE}, "the second return", origin)
    if points_topic is not None:
        chosen = _require(topics, points_topic, {CLOUD_TYPE, PACKET_TYPE_SUFFIX}, "the lidar data", origin)
        is_cloud = topics[chosen] == CLOUD_TYPE
        points, packets = (chosen, None) if is_cloud else (None, chosen)
    else:
        points = _pick_points(topics, second, origin)
        packets = None if points is not None else _pick_packets(topics, origin)
    if points is None and packets is None:
        raise NoLidarError(
            f"{origin}: no point clouds ({CLOUD_TYPE}) or Ouster lidar packets; topics: {topic_listing(topics)}"
        )
    if points is not None and second is None and topics.get(points + "2") == CLOUD_TYPE:
        second = points + "2"
    if packets is not None and second is not None:
        raise BagError(f"{origin}: a second-return cloud topic does not apply to raw packets ({packets})")
    metadata = _pick_metadata(topics, points or packets)
    if packets is not None and metadata is None and not have_meta:
        raise BagError(
            f"{origin}: lidar packets on {packets} but no single metadata topic (std_msgs/String named *metadata); "
            f"pass --meta; topics: {topic_listing(topics)}"
        )
    odometry, odometry_type = _pick_odometry(topics, odometry_topic, origin)
    return TopicPlan(points, second, packets, metadata, odometry, odometry_type)
