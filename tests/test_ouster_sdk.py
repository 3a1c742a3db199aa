"""Cross-check with the vendor SDK in its own interpreter: fragmented captures decode alike."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from dustdata.formats.pcap.records import Datagram
from dustdata.formats.pcap.write import write_capture
from dustdata.sources.ouster_pcap import PcapSource

from conftest import DUAL_STEM, OUSTER_DATA
from ouster_util import real_packets, stream

SDK_DUMP = r"""
import sys
import numpy as np
from ouster.sdk import core, pcap
from ouster.sdk._bindings.client import FrameBatcher
source = pcap.PcapPacketSource(sys.argv[1], meta=[sys.argv[2]])
info = source.sensor_info[0]
batcher = FrameBatcher(info)
frame = core.LidarFrame(info)
lut = core.XYZLut(info, use_extrinsics=False)
out = {}
count = 0
for _, packet in source:
    if isinstance(packet, core.LidarPacket) and batcher.batch(packet, frame):
        out[f"range_{count}"] = core.destagger(info, frame.field("RANGE"))
        out[f"range2_{count}"] = core.destagger(info, frame.field("RANGE2"))
        out[f"xyz_{count}"] = core.destagger(info, lut(frame.field("RANGE"))).astype(np.float32)
        out[f"id_{count}"] = np.array(frame.frame_id)
        count += 1
        frame = core.LidarFrame(info)
np.savez(sys.argv[3], **out)
"""


@pytest.mark.ouster_sdk
@pytest.mark.parametrize(("fmt", "link"), [("pcap", "ethernet"), ("pcapng", "vlan"), ("pcap-ns", "sll")])
def test_fragmented_capture_decodes_like_ouster_sdk(tmp_path: Path, ouster_python: Path, fmt: str, link: str) -> None:
    info, packets = real_packets(DUAL_STEM)
    datagrams = [
        Datagram(1_700_000_000_000_000_000 + i * 1_562_500, 7502, 7502, p)
        for i, p in enumerate(stream(info, packets, [100, 101, 102, 103]))
    ]
    capture = tmp_path / "frag.pcap"
    write_capture(capture, datagrams, fmt=fmt, link=link, mtu=1500)
    dump = tmp_path / "sdk.npz"
    subprocess.run(
        [str(ouster_python), "-c", SDK_DUMP, str(capture), str(OUSTER_DATA / f"{DUAL_STEM}.json"), str(dump)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    reference = np.load(dump)
    ours = list(PcapSource(capture, meta=OUSTER_DATA / f"{DUAL_STEM}.json").frames("x"))
    sdk_ids = [int(reference[f"id_{i}"]) for i in range(len(ours)) if f"id_{i}" in reference]
    # ouster-sdk emits a sweep when the next begins: it may hold back the last one.
    assert sdk_ids == [f.frame_id for f in ours][: len(sdk_ids)]
    assert len(sdk_ids) >= 3
    for index in range(len(sdk_ids)):
        points = ours[index].points
        for echo, name in ((0, "range"), (1, "range2")):
            mask = points["echo"] == echo
            image = np.zeros_like(reference[f"{name}_{index}"])
            image[points["ring"][mask], points["column"][mask]] = points["range_mm"][mask]
            np.testing.assert_array_equal(image, reference[f"{name}_{index}"])
        first = points["echo"] == 0
        xyz = np.stack([points[a][first] for a in "xyz"], axis=1)
        expected = reference[f"xyz_{index}"][points["ring"][first], points["column"][first]]
        assert np.abs(xyz - expected).max() < 0.001
