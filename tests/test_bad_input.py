"""Bad input that used to give a quiet wrong result or blame the wrong file, through the real CLI.

Each case is made from the real Ouster capture in the shared data: cut short,
a packet garbled, a frame selection past its end, labels that are out of
range or match nothing.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dustdata.cli import main
from dustdata.dataset.labels import ManualLabels, write_manual_labels
from dustdata.dataset.store import FRAMES_FILE, iter_frames
from dustdata.errors import StoreError
from dustdata.formats.pcap.read import iter_datagrams
from dustdata.formats.pcap.records import Datagram
from dustdata.formats.pcap.write import write_capture
from dustdata.frame import LABEL_DUST

from conftest import DUAL_STEM, OUSTER_DATA

if TYPE_CHECKING:
    from pathlib import Path

CAPTURE = OUSTER_DATA / f"{DUAL_STEM}.pcap"
META = OUSTER_DATA / f"{DUAL_STEM}.json"
PACKET_SIZE = 8448  # RNG19_RFL8_SIG16_NIR16_DUAL, 32 beams


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


def one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("dustdata: error: ")
    return lines[0]


# --------------------------------------------------------------------------- captures


def cut_capture(path: Path, datagrams: int) -> Path:
    """The real capture's first ``datagrams`` datagrams: part of its one sweep."""
    write_capture(path, list(iter_datagrams(CAPTURE))[:datagrams])
    return path


def test_partial_sweep_only_fails_and_suggests_partial(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capture = cut_capture(tmp_path / "cut.pcap", 30)
    out = tmp_path / "store"
    code, stdout, stderr = run(["ingest", str(capture), "--meta", str(META), "--out", str(out)], capsys)
    assert code == 2, stdout
    line = one_error_line(stderr)
    assert line.endswith(f"{capture}: no complete sweep (1 incomplete); --partial keeps partial sweeps")
    assert not out.exists()
    assert sorted(path.name for path in tmp_path.iterdir()) == ["cut.pcap"]
    code, stdout, _ = run(["info", str(capture), "--meta", str(META)], capsys)
    assert code == 0
    assert "sweeps:     1 (1 incomplete)" in stdout
    code, stdout, _ = run(["ingest", str(capture), "--meta", str(META), "--out", str(out), "--partial"], capsys)
    assert code == 0
    assert "1 frames (1 incomplete)" in stdout
    assert pq.read_table(out / FRAMES_FILE).column("complete").to_pylist() == [False]


def garbled_capture(path: Path, lidar_index: int) -> Path:
    """The real capture with the first column header of one lidar packet overwritten by 0xff."""
    datagrams = list(iter_datagrams(CAPTURE))
    lidar = [index for index, datagram in enumerate(datagrams) if len(datagram.payload) == PACKET_SIZE]
    target = datagrams[lidar[lidar_index]]
    payload = bytearray(target.payload)
    payload[32:64] = b"\xff" * 32  # after the 32-byte packet header: timestamp, measurement id, status
    datagrams[lidar[lidar_index]] = Datagram(target.timestamp_ns, target.src_port, target.dst_port, bytes(payload))
    write_capture(path, datagrams)
    return path


@pytest.mark.parametrize("command", ["ingest", "info"])
def test_corrupt_packet_is_blamed_not_the_metadata(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str
) -> None:
    capture = garbled_capture(tmp_path / "garbled.pcap", 10)
    argv = [command, str(capture), "--meta", str(META)]
    if command == "ingest":
        argv += ["--out", str(tmp_path / "store")]
    code, _, stderr = run(argv, capsys)
    assert code == 2
    line = one_error_line(stderr)
    assert f"error: {capture}: corrupt lidar packet 10 of the sweep with frame id " in line
    assert "reach 65535 (columns_per_frame 1024)" in line
    assert META.name not in line
    assert "metadata" not in line
    assert not (tmp_path / "store").exists()


@pytest.mark.parametrize(
    ("name", "content", "expected"),
    [
        (
            "frames.parquet",
            None,
            "not a recording: {path} is a Parquet file; expected a pcap/pcapng capture or a ROS bag",
        ),
        ("sensor.json", b'  {"lidar_mode": "1024x10"}', "not a recording: {path} is a JSON file"),
        ("notes.pcap", b"hello, this is text", "{path}: unknown format, not a pcap/pcapng capture or a ROS bag"),
        ("capture.pcap.gz", b"\x1f\x8b\x08\x00" + bytes(20), "not a recording: {path} is a gzip file"),
        ("nothing.bag", b"", "{path}: empty file, expected a pcap/pcapng capture or a ROS bag"),
    ],
)
def test_info_says_what_a_file_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, content: bytes | None, expected: str
) -> None:
    path = tmp_path / name
    if content is None:
        pq.write_table(pa.table({"frame": [0, 1]}), path)
    else:
        path.write_bytes(content)
    code, _, stderr = run(["info", str(path)], capsys)
    assert code == 2
    line = one_error_line(stderr)
    assert expected.format(path=path) in line
    assert "metadata file not found" not in line


