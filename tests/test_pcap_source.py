"""PcapSource's runs of packets (one copy per batch) decode exactly like packet by packet."""

from __future__ import annotations

import warnings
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


def two_sensors_on_one_port(path: Path, *, mtu: int | None) -> Path:
    """The dual-return OS0-32 and the LEGACY OS1-32 streaming to one port, packet by packet."""
    dual_info, dual = real_packets(DUAL_STEM)
    legacy_info, legacy = real_packets("OS-1-32-G_v2.1.1_1024x10")
    pairs = zip(stream(dual_info, dual, [5, 6, 7]), stream(legacy_info, legacy, [5, 6, 7]), strict=True)
    packets = [packet for pair in pairs for packet in pair]
    datagrams = [Datagram(1_700_000_000_000_000_000 + i, 7502, 7502, packet) for i, packet in enumerate(packets)]
    write_capture(path, datagrams, mtu=mtu)
    return path


@pytest.mark.parametrize("mtu", [None, 1500])
def test_another_profiles_packets_on_the_port_are_named_not_called_wrong_size(tmp_path: Path, mtu: int | None) -> None:
    path = two_sensors_on_one_port(tmp_path / "two.pcap", mtu=mtu)
    alone = list(PcapSource(OUSTER_DATA / f"{DUAL_STEM}.pcap").frames("r"))
    source = PcapSource(path, meta=META)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frames = list(source.frames("r"))
    (warning,) = (str(w.message) for w in caught)  # one warning: no "wrong size" one as well
    assert "other sensors' lidar packets too (a sensor (no serial) on port 7502: 192 packets of 6464 bytes)" in warning
    assert [frame.frame_id for frame in frames] == [5, 6, 7]
    for frame in frames:
        np.testing.assert_array_equal(frame.points["range_mm"], alone[0].points["range_mm"])
    # the LEGACY sensor's metadata names no port: its 6464-byte packets on any port; the other sensor is named
    legacy = PcapSource(path, meta=OUSTER_DATA / "OS-1-32-G_v2.1.1_1024x10.json")
    with pytest.warns(UserWarning, match="sn 992137000142 on port 7502: 192 packets of 8448 bytes"):
        assert [frame.frame_id for frame in legacy.frames("r")] == [5, 6, 7]
    description = legacy.describe()
    assert "others:     sn 992137000142 on port 7502: 192 packets of 8448 bytes" in description
    both = PcapSource(path, meta=[META, OUSTER_DATA / "OS-1-32-G_v2.1.1_1024x10.json"])
    assert "others:" not in both.describe()
    assert both.describe().count("sweeps:     3 (0 incomplete)") == 2
