"""PcapSource's runs of packets (one copy per batch) decode exactly like packet by packet."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pytest

from dustdata.formats.ouster.sweeps import SweepStats
from dustdata.formats.pcap.records import Datagram
from dustdata.formats.pcap.write import write_capture
from dustdata.sources.ouster_frames import frames_from_packets
from dustdata.sources.ouster_pcap import PcapSource

from conftest import DUAL_STEM, OUSTER_DATA
from ouster_util import real_packets, stream

if TYPE_CHECKING:
    from pathlib import Path

META = OUSTER_DATA / f"{DUAL_STEM}.json"


def capture(path: Path, *, mtu: int | None, shuffle: bool) -> tuple[Path, int]:
    """20 sweeps with IMU packets between lidar ones; optionally a packet late and one twice."""
    info, packets = real_packets(DUAL_STEM)
    lidar = stream(info, packets, list(range(65530, 65536)) + list(range(14)))  # the frame id wraps
    if shuffle:
        lidar[63], lidar[64] = lidar[64], lidar[63]
        lidar.insert(200, lidar[130])
    datagrams = [Datagram(1_700_000_000_000_000_000 + i, 7502, 7502, packet) for i, packet in enumerate(lidar)]
    positions = range(len(datagrams) - 1, 0, -7)
    for position in positions:
        datagrams.insert(position, Datagram(1_700_000_000_000_000_000, 7503, 7503, b"imu" * 16))
    write_capture(path, datagrams, mtu=mtu)
    return path, len(positions)


@pytest.mark.parametrize("mtu", [None, 1500])
@pytest.mark.parametrize("shuffle", [False, True])
def test_runs_decode_like_single_packets(tmp_path: Path, mtu: int | None, *, shuffle: bool) -> None:
    path, imu = capture(tmp_path / "c.pcap", mtu=mtu, shuffle=shuffle)
    source = PcapSource(path, meta=META)
    by_runs = list(source.frames("r", keep_partial=True))
    runs = list(source.lidar_runs())
    assert max(count for _, count in runs) > 1  # the runs path was taken
    stats = SweepStats()
    by_packet = list(frames_from_packets(source.info, source.lidar_packets(), "r", keep_partial=True, stats=stats))
    assert len(by_runs) == len(by_packet) == 20
    assert [f.frame_id for f in by_runs] == [f.frame_id for f in by_packet]
    assert source.sweep_stats == stats
    assert source.counts.other_ports == {7503: imu}
    for one, other in zip(by_runs, by_packet, strict=True):
        assert (one.t_start_ns, one.t_end_ns, one.complete) == (other.t_start_ns, other.t_end_ns, other.complete)
        for name, values in one.points.items():
            np.testing.assert_array_equal(values, other.points[name], err_msg=name)