def test_info_of_a_store_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = tmp_path / "store"
    assert run(["ingest", str(CAPTURE), "--out", str(store)], capsys)[0] == 0
    for path in (store, store / FRAMES_FILE):
        code, _, stderr = run(["info", str(path)], capsys)
        assert code == 2
        assert f"not a recording: {path} is a" in one_error_line(stderr)


def test_capture_is_recognised_by_content_not_name(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    renamed = tmp_path / "capture.dat"
    renamed.write_bytes(CAPTURE.read_bytes())
    code, stdout, stderr = run(["info", str(renamed), "--meta", str(META)], capsys)
    assert code == 0, stderr
    assert "sweeps:     1 (0 incomplete)" in stdout


# --------------------------------------------------------------------------- builds

RECORDING = """
[[recordings]]
subset = "lab"
name = "{name}"
path = "{path}"
meta = "{meta}"
reference = {reference}
frames = "{frames}"
"""


def write_config(tmp_path: Path, *recordings: dict[str, str]) -> Path:
    """A one-subset config over the real capture (one complete sweep); ``recordings`` override fields."""
    text = '[dataset]\nname = "bad-input"\nversion = "1.0.0"\n\n[[subsets]]\nname = "lab"\nkind = "static"\n'
    for fields in recordings:
        values = {"path": str(CAPTURE), "meta": str(META), "reference": '{ frames = "0:1" }', "frames": ":"} | fields
        text += RECORDING.format(**values)
    path = tmp_path / "dataset.toml"
    path.write_text(text, encoding="utf-8")
    return path


def build(config: Path, out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    return run(["build", str(config), "--out", str(out), "--jobs", "1"], capsys)


def failure(stdout: str, name: str) -> str:
    lines = [line for line in stdout.splitlines() if line.startswith(f"failed: {name}: ")]
    assert len(lines) == 1, stdout
    return lines[0].removeprefix(f"failed: {name}: ")


@pytest.mark.parametrize(
    ("fields", "key"),
    [
        ({"frames": "500:"}, "recordings[1].frames = '500:'"),
        ({"frames": "-3:-2"}, "recordings[1].frames = '-3:-2'"),
        ({"reference": '{ frames = "3:" }'}, "recordings[1].reference.frames = '3:'"),
        ({"reference": f'{{ path = "{CAPTURE}", meta = "{META}", frames = "1:" }}'}, "recordings[1].reference.frames"),
    ],
)
def test_frames_beyond_the_recording_fail_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fields: dict[str, str], key: str
) -> None:
    config = write_config(tmp_path, {"name": "good"}, {"name": "beyond", **fields})
    out = tmp_path / "out"
    code, stdout, _ = build(config, out, capsys)
    assert code == 1
    message = failure(stdout, "beyond")
    assert message.startswith(f"{config}: {key}")
    assert message.endswith("selects no frames: the recording has 1 complete frames")
    assert "1 recordings built" in stdout
    assert sorted(set(pq.read_table(out / FRAMES_FILE).column("recording").to_pylist())) == ["good"]


def test_missing_source_file_names_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "raw" / "gone.pcap"
    config = write_config(
        tmp_path,
        {"name": "good"},
        {"name": "gone", "path": str(missing)},
        {"name": "nometa", "meta": str(tmp_path / "gone.json")},
    )
    code, stdout, _ = build(config, tmp_path / "out", capsys)
    assert code == 1
    assert failure(stdout, "gone") == f"{config}: recordings[1].path: {missing}: no such file or directory"
    assert (
        failure(stdout, "nometa")
        == f"{config}: recordings[2].meta: {tmp_path / 'gone.json'}: no such file or directory"
    )


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        (
            'kind = "static"\n',
            'kind = "static"\n\n[[subsets]]\nname = "x"\nkind = "moving"\n',
            'subsets[1] "x" has no recordings',
        ),
        (
            'version = "1.0.0"\n',
            'version = "1.0.0"\n[defaults]\nmax_range_m = inf\n',
            "defaults.max_range_m: inf is not a finite number",
        ),
        ('frames = ":"', 'frames = ":"\nmin_range_m = nan', "recordings[0].min_range_m: nan is not a finite number"),
        ('frames = ":"', 'frames = "4:2"', "recordings[0].frames: '4:2' selects no frames whatever"),
    ],
)
def test_config_errors_at_load(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], old: str, new: str, expected: str
) -> None:
    config = write_config(tmp_path, {"name": "good"})
    text = config.read_text(encoding="utf-8")
    assert old in text
    config.write_text(text.replace(old, new, 1), encoding="utf-8")
    out = tmp_path / "out"
    code, _, stderr = build(config, out, capsys)
    assert code == 2
    assert one_error_line(stderr).startswith(f"dustdata: error: {config}: {expected}")
    assert not out.exists()


