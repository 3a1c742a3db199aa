"""Every lidar profile, reduced metadata and several sensors in one capture, against ouster-sdk 1.0.1.

The captures are written by the vendor's own packet writer (``frame_to_packets``
and its pcap recorder, in the side interpreter: ``ouster_sdk_captures.py``)
from random field values, read back by the vendor's reader, and decoded by
dustdata: return for return, every pixel field, XYZ to a millimetre.
"""

from __future__ import annotations

import json
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dustdata.cli import main
from dustdata.dataset.config import load_config
from dustdata.dataset.store import FRAMES_FILE
from dustdata.formats.ouster.metadata import SensorInfo, parse_metadata
from dustdata.formats.ouster.points import destagger
from dustdata.formats.ouster.profiles import LIDAR_MODES, PROFILES
from dustdata.sources import open_source
from dustdata.sources.ouster_frames import sweeps_from_packets
from dustdata.sources.ouster_pcap import PcapSource

pytestmark = pytest.mark.ouster_sdk

HERE = Path(__file__).resolve().parent
#: Lidar mode per beam count: small sweeps, every width the vendor writes alike.
MODES = {32: "1024x10", 64: "512x20", 128: "512x10"}
PROFILE_CASES = [(profile, beams) for profile in sorted(PROFILES) for beams in (32, 64, 128)]
#: Reduced metadata (beam tables and lidar_mode, perhaps the product line): (name, beams, mode, prod_line).
REDUCED = [
    ("os1-64-fw2.0", 64, "1024x10", None),
    ("os1-64-2048", 64, "2048x10", "OS-1-64"),
    ("os0-32", 32, "512x10", "OS-0-32-U1"),
    ("os2-128", 128, "1024x20", "OS-2-128"),
    ("dome-128", 128, "512x10", "OS-DOME-128"),
    ("os1-16", 16, "4096x5", "OS-1-16-A1"),
]
#: The sensors of the shared capture: two on one port (told apart by serial), one on a port of its own.
SHARED = {
    "111": ("RNG19_RFL8_SIG16_NIR16", 64, "512x10", 7502, "169.254.0.2"),
    "222": ("RNG19_RFL8_SIG16_NIR16", 64, "512x10", 7502, "169.254.0.3"),
    "333": ("RNG15_RFL8_NIR8_DUAL", 32, "1024x10", 7504, "169.254.0.4"),
}


def beam_tables(beams: int) -> tuple[list[float], list[float]]:
    """Altitudes top to bottom and the four-column azimuth stagger of an OS1."""
    altitude = np.round(np.linspace(21.0, -21.0, beams), 3).tolist()
    azimuth = [(4.23, 1.41, -1.41, -4.23)[row % 4] for row in range(beams)]
    return altitude, azimuth


