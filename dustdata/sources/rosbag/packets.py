"""Raw Ouster packets in a bag (``ouster_ros/msg/PacketMsg``) to Frames, and the sensor metadata beside them.

The packets are decoded by the PCAP source's code
(:func:`dustdata.sources.ouster_frames.frames_from_packets`). The metadata comes from a
``--meta`` file or the bag's metadata topic; clouds use it too, for the beam table of
unorganized clouds.
"""

from __future__ import annotations

import warnings
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.errors import MetadataError

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    from rosbags.interfaces import Connection

    from dustdata.formats.ouster.metadata import SensorInfo
    from dustdata.frame import Frame


def sensor_info(messages: Iterable[tuple[Connection, int, Any]], *, packets: bool, origin: str) -> SensorInfo | None:
    """The sensor of the first metadata message; for clouds (not ``packets``) unreadable metadata only warns."""
    from dustdata.formats.ouster.metadata import parse_metadata_text  # noqa: PLC0415 - Ouster bags only

    for _, _, message in messages:
        if packets:
            return parse_metadata_text(str(message.data), origin=origin)
        try:  # clouds only need it to index unorganized points
            return parse_metadata_text(str(message.data), origin=origin)
        except MetadataError as error:
            warnings.warn(f"{error}; ring/column of unorganized clouds stay unknown", stacklevel=2)
            return None
    return None


def packet_frames(
    messages: Iterable[tuple[Connection, int, Any]],
    recording: str,
    info: SensorInfo,
    *,
    topic: str,
    time_source: str,
    keep_partial: bool,
) -> Iterator[tuple[Frame, int]]:
    """``(frame, sweep end minus receive time)`` of each sweep in the packet messages."""
    from dustdata.sources.ouster_frames import frames_from_packets  # noqa: PLC0415 - packets only

    last_receive = [0]

    def packets() -> Iterator[bytes]:
        for _, receive_ns, message in messages:
            last_receive[0] = receive_ns
            yield np.asarray(message.buf, dtype=np.uint8).tobytes()

    for frame in frames_from_packets(info, packets(), recording, keep_partial=keep_partial):
        # The sweep closes on the next sweep's first packet: its receive time stands for the sweep end.
        offset = frame.t_end_ns - last_receive[0]
        shifted = _shift_times(frame, -offset) if time_source == "receive" else frame
        attrs = {**frame.attrs, "source": "rosbag", "topic": topic}
        yield shifted.with_meta(attrs={**attrs, "time_source": time_source}), offset


def _shift_times(frame: Frame, shift_ns: int) -> Frame:
    points = {**frame.points, "t_ns": frame.points["t_ns"] + np.int64(shift_ns)}
    return replace(frame, points=points, t_start_ns=frame.t_start_ns + shift_ns, t_end_ns=frame.t_end_ns + shift_ns)