def test_manual_labels_out_of_range_and_unmatched(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, {"name": "good"})
    out = tmp_path / "out"
    assert build(config, out, capsys)[0] == 0
    frame = next(iter_frames(out, "good"))
    pick = np.arange(3)
    rows = {
        "frame": np.array([0, 0, 0, 7, 7], dtype=np.uint32),  # the dataset has frame 0 only
        "ring": np.concatenate([frame.points["ring"][pick], [0, 1]]).astype(np.uint16),
        "column": np.concatenate([frame.points["column"][pick], [0, 1]]).astype(np.uint16),
        "echo": np.concatenate([frame.points["echo"][pick], [0, 0]]).astype(np.uint8),
        "label": np.full(5, LABEL_DUST, dtype=np.uint8),
    }
    labels = write_manual_labels(out, "good", pa.table(rows))
    code, stdout, stderr = build(config, out, capsys)
    assert code == 0, stdout
    warnings = [line for line in stderr.splitlines() if line.startswith("dustdata: warning: ")]
    assert len(warnings) == 1, stderr
    assert warnings[0].startswith(f"dustdata: warning: {labels}: 2 of 5 label rows match no point of recording 'good'")
    relabeled = next(iter_frames(out, "good"))
    assert (relabeled.points["label"][pick] == LABEL_DUST).all()

    rows["label"] = np.array([1, 0, 7, 255, 1], dtype=np.uint8)
    bad = write_manual_labels(out, "good", pa.table(rows), name="zz-review")
    code, stdout, _ = build(config, out, capsys)
    assert code != 0
    message = failure(stdout, "good")
    assert message.startswith(f"{bad}: row 2: label 7 is not 0 (not dust), 1 (dust) or 255 (unlabeled)")


def test_manual_label_wider_than_a_byte_is_not_wrapped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = write_config(tmp_path, {"name": "good"})
    out = tmp_path / "out"
    assert build(config, out, capsys)[0] == 0
    labels = out / "labels" / "recording=good" / "wide.parquet"
    labels.parent.mkdir(parents=True)
    table = pa.table({"frame": [0, 0], "ring": [0, 0], "column": [0, 1], "echo": [0, 0], "label": [1, 257]})
    pq.write_table(table, labels)  # int64 columns: 257 would become 1 if cast to uint8
    code, stdout, _ = build(config, out, capsys)
    assert code != 0
    assert failure(stdout, "good").startswith(f"{labels}: row 1: label 257 is not 0 (not dust), 1 (dust) or 255")


@pytest.mark.parametrize(
    ("columns", "expected"),
    [
        ({"ring": [0, -1]}, "row 1: ring -1 is outside 0..65535"),
        ({"frame": [0, 1 << 23]}, f"row 1: frame {1 << 23} is outside 0..{(1 << 23) - 1}"),
        ({"label": [1.0, 0.5]}, "column label is double, not integers"),
        ({"label": [1, None]}, "column label has 1 empty values"),
        ({"label": [-1, 1]}, "row 0: label -1 is not 0 (not dust), 1 (dust) or 255 (unlabeled)"),
        ({"label": [2, 3]}, "row 0: label 2 is not 0 (not dust), 1 (dust) or 255 (unlabeled) (2 such rows)"),
    ],
)
def test_label_file_checks(tmp_path: Path, columns: dict[str, list[object]], expected: str) -> None:
    values: dict[str, list[object]] = {"frame": [0, 0], "ring": [0, 0], "column": [0, 1], "echo": [0, 0]}
    values["label"] = [1, 0]
    path = tmp_path / "labels" / "recording=r" / "a.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table(values | columns), path)
    with pytest.raises(StoreError) as caught:
        ManualLabels.load(tmp_path, "r")
    assert str(caught.value) == f"{path}: {expected}"