def sensor_metadata(profile: str, beams: int, mode: str, serial: str, port: int) -> dict[str, Any]:
    """A full legacy-form metadata document of an OS1 in ``profile``."""
    columns = LIDAR_MODES[mode][0]
    altitude, azimuth = beam_tables(beams)
    return {
        "prod_line": f"OS-1-{beams}",
        "prod_sn": serial,
        "build_rev": "v3.1.0",
        "initialization_id": 4242,
        "lidar_mode": mode,
        "udp_port_lidar": port,
        "udp_port_imu": port + 1,
        "beam_altitude_angles": altitude,
        "beam_azimuth_angles": azimuth,
        "lidar_origin_to_beam_origin_mm": 15.806,
        "lidar_to_sensor_transform": [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 36.18, 0, 0, 0, 1],
        "data_format": {
            "pixels_per_column": beams,
            "columns_per_frame": columns,
            "columns_per_packet": 16,
            "column_window": [0, columns - 1],
            "pixel_shift_by_row": [(3 - row % 4) * columns // 128 + row % 3 for row in range(beams)],
            "udp_profile_lidar": profile,
        },
    }


def reduced_metadata(beams: int, mode: str, prod_line: str | None) -> dict[str, Any]:
    """The reduced sensor config: the beam tables and the mode (and perhaps the product line), nothing else."""
    altitude, azimuth = beam_tables(beams)
    document: dict[str, Any] = {"beam_altitude_angles": altitude, "beam_azimuth_angles": azimuth, "lidar_mode": mode}
    if prod_line is not None:
        document["prod_line"] = prod_line
    return document


def frame_ids(info: SensorInfo) -> list[int]:
    """Three sweeps whose ids cross the wrap of a 16-bit counter, or run past it for FUSA's 32-bit one."""
    return [70_000, 70_001, 70_002] if info.header_type == "fusa" else [65_534, 65_535, 0]


@dataclass(frozen=True)
class Capture:
    """A capture the vendor wrote and read back: its sensors' metadata and the vendor's decode."""

    path: Path
    metas: list[Path]
    reference: dict[str, np.ndarray]


def _sensor_spec(meta: Path, info: SensorInfo, seed: int, port: int, src_ip: str) -> dict[str, Any]:
    return {
        "meta": str(meta),
        "seed": seed,
        "serial": int(info.prod_sn or 0),
        "init_id": info.initialization_id or 0,
        "frame_ids": frame_ids(info),
        "port": port,
        "src_ip": src_ip,
        "invalid": [[1, 40, 55]],  # the second sweep has 16 columns whose status says invalid
    }


def _plan(root: Path) -> tuple[dict[str, Any], dict[str, tuple[Path, list[Path]]]]:
    """Metadata files for every capture and report, and the plan the vendor's side runs."""
    captures: list[dict[str, Any]] = []
    named: dict[str, tuple[Path, list[Path]]] = {}

    def add(name: str, sensors: list[tuple[Path, int, str]]) -> None:
        path = root / f"{name}.pcap"
        specs = [
            _sensor_spec(meta, parse_metadata(meta), seed, port, ip)
            for seed, (meta, port, ip) in enumerate(sensors, start=len(captures) * 7)
        ]
        captures.append({"path": str(path), "sensors": specs, "read": [str(meta) for meta, _, _ in sensors]})
        named[name] = (path, [meta for meta, _, _ in sensors])

    for profile, beams in PROFILE_CASES:
        meta = root / f"{profile}-{beams}.json"
        meta.write_text(json.dumps(sensor_metadata(profile, beams, MODES[beams], "992100000123", 7502)))
        add(f"{profile}-{beams}", [(meta, 7502, "169.254.0.2")])
    infos: dict[str, str] = {}
    for name, beams, mode, prod_line in REDUCED:
        meta = root / f"reduced-{name}.json"
        meta.write_text(json.dumps(reduced_metadata(beams, mode, prod_line)))
        infos[name] = str(meta)
    add("reduced", [(root / "reduced-os1-64-fw2.0.json", 7502, "169.254.0.2")])
    shared = []
    for serial, (profile, beams, mode, port, ip) in SHARED.items():
        meta = root / f"sensor-{serial}.json"
        meta.write_text(json.dumps(sensor_metadata(profile, beams, mode, serial, port)))
        shared.append((meta, port, ip))
    add("shared", shared)
    return {"captures": captures, "infos": infos, "infos_out": str(root / "infos.json")}, named


@pytest.fixture(scope="module")
def vendor(tmp_path_factory: pytest.TempPathFactory, ouster_python: Path) -> tuple[dict[str, Capture], dict]:
    """Every capture of the module, written and read back by ouster-sdk in one run of its interpreter."""
    root = tmp_path_factory.mktemp("ouster-sdk")
    plan, named = _plan(root)
    (root / "plan.json").write_text(json.dumps(plan))
    result = subprocess.run(
        [str(ouster_python), str(HERE / "ouster_sdk_captures.py"), str(root / "plan.json")],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    captures = {name: Capture(path, metas, dict(np.load(str(path) + ".npz"))) for name, (path, metas) in named.items()}
    return captures, json.loads((root / "infos.json").read_text())


# ----------------------------------------------------------------------------- return for return


def assert_sweeps_match(source: PcapSource, reference: dict[str, np.ndarray], index: int) -> int:
    """Every field of every sweep the vendor batched, staggered, equals ours; returns how many were compared."""
    info = source.info
    sweeps = list(sweeps_from_packets(info, source.lidar_packets()))
    count = int(reference["sweeps"][index])
    # ouster-sdk emits a sweep when the next begins: it holds back the last one
    assert len(sweeps) - 1 <= count <= len(sweeps)
    assert count >= 2
    for number, sweep in enumerate(sweeps[:count]):
        prefix = f"{index}_{number}_"
        assert sweep.frame_id == int(reference[prefix + "frame_id"])
        np.testing.assert_array_equal(sweep.status.astype(np.int64), reference[prefix + "status"].astype(np.int64))
        names = {key[len(prefix) :] for key in reference if key.startswith(prefix) and key[len(prefix)].isupper()}
        names -= {"xyz_RANGE", "xyz_RANGE2"}
        assert names == {field.name for field in info.profile.fields if not field.name.startswith("RAW32")}
        for name in sorted(names):
            expected = reference[prefix + name]
            ours = sweep.image(name)
            assert ours.dtype == expected.dtype, name
            np.testing.assert_array_equal(ours, expected, err_msg=f"sweep {number} {name}")
    return count


def assert_points_match(source: PcapSource, reference: dict[str, np.ndarray], index: int, count: int) -> None:
    """Every return with range > 0 in a valid column is a point, with the vendor's values and XYZ."""
    info = source.info
    profile = info.profile
    frames = list(source.frames("vendor"))[:count]
    assert len(frames) == count
    for number, frame in enumerate(frames):
        prefix = f"{index}_{number}_"
        points = frame.points
        valid_columns = (reference[prefix + "status"] & 1).astype(bool)
        valid = destagger(info, np.broadcast_to(valid_columns, (info.pixels_per_column, info.columns_per_frame)))
        for echo, suffix in enumerate(("", "2") if profile.dual else ("",)):
            mask = points["echo"] == echo
            ring, column = points["ring"][mask], points["column"][mask]
            image = {name: destagger(info, reference[prefix + name]) for name in ("RANGE", "REFLECTIVITY")}
            range_image = destagger(info, reference[f"{prefix}RANGE{suffix}"])
            assert int(mask.sum()) == int(((range_image > 0) & valid).sum()) > 0
            np.testing.assert_array_equal(points["range_mm"][mask], range_image[ring, column])
            reflectivity = destagger(info, reference[f"{prefix}REFLECTIVITY{suffix}"])
            np.testing.assert_array_equal(points["reflectivity"][mask], reflectivity[ring, column])
            signal = reference.get(f"{prefix}SIGNAL{suffix}")
            intensity = reflectivity if signal is None else destagger(info, signal)
            np.testing.assert_array_equal(points["intensity"][mask], intensity[ring, column].astype(np.float32))
            near_ir = reference.get(prefix + "NEAR_IR")
            ambient = np.zeros_like(image["RANGE"]) if near_ir is None else destagger(info, near_ir)
            np.testing.assert_array_equal(points["ambient"][mask], ambient[ring, column])
            xyz = np.stack([points[axis][mask] for axis in "xyz"], axis=1)
            expected = reference[f"{prefix}xyz_RANGE{suffix}"][ring, column]
            assert np.abs(xyz - expected).max() < 0.001


@pytest.mark.parametrize(("profile", "beams"), PROFILE_CASES)
def test_every_profile_decodes_like_ouster_sdk(vendor, profile: str, beams: int) -> None:
    capture = vendor[0][f"{profile}-{beams}"]
    source = PcapSource(capture.path, meta=capture.metas[0])
    assert source.info.profile.name == profile
    assert source.info.pixels_per_column == beams
    count = assert_sweeps_match(source, capture.reference, 0)
    assert_points_match(source, capture.reference, 0, count)


# ----------------------------------------------------------------------------- reduced metadata


@pytest.mark.parametrize(("name", "beams", "mode", "prod_line"), REDUCED)
def test_reduced_metadata_takes_the_vendors_defaults(vendor, name: str, beams: int, mode: str, prod_line) -> None:
    expected = vendor[1][name]
    info = parse_metadata_of(reduced_metadata(beams, mode, prod_line))
    assert info.profile.name == expected["profile"] == "LEGACY"
    assert info.pixels_per_column == expected["pixels_per_column"] == beams
    assert info.columns_per_frame == expected["columns_per_frame"]
    assert info.columns_per_packet == expected["columns_per_packet"]
    assert list(info.column_window) == expected["column_window"]
    assert info.frequency_hz == expected["fps"]
    assert info.pixel_shift_by_row.tolist() == expected["pixel_shift_by_row"]
    np.testing.assert_allclose(info.beam_to_lidar_transform, expected["beam_to_lidar_transform"])
    np.testing.assert_allclose(info.lidar_to_sensor_transform, expected["lidar_to_sensor_transform"])
    assert info.packet_size == expected["packet_size"]
    # and each default is named
    assumed = " ".join(info.assumed)
    for key in ("udp_profile_lidar", "pixel_shift_by_row", "lidar_origin_to_beam_origin_mm", "lidar_to_sensor"):
        assert key in assumed


def parse_metadata_of(document: dict[str, Any]) -> SensorInfo:
    from dustdata.formats.ouster.metadata import parse_metadata_text

    return parse_metadata_text(json.dumps(document), "reduced.json")


def test_reduced_metadata_capture_decodes_like_ouster_sdk(vendor, capsys) -> None:
    capture = vendor[0]["reduced"]
    source = PcapSource(capture.path, meta=capture.metas[0])
    assert source.info.beam_to_lidar_transform[0, 3] == 12.163  # no product line: the vendor's fallback
    count = assert_sweeps_match(source, capture.reference, 0)
    assert_points_match(source, capture.reference, 0, count)
    code, stdout, _ = run_cli(["info", str(capture.path), "--meta", str(capture.metas[0])], capsys)
    assert code == 0
    assumed = next(line for line in stdout.splitlines() if line.startswith("assumed:"))
    for default in ("udp_profile_lidar = LEGACY", "pixels_per_column = 64", "lidar_origin_to_beam_origin_mm = 12.163"):
        assert default in assumed


def test_missing_pixels_per_column_is_the_beam_tables_length() -> None:
    document = sensor_metadata("RNG19_RFL8_SIG16_NIR16", 64, "512x10", "1", 7502)
    del document["data_format"]["pixels_per_column"]
    info = parse_metadata_of(document)
    assert info.pixels_per_column == 64
    assert info.assumed == ("data_format.pixels_per_column = 64 (the beam angle tables)",)


# ----------------------------------------------------------------------------- several sensors


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


@pytest.mark.filterwarnings("ignore:.*other sensors' lidar packets")
@pytest.mark.parametrize("serial", sorted(SHARED))
def test_each_sensor_of_a_shared_capture_decodes_like_ouster_sdk(vendor, serial: str) -> None:
    capture = vendor[0]["shared"]
    index = sorted(SHARED).index(serial)
    source = PcapSource(capture.path, meta=capture.metas, sensor=serial)
    assert source.info.prod_sn == serial
    count = assert_sweeps_match(source, capture.reference, index)
    assert_points_match(source, capture.reference, index, count)


def test_one_sensors_metadata_keeps_its_packets_and_names_the_others(vendor) -> None:
    capture = vendor[0]["shared"]
    source = PcapSource(capture.path, meta=capture.metas[0])
    with pytest.warns(UserWarning, match="other sensors' lidar packets") as caught:
        frames = list(source.frames("one"))
    message = str(caught[0].message)
    assert "sn 222 on port 7502" in message
    assert "sn 333 on port 7504" in message
    assert "read only those of sn 111" in message
    assert len(frames) == 3
    assert source.counts.other_serials == {222: len(frames) * 32}  # 512 columns: 32 packets a sweep
    assert source.counts.foreign == {(7504, 4352, 333): len(frames) * 64}


def test_info_lists_each_sensor(vendor, capsys) -> None:
    capture = vendor[0]["shared"]
    argv = ["info", str(capture.path), *(arg for meta in capture.metas for arg in ("--meta", str(meta)))]
    code, stdout, _ = run_cli(argv, capsys)
    assert code == 0
    assert "sensors:    3 (sn 111 (sensor-111.json), sn 222 (sensor-222.json), sn 333 (sensor-333.json))" in stdout
    blocks = stdout.split("--- sensor ")[1:]
    assert len(blocks) == 3
    for block, (serial, (profile, beams, mode, port, _)) in zip(blocks, sorted(SHARED.items()), strict=True):
        assert f"(sn {serial})" in block
        assert profile in block
        assert f"{mode} ({beams} beams" in block
        assert "sweeps:     3 (0 incomplete)" in block
        assert f"on UDP port {port}" in block
    assert "others:" not in stdout
    code, stdout, _ = run_cli(["info", str(capture.path), "--meta", str(capture.metas[0])], capsys)
    others = next(line for line in stdout.splitlines() if line.startswith("others:"))
    assert "sn 222 on port 7502" in others
    assert "sn 333 on port 7504" in others


def test_ingest_takes_one_meta_per_sensor_and_the_serial(vendor, capsys, tmp_path: Path) -> None:
    capture = vendor[0]["shared"]
    metas = [arg for meta in capture.metas for arg in ("--meta", str(meta))]
    out = tmp_path / "store"
    code, _, stderr = run_cli(["ingest", str(capture.path), *metas, "--out", str(out)], capsys)
    assert code == 2
    assert stderr.count("\n") == 1
    assert "metadata of 3 sensors given" in stderr
    assert "--sensor" in stderr
    assert not out.exists()
    code, stdout, stderr = run_cli(["ingest", str(capture.path), *metas, "--sensor", "333", "--out", str(out)], capsys)
    assert code == 0, stderr
    assert "3 frames" in stdout
    assert "sn 111 on port 7502" in stderr  # the others are named
    import pyarrow.parquet as pq

    rows = pq.read_table(out / FRAMES_FILE).to_pylist()
    assert [row["frame_id"] for row in rows] == [65534, 65535, 0]
    code, _, stderr = run_cli(["ingest", str(capture.path), *metas, "--sensor", "444", "--out", str(out)], capsys)
    assert code == 2
    assert "no metadata given describes sensor sn 444" in stderr


def test_config_sensor_key_picks_the_sensor(vendor, tmp_path: Path) -> None:
    from dustdata.build.worker import source_options

    capture = vendor[0]["shared"]
    config = tmp_path / "dataset.toml"
    metas = ", ".join(f'"{meta}"' for meta in capture.metas)
    config.write_text(
        '[dataset]\nname = "d"\nversion = "1.0.0"\n\n[[subsets]]\nname = "s"\nkind = "static"\n\n'
        f'[[recordings]]\nsubset = "s"\nname = "r"\npath = "{capture.path}"\nmeta = [{metas}]\nsensor = "222"\n'
        'frames = "1:"\nreference = {frames = "0:1"}\n'
    )
    (recording,) = load_config(config).recordings
    assert recording.source.sensor == recording.reference.sensor == "222"
    assert recording.effective()["source"]["sensor"] == "222"
    assert len(recording.effective()["source"]["meta"]) == 3
    options = source_options(recording, recording.source)
    assert options == {"sensor": "222"}
    source = open_source(recording.source.path, meta=recording.source.meta, **options)
    assert isinstance(source, PcapSource)
    assert source.info.prod_sn == "222"
    assert len(source.input_files()) == 4
