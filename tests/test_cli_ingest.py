"""`dustdata ingest` / `info` end to end, and every kind of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from dustdata.cli import main
from dustdata.dataset.store import FRAMES_FILE, iter_frames
from dustdata.formats.pcap.read import iter_datagrams
from dustdata.formats.pcap.records import Datagram
from dustdata.formats.pcap.write import write_capture

from conftest import DUAL_STEM, OUSTER_DATA
from ouster_util import real_packets, stream

CAPTURE = OUSTER_DATA / f"{DUAL_STEM}.pcap"
META = OUSTER_DATA / f"{DUAL_STEM}.json"


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


def lidar_capture(
    path: Path, frame_ids: list[int], *, mtu: int | None = 1500, extra: list[Datagram] | None = None
) -> Path:
    info, packets = real_packets(DUAL_STEM)
    datagrams = [
        Datagram(1_700_000_000_000_000_000 + index * 1_562_500, 7502, 7502, packet)
        for index, packet in enumerate(stream(info, packets, frame_ids))
    ]
    for position, datagram in enumerate(extra or []):
        datagrams.insert(10 + position * 7, datagram)
    write_capture(path, datagrams, mtu=mtu)
    return path


def test_ingest_real_capture(tmp_path: Path, capsys) -> None:
    out = tmp_path / "store"
    code, stdout, _ = run(["ingest", str(CAPTURE), "--out", str(out)], capsys)
    assert code == 0
    assert "1 frames" in stdout
    dataset = ds.dataset(out / "points", partitioning="hive")
    table = dataset.to_table()
    assert table.num_rows == 21803
    assert set(table.column("recording").to_pylist()) == {DUAL_STEM}
    frames = pq.read_table(out / FRAMES_FILE).to_pylist()
    assert frames[0]["n_points"] == 21803
    assert frames[0]["pose"] == np.eye(4).reshape(-1).tolist()
    (frame,) = iter_frames(out, DUAL_STEM)
    assert frame.n_points == 21803


def test_ingest_fragmented_capture_with_imu_and_noise(tmp_path: Path, capsys) -> None:
    noise = [Datagram(0, 9, 7503, b"\x00" * 48), Datagram(0, 1, 5353, b"mdns")]
    capture = lidar_capture(tmp_path / "frag.pcap", [7, 8, 9, 10], extra=noise)
    out = tmp_path / "store"
    code, stdout, _ = run(["ingest", str(capture), "--meta", str(META), "--out", str(out)], capsys)
    assert code == 0, stdout
    frames = pq.read_table(out / FRAMES_FILE).to_pylist()
    assert [row["frame_id"] for row in frames] == [7, 8, 9, 10]
    assert [row["frame"] for row in frames] == [0, 1, 2, 3]
    assert {row["n_points"] for row in frames} == {21803}


def test_ingest_is_deterministic(tmp_path: Path, capsys) -> None:
    capture = lidar_capture(tmp_path / "c.pcap", [1, 2, 3])
    outputs = []
    for name in ("a", "b"):
        run(["ingest", str(capture), "--meta", str(META), "--out", str(tmp_path / name), "--name", "rec"], capsys)
        outputs.append(
            sorted((p.relative_to(tmp_path / name), p.read_bytes()) for p in (tmp_path / name).rglob("*.parquet"))
        )
    assert outputs[0] == outputs[1]


def test_info_prints_summary(capsys) -> None:
    code, stdout, _ = run(["info", str(CAPTURE)], capsys)
    assert code == 0
    for expected in ("OS-0-32-U1", "v2.2.0", "RNG19_RFL8_SIG16_NIR16_DUAL", "1024x10", "sweeps:     1", "64 lidar"):
        assert expected in stdout


def _assert_bad(argv: list[str], capsys, out: Path, *needles: str) -> str:
    code, _, stderr = run([*argv, "--out", str(out)], capsys)
    assert code == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    for needle in needles:
        assert needle in lines[0]
    assert not out.exists()
    assert not any(p.name.startswith(f".{out.name}") for p in out.parent.iterdir())
    return lines[0]


def test_missing_file(tmp_path: Path, capsys) -> None:
    _assert_bad(["ingest", str(tmp_path / "nope.pcap")], capsys, tmp_path / "o", "nope.pcap", "no such file")


def test_not_a_capture(tmp_path: Path, capsys) -> None:
    bogus = tmp_path / "bogus.pcap"
    bogus.write_bytes(b"hello, this is not a capture file at all" * 10)
    _assert_bad(["ingest", str(bogus), "--meta", str(META)], capsys, tmp_path / "o", "bogus.pcap", "not a pcap")


def test_truncated_final_record_ingests_what_is_whole(tmp_path: Path, capsys) -> None:
    capture = lidar_capture(tmp_path / "t.pcap", [1, 2, 3, 4], mtu=None)
    data = capture.read_bytes()
    capture.write_bytes(data[:-1000])
    out = tmp_path / "o"
    code, _, stderr = run(["ingest", str(capture), "--meta", str(META), "--out", str(out)], capsys)
    assert code == 0
    assert "truncated" in stderr
    assert "t.pcap" in stderr
    frames = pq.read_table(out / FRAMES_FILE).to_pylist()
    # the last sweep lost its final packet: it is partial and dropped
    assert [row["frame_id"] for row in frames] == [1, 2, 3]


def test_no_lidar_packets_on_port(tmp_path: Path, capsys) -> None:
    capture = tmp_path / "imu.pcap"
    write_capture(capture, [Datagram(0, 7503, 7503, b"\x00" * 48)] * 5)
    _assert_bad(
        ["ingest", str(capture), "--meta", str(META)],
        capsys,
        tmp_path / "o",
        "imu.pcap",
        "no lidar packets on UDP port 7502",
    )


def test_metadata_of_another_sensor(tmp_path: Path, capsys) -> None:
    other = OUSTER_DATA / "OS-0-128-U1_v2.3.0_1024x10.json"  # same packet size, other sensor
    _assert_bad(["ingest", str(CAPTURE), "--meta", str(other)], capsys, tmp_path / "o", "another sensor")


def test_metadata_of_another_profile(tmp_path: Path, capsys) -> None:
    other = OUSTER_DATA / "OS-1-32-G_v2.1.1_1024x10.json"  # LEGACY, 6464-byte packets
    _assert_bad(["ingest", str(CAPTURE), "--meta", str(other)], capsys, tmp_path / "o", "another sensor or mode")


def test_metadata_of_another_mode(tmp_path: Path, capsys) -> None:
    document = json.loads(META.read_text())
    document["lidar_mode"] = "512x10"
    document["data_format"] |= {"columns_per_frame": 512, "column_window": [0, 511]}
    meta = tmp_path / "m.json"
    meta.write_text(json.dumps(document))
    _assert_bad(["ingest", str(CAPTURE), "--meta", str(meta)], capsys, tmp_path / "o", "another sensor or mode")


def test_malformed_metadata(tmp_path: Path, capsys) -> None:
    document = json.loads(META.read_text())
    del document["beam_azimuth_angles"]
    meta = tmp_path / "m.json"
    meta.write_text(json.dumps(document))
    _assert_bad(["ingest", str(CAPTURE), "--meta", str(meta)], capsys, tmp_path / "o", "m.json", "beam_azimuth_angles")


def test_missing_metadata(tmp_path: Path, capsys) -> None:
    capture = lidar_capture(tmp_path / "lonely.pcap", [1])
    _assert_bad(["ingest", str(capture)], capsys, tmp_path / "o", "lonely.json", "not found")


def test_wrong_size_packet_amid_good_ones(tmp_path: Path, capsys) -> None:
    capture = lidar_capture(tmp_path / "w.pcap", [1, 2, 3], extra=[Datagram(0, 7502, 7502, b"\x01" * 100)])
    out = tmp_path / "o"
    code, _, stderr = run(["ingest", str(capture), "--meta", str(META), "--out", str(out)], capsys)
    assert code == 0
    assert "skipped 1 packets of the wrong size" in stderr
    assert len(pq.read_table(out / FRAMES_FILE)) == 3


def test_failed_ingest_keeps_existing_store(tmp_path: Path, capsys) -> None:
    out = tmp_path / "o"
    run(["ingest", str(CAPTURE), "--out", str(out)], capsys)
    before = (out / FRAMES_FILE).read_bytes()
    code, _, _ = run(["ingest", str(tmp_path / "missing.pcap"), "--out", str(out)], capsys)
    assert code == 2
    assert (out / FRAMES_FILE).read_bytes() == before


def test_fragmented_roundtrip_matches_jumbo(tmp_path: Path) -> None:
    jumbo = lidar_capture(tmp_path / "j.pcap", [1, 2], mtu=None)
    fragmented = lidar_capture(tmp_path / "f.pcap", [1, 2], mtu=1500)
    assert [d.payload for d in iter_datagrams(jumbo)] == [d.payload for d in iter_datagrams(fragmented)]


def test_info_lists_topics_of_a_bag_without_lidar(capsys) -> None:
    from conftest import ROSBAG_DATA

    code, stdout, _ = run(["info", str(ROSBAG_DATA / "odometry_imu.bag")], capsys)
    assert code == 0
    assert "/jackal_velocity_controller/odom" in stdout
    assert "nav_msgs/msg/Odometry" in stdout
    assert "lidar: none" in stdout


def test_ingest_of_a_bag_without_lidar_fails_cleanly(tmp_path: Path, capsys) -> None:
    from conftest import ROSBAG_DATA

    _assert_bad(
        ["ingest", str(ROSBAG_DATA / "odometry_imu.bag")], capsys, tmp_path / "o", "odometry_imu.bag", "no point clouds"
    )
