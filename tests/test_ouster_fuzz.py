"""Fuzzing the packet decoder and metadata parser: bad bytes give DustdataError or frames, nothing else."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dustdata.errors import DustdataError
from dustdata.formats.ouster.metadata import parse_metadata_text
from dustdata.sources.ouster_frames import frames_from_packets

from conftest import DUAL_STEM, OUSTER_DATA, OUSTER_STEMS
from ouster_util import real_packets

PACKETS = {stem: real_packets(stem) for stem in OUSTER_STEMS}
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def decode_all(info, packets) -> int:
    try:
        frames = list(frames_from_packets(info, packets, "fuzz", keep_partial=True))
    except DustdataError:
        return -1
    for frame in frames:
        points = frame.points
        assert np.all(points["range_mm"] > 0)
        assert np.all(points["column"] < info.columns_per_frame)
        assert np.all(np.isfinite(points["x"]))
    return len(frames)


@FUZZ
@given(
    stem=st.sampled_from(OUSTER_STEMS),
    flips=st.lists(st.tuples(st.integers(0, 63), st.integers(0, 9000), st.integers(0, 255)), max_size=40),
    order=st.permutations(range(64)),
    drop=st.sets(st.integers(0, 63), max_size=10),
)
def test_mutated_packets(stem, flips, order, drop) -> None:
    info, packets = PACKETS[stem]
    mutated = [bytearray(packet) for packet in packets]
    for index, offset, value in flips:
        if offset < len(mutated[index]):
            mutated[index][offset] = value
    stream = [bytes(mutated[i]) for i in order if i not in drop]
    decode_all(info, stream)


@FUZZ
@given(stem=st.sampled_from(OUSTER_STEMS), blobs=st.lists(st.binary(min_size=0, max_size=64), max_size=8))
def test_random_packets(stem, blobs) -> None:
    info, _ = PACKETS[stem]
    size = info.packet_size
    stream = [(blob * (size // max(len(blob), 1) + 1))[:size] if blob else bytes(size) for blob in blobs]
    decode_all(info, stream)


def _mutate(document, path, value):
    target = document
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value


@FUZZ
@given(
    key=st.sampled_from(
        [
            ("lidar_mode",),
            ("beam_altitude_angles",),
            ("beam_azimuth_angles",),
            ("lidar_origin_to_beam_origin_mm",),
            ("lidar_to_sensor_transform",),
            ("data_format", "pixels_per_column"),
            ("data_format", "columns_per_frame"),
            ("data_format", "columns_per_packet"),
            ("data_format", "column_window"),
            ("data_format", "pixel_shift_by_row"),
            ("data_format", "udp_profile_lidar"),
            ("udp_port_lidar",),
        ]
    ),
    value=st.one_of(
        st.none(),
        st.integers(-5, 5000),
        st.text(max_size=8),
        st.lists(st.integers(-3, 3), max_size=5),
        st.lists(st.floats(allow_nan=True), max_size=3),
        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    ),
)
def test_mutated_metadata(key, value) -> None:
    document = json.loads((OUSTER_DATA / f"{DUAL_STEM}.json").read_text())
    _mutate(document, key, value)
    try:
        parse_metadata_text(json.dumps(document), "fuzz.json")
    except DustdataError as error:
        message = str(error)
    else:
        return
    assert message.startswith("fuzz.json: ")
    assert "\n" not in message
