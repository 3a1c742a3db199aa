"""Ouster decoding against the vendor's digests and XYZ, and sweep batching."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from dustdata.errors import MetadataError
from dustdata.formats.ouster import returns
from dustdata.formats.ouster.metadata import parse_metadata, parse_metadata_text
from dustdata.formats.ouster.packets import PacketFormat
from dustdata.formats.ouster.profiles import LIDAR_MODES, PROFILES
from dustdata.formats.ouster.sweeps import SweepStats
from dustdata.sources.ouster_frames import frames_from_packets, sweeps_from_packets

from conftest import DUAL_STEM, OUSTER_DATA, OUSTER_STEMS
from ouster_util import real_packets, stream

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "ouster_xyz"
HEADER_DTYPES = {
    "TIMESTAMP": np.uint64,
    "ENCODER_COUNT": np.uint32,
    "MEASUREMENT_ID": np.uint16,
    "STATUS": np.uint32,
    "FRAME_ID": np.uint16,
}


def md5(array: np.ndarray) -> str:
    return hashlib.md5(np.ascontiguousarray(array).tobytes()).hexdigest()


@pytest.mark.parametrize("stem", OUSTER_STEMS)
def test_packet_digest_matches_vendor(stem: str) -> None:
    info, packets = real_packets(stem)
    digest = json.loads((OUSTER_DATA / f"{stem}_digest.json").read_text())["packet_hash"]
    packet_format = PacketFormat(info)
    buffer = np.frombuffer(b"".join(packets), dtype=np.uint8).reshape(len(packets), -1)
    ours = {
        name: md5(values.astype(HEADER_DTYPES[name])) for name, values in packet_format.column_headers(buffer).items()
    }
    # The vendor's per-packet field arrays are (pixels, columns): transpose ours.
    ours |= {name: md5(values.transpose(0, 2, 1)) for name, values in packet_format.pixel_fields(buffer).items()}
    assert set(digest) <= set(ours)
    assert {name: ours[name] for name in digest} == digest


@pytest.mark.parametrize("stem", OUSTER_STEMS)
def test_scan_digest_matches_vendor(stem: str) -> None:
    info, packets = real_packets(stem)
    scans = json.loads((OUSTER_DATA / f"{stem}_digest.json").read_text())["scans"]
    sweeps = list(sweeps_from_packets(info, packets))
    assert len(sweeps) == len(scans)
    for sweep, expected in zip(sweeps, scans, strict=True):
        ours = {
            "FRAME_ID": str(sweep.frame_id),
            "TIMESTAMP": md5(sweep.timestamp.astype(np.uint64)),
            "STATUS": md5(sweep.status.astype(np.uint64)),
            "MEASUREMENT_ID": md5(sweep.measurement_id.astype(np.uint16)),
        } | {name: md5(sweep.image(name)) for name in sweep.field_names}
        # ENCODER_COUNT is deprecated and not checked by the vendor either.
        compared = {name: value for name, value in expected.items() if name != "ENCODER_COUNT"}
        assert {name: ours[name] for name in compared} == compared


@pytest.mark.parametrize("stem", OUSTER_STEMS)
def test_xyz_matches_vendor_lut_to_a_millimetre(stem: str) -> None:
    info, packets = real_packets(stem)
    reference = np.load(FIXTURES / f"{stem}.npz")
    (frame,) = frames_from_packets(info, packets, "r")
    points = frame.points
    names = ["RANGE", "RANGE2"] if info.profile.dual else ["RANGE"]
    for echo, name in enumerate(names):
        mask = points["echo"] == echo
        ring, column = points["ring"][mask], points["column"][mask]
        expected_range = reference[f"range_{name}"]
        assert int(mask.sum()) == int((expected_range > 0).sum())
        np.testing.assert_array_equal(points["range_mm"][mask], expected_range[ring, column])
        xyz = np.stack([points["x"][mask], points["y"][mask], points["z"][mask]], axis=1)
        error = np.abs(xyz - reference[f"xyz_{name}"][ring, column]).max()
        assert error < 0.001


def test_frame_columns_and_times() -> None:
    info, packets = real_packets(DUAL_STEM)
    (frame,) = frames_from_packets(info, packets, "rec")
    points = frame.points
    assert set(np.unique(points["echo"])) == {0, 1}
    assert points["range_mm"].min() > 0
    assert points["ring"].max() < info.pixels_per_column
    assert points["column"].max() < info.columns_per_frame
    assert frame.t_start_ns <= points["t_ns"].min() <= points["t_ns"].max() <= frame.t_end_ns
    assert (frame.t_end_ns - frame.t_start_ns) / 1e9 == pytest.approx(0.1, abs=0.002)
    assert np.all(points["label"] == 255)
    assert frame.frame_id == 1453
    assert frame.complete


def _legacy_document() -> dict:
    return json.loads((OUSTER_DATA / f"{DUAL_STEM}.json").read_text())


def _nested_from_legacy(legacy: dict) -> dict:
    data_format = legacy["data_format"]
    return {
        "sensor_info": {
            "prod_line": legacy["prod_line"],
            "prod_sn": legacy["prod_sn"],
            "image_rev": legacy["image_rev"],
            "initialization_id": legacy["initialization_id"],
        },
        "lidar_data_format": data_format,
        "beam_intrinsics": {
            "beam_altitude_angles": legacy["beam_altitude_angles"],
            "beam_azimuth_angles": legacy["beam_azimuth_angles"],
            "lidar_origin_to_beam_origin_mm": legacy["lidar_origin_to_beam_origin_mm"],
            "beam_to_lidar_transform": [
                1,
                0,
                0,
                legacy["lidar_origin_to_beam_origin_mm"],
                0,
                1,
                0,
                0,
                0,
                0,
                1,
                0,
                0,
                0,
                0,
                1,
            ],
        },
        "lidar_intrinsics": {"lidar_to_sensor_transform": legacy["lidar_to_sensor_transform"]},
        "config_params": {
            "lidar_mode": legacy["lidar_mode"],
            "udp_port_lidar": legacy["udp_port_lidar"],
            "udp_profile_lidar": data_format["udp_profile_lidar"],
        },
        "calibration_status": {"reflectivity": {"valid": True}},
    }


def test_nested_and_legacy_metadata_decode_alike() -> None:
    legacy = _legacy_document()
    flat = parse_metadata_text(json.dumps(legacy), "flat.json")
    nested = parse_metadata_text(json.dumps(_nested_from_legacy(legacy)), "nested.json")
    for name in ("columns_per_frame", "pixels_per_column", "columns_per_packet", "udp_port_lidar", "lidar_mode"):
        assert getattr(flat, name) == getattr(nested, name)
    assert flat.profile == nested.profile
    np.testing.assert_array_equal(flat.beam_to_lidar_transform, nested.beam_to_lidar_transform)
    _, packets = real_packets(DUAL_STEM)
    (a,) = frames_from_packets(flat, packets, "r")
    (b,) = frames_from_packets(nested, packets, "r")
    for name in a.points:
        np.testing.assert_array_equal(a.points[name], b.points[name])


@pytest.mark.parametrize("mode", sorted(LIDAR_MODES))
def test_every_lidar_mode_parses(mode: str) -> None:
    document = _legacy_document()
    columns = LIDAR_MODES[mode][0]
    document["lidar_mode"] = mode
    document["data_format"] = {
        **document["data_format"],
        "columns_per_frame": columns,
        "column_window": [0, columns - 1],
    }
    info = parse_metadata_text(json.dumps(document), "m.json")
    assert info.columns_per_frame == columns
    assert info.frequency_hz == LIDAR_MODES[mode][1]
    assert info.packets_per_frame == columns // 16


def test_column_window_wraps() -> None:
    document = _legacy_document()
    document["data_format"]["column_window"] = [1000, 20]
    info = parse_metadata_text(json.dumps(document), "m.json")
    assert len(info.window_columns) == 45
    assert info.window_columns[0] == 1000
    assert info.window_columns[-1] == 20


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.pop("beam_altitude_angles"), "missing key beam_altitude_angles"),
        (lambda d: d.pop("lidar_mode"), "missing key lidar_mode"),
        (lambda d: d.update(lidar_mode="999x7"), "unknown lidar_mode"),
        (lambda d: d["data_format"].update(udp_profile_lidar="NOPE"), "unsupported udp_profile_lidar"),
        (lambda d: d["data_format"].update(columns_per_frame=512), "disagrees with lidar_mode"),
        # a missing pixels_per_column is the beam tables' length (tests/test_ouster_profiles.py); a bad one is named
        (lambda d: d["data_format"].update(pixels_per_column=0), "data_format.pixels_per_column must be a positive"),
        (lambda d: d.update(beam_azimuth_angles=[0.0]), "beam angle tables"),
    ],
)
def test_malformed_metadata_is_named(mutate, message: str) -> None:
    document = copy.deepcopy(_legacy_document())
    mutate(document)
    with pytest.raises(MetadataError, match=message) as error:
        parse_metadata_text(json.dumps(document), "bad.json")
    assert str(error.value).startswith("bad.json: ")
    assert "\n" not in str(error.value)


def test_metadata_not_json(tmp_path: Path) -> None:
    path = tmp_path / "meta.json"
    path.write_text("{not json")
    with pytest.raises(MetadataError, match="not JSON"):
        parse_metadata(path)


def test_fusa_profile_has_32_bit_frame_ids() -> None:
    document = _legacy_document()
    document["data_format"]["udp_profile_lidar"] = "FUSA_RNG15_RFL8_NIR8_DUAL"
    info = parse_metadata_text(json.dumps(document), "fusa.json")
    assert info.header_type == "fusa"
    packet = bytearray(info.packet_size)
    packet[4:8] = (70000).to_bytes(4, "little")
    assert PacketFormat(info).frame_id(bytes(packet)) == 70000


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_profile_fields_do_not_overlap(profile: str) -> None:
    used = np.zeros(PROFILES[profile].pixel_bytes * 8, dtype=int)
    for pixel_field in PROFILES[profile].fields:
        if not pixel_field.name.startswith("RAW32"):
            used[pixel_field.offset : pixel_field.offset + pixel_field.width] += 1
    assert used.max() == 1


# ----------------------------------------------------------------- batching


def _sweeps(info, packets, **options):
    stats = SweepStats()
    return list(sweeps_from_packets(info, packets, stats=stats, **options)), stats


def test_frame_id_wraps_around() -> None:
    info, packets = real_packets(DUAL_STEM)
    sweeps, stats = _sweeps(info, stream(info, packets, [65534, 65535, 0, 1]))
    assert [sweep.frame_id for sweep in sweeps] == [65534, 65535, 0, 1]
    assert stats.sweeps == 4
    assert all(sweep.complete for sweep in sweeps)


def test_out_of_order_and_duplicate_packets() -> None:
    info, packets = real_packets(DUAL_STEM)
    ordered = stream(info, packets, [10, 11, 12])
    shuffled = list(ordered)
    # the last packet of sweep 10 arrives after the first of sweep 11, plus a duplicate
    shuffled[63], shuffled[64] = shuffled[64], shuffled[63]
    shuffled.insert(5, shuffled[5])
    sweeps, stats = _sweeps(info, shuffled)
    reference, _ = _sweeps(info, ordered)
    assert [s.frame_id for s in sweeps] == [10, 11, 12]
    assert stats.duplicates == 16
    assert [s.layout.name for s in sweeps] == ["columns", "packets", "packets"]  # the duplicate is scattered
    for ours, expected in zip(sweeps, reference, strict=True):
        assert ours.complete
        for name in expected.field_names:
            np.testing.assert_array_equal(ours.image(name), expected.image(name))
    # Frames built from the scattered layout equal those decoded in place.
    for ours_frame, expected_frame in zip(
        frames_from_packets(info, shuffled, "r"), frames_from_packets(info, ordered, "r"), strict=True
    ):
        assert ours_frame.n_points == expected_frame.n_points > 0
        for name, values in expected_frame.points.items():
            np.testing.assert_array_equal(ours_frame.points[name], values, err_msg=name)


def test_dropped_packets_leave_invalid_columns_not_garbage() -> None:
    info, packets = real_packets(DUAL_STEM)
    data = stream(info, packets, [1, 2, 3])
    del data[64 + 10]  # sweep 2 loses columns 160..175
    frames = list(frames_from_packets(info, data, "r"))
    assert [f.complete for f in frames] == [True, False, True]
    missing = frames[1]
    shift = info.pixel_shift_by_row[missing.points["ring"]]
    measurement = (missing.points["column"].astype(int) - shift) % info.columns_per_frame
    assert not np.any((measurement >= 160) & (measurement < 176))
    assert missing.n_points < frames[0].n_points


def test_partial_first_and_last_sweeps_dropped_unless_asked() -> None:
    info, packets = real_packets(DUAL_STEM)
    data = stream(info, packets, [5, 6, 7])[30:-20]
    sweeps, stats = _sweeps(info, data)
    assert [s.frame_id for s in sweeps] == [6]
    assert stats.dropped_partial == 2
    kept, _ = _sweeps(info, data, keep_partial=True)
    assert [s.frame_id for s in kept] == [5, 6, 7]
    assert [s.complete for s in kept] == [False, True, False]


def test_wrong_size_packets_are_skipped_and_counted() -> None:
    info, packets = real_packets(DUAL_STEM)
    data = stream(info, packets, [1, 2])
    data.insert(70, data[70][:-5])
    sweeps, stats = _sweeps(info, data)
    assert len(sweeps) == 2
    assert stats.wrong_size == 1


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_whole_byte_fields_read_as_views_like_shifted(profile: str) -> None:
    """Every field of every profile reads alike through a byte view (contiguous rows) and shifted and masked."""
    pixel_bytes = PROFILES[profile].pixel_bytes
    words = np.random.default_rng(7).integers(0, 2**32, size=(300, pixel_bytes // 4), dtype=np.uint32)
    spread = np.asfortranarray(words)  # rows not contiguous: read by shifts and masks
    viewed = 0
    for pixel_field in PROFILES[profile].fields:
        spec = returns.field_spec(pixel_field)
        fast, shifted = returns._read(words, spec), returns._read(spread, spec)
        viewed += fast.base is not None and fast.dtype != np.uint32
        np.testing.assert_array_equal(fast.astype(np.uint32), shifted, err_msg=pixel_field.name)
    assert viewed or profile.startswith("LEGACY"), "no whole-byte field read through a view"


@pytest.mark.parametrize("height", [32, 3])
def test_points_per_measurement_counted_from_the_dropped_pixels(height: int) -> None:
    """Kept pixels per measurement, counted from those dropped, equal the sum per measurement (any height)."""
    rng = np.random.default_rng(11)
    for share in (0.0, 0.05, 0.99, 1.0):
        kept = rng.random(height * 40) >= share
        expected = np.add.reduceat(kept, np.arange(0, len(kept), height), dtype=np.intp)
        np.testing.assert_array_equal(returns._points_per_measurement(kept, height), expected)


@pytest.mark.parametrize("stem", OUSTER_STEMS)
def test_dense_and_sparse_echoes_decode_alike(stem: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Echoes picked by mask (computed for every pixel) and by index (gathered) give the same bytes.

    Both with every column and with a packet dropped (its columns invalid).
    """
    info, packets = real_packets(stem)
    data = stream(info, packets, [1, 2, 3])
    del data[len(packets) + 10]

    def decoded(share: float) -> list[dict[str, np.ndarray]]:
        monkeypatch.setattr(returns, "DENSE_SHARE", share)
        return [frame.points for frame in frames_from_packets(info, data, "r", keep_partial=True)]

    default, dense, sparse = decoded(returns.DENSE_SHARE), decoded(0.0), decoded(2.0)
    assert len(default) == 3
    for frames in (dense, sparse):
        for expected, points in zip(default, frames, strict=True):
            assert points.keys() == expected.keys()
            for name, values in expected.items():
                assert points[name].dtype == values.dtype, name
                assert points[name].tobytes() == values.tobytes(), name
