"""The simulator's pieces: sensor model, packets for every profile, physics, determinism, CLI."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dustdata.cli import main as cli_main
from dustdata.errors import DustdataError
from dustdata.formats.ouster.encode import encode_sweep, stagger
from dustdata.formats.ouster.packets import PacketFormat
from dustdata.formats.ouster.points import destagger
from dustdata.formats.ouster.profiles import PROFILES
from dustdata.frame import LABEL_DUST
from dustdata.simulate.drive import Drive, drive_motion, wheel_odometry
from dustdata.simulate.dust import Release, make_puffs, puffs_at
from dustdata.simulate.presets import DUAL, SINGLE, RecordingSpec, SensorSpec, get_preset
from dustdata.simulate.raw import write_pcap_recording
from dustdata.simulate.recording import plan_recording, simulate_sweeps, stable_seed
from dustdata.simulate.scenes import HAMMER, lab_room
from dustdata.simulate.sensor import make_sensor
from dustdata.simulate.sweep import (
    Conditions,
    profile_fields,
    rays_in_world,
    simulate_returns,
    static_view,
    to_sweep,
)
from dustdata.simulate.writer import simulate
from dustdata.sources.ouster_frames import sweeps_from_packets
from dustdata.sources.ouster_pcap import PcapSource

from conftest import OUSTER_DATA, OUSTER_STEMS
from ouster_util import real_packets

HERE = Path(__file__).resolve().parent
MINI = get_preset("uchile-mini")
VENDOR_DTYPES = {"RANGE": np.uint32, "RANGE2": np.uint32, "REFLECTIVITY": np.uint8, "REFLECTIVITY2": np.uint8}


def lab_sweep(beams: int, mode: str, profile: str, *, mass: float = 30.0, seed: int = 1):
    """One dusty sweep of the lab room, its sensor, and the same sweep without dust."""
    sensor = make_sensor(beams, mode, profile)
    scene = lab_room()
    rng = np.random.default_rng(seed)
    puffs = make_puffs([Release((2.2, 0.2, 1.0), 0.0, 2.0, mass)], scene, rng)
    origin, direction = rays_in_world(sensor, np.eye(3), np.asarray(scene.sensor_position))
    view = static_view(scene.static_boxes(), origin, direction, rng.uniform(size=len(origin)))
    movers = scene.movers_at(0.0)
    dusty = Conditions(view, movers, puffs_at(puffs, 2.5), scene.ambient, sensor.echoes)
    clean = replace(dusty, puffs=puffs_at(puffs, -1.0))
    timestamps = 10**9 + np.arange(sensor.columns, dtype=np.int64) * (sensor.period_ns // sensor.columns)
    with_dust = to_sweep(sensor, simulate_returns(origin, direction, dusty, np.random.default_rng(7)), 0, 9, timestamps)
    without = to_sweep(sensor, simulate_returns(origin, direction, clean, np.random.default_rng(7)), 0, 9, timestamps)
    return sensor, with_dust, without


# --------------------------------------------------------------------------- sensor and packets


def test_sensor_takes_the_real_beam_intrinsics_and_scales_the_stagger() -> None:
    real = json.loads((OUSTER_DATA / "OS-0-32-U1_v2.2.0_1024x10.json").read_text())
    sensor = make_sensor(32, "512x10", SINGLE)
    assert sensor.metadata["beam_altitude_angles"] == real["beam_altitude_angles"]
    assert sensor.metadata["beam_azimuth_angles"] == real["beam_azimuth_angles"]
    assert sensor.info.profile.name == SINGLE
    assert sensor.columns == 512
    shifts = np.asarray(real["data_format"]["pixel_shift_by_row"])
    assert np.array_equal(sensor.info.pixel_shift_by_row, shifts // 2)
    assert np.allclose(np.linalg.norm(sensor.direction, axis=-1), 1.0)
    dense = make_sensor(128, "1024x10", DUAL)
    assert dense.beams == 128
    assert dense.metadata["prod_line"].startswith("OS-0-128")


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_capture_decodes_to_what_was_encoded_for_every_profile(tmp_path: Path, profile: str) -> None:
    spec = RecordingSpec("enc-check", "interior-1", SensorSpec(32, "512x10", profile), 0.4, lead_in_s=0.0)
    plan = plan_recording(spec, MINI.subset("interior-1"), 11)
    sweeps: list = []
    capture, meta = tmp_path / "enc.pcap", tmp_path / "enc.json"
    write_pcap_recording(plan, capture, meta, sweeps.append)
    info = plan.sensor.info
    expected = [profile_fields(info, sweep) for sweep in sweeps]
    # digest style: every staggered field of every sweep hashes as the encoded image does
    raw = list(PcapSource(capture, meta=meta).lidar_packets())
    decoded = list(sweeps_from_packets(info, raw))
    assert len(decoded) == len(sweeps) == 4
    for sweep, images, raw_sweep in zip(sweeps, expected, decoded, strict=True):
        assert raw_sweep.frame_id == sweep.frame_id % (1 << (32 if info.header_type == "fusa" else 16))
        assert np.array_equal(raw_sweep.timestamp.astype(np.int64), sweep.column_timestamp_ns)
        for name, image in images.items():
            dtype = VENDOR_DTYPES.get(name, np.uint16)
            want = hashlib.md5(stagger(info, image).astype(dtype).tobytes()).hexdigest()
            assert hashlib.md5(raw_sweep.image(name).astype(dtype).tobytes()).hexdigest() == want, name
    # and as Frames: every return (range > 0) at its ring, column and echo with its values
    frames = list(PcapSource(capture, meta=meta).frames("enc-check"))
    for frame, images in zip(frames, expected, strict=True):
        points = frame.points
        for echo, suffix in enumerate(("", "2") if info.profile.dual else ("",)):
            mask = points["echo"] == echo
            ring, column = points["ring"][mask], points["column"][mask]
            range_image = images[f"RANGE{suffix}"]
            assert mask.sum() == np.count_nonzero(range_image)
            assert np.array_equal(points["range_mm"][mask], range_image[ring, column])
            assert np.array_equal(points["reflectivity"][mask], images[f"REFLECTIVITY{suffix}"][ring, column])
            if f"SIGNAL{suffix}" in images:
                assert np.array_equal(points["intensity"][mask], images[f"SIGNAL{suffix}"][ring, column])
            if "NEAR_IR" in images:
                assert np.array_equal(points["ambient"][mask], images["NEAR_IR"][ring, column])
            else:  # profiles without near-infrared: ambient is zero
                assert not points["ambient"][mask].any()
        sensor = plan.sensor
        ring, column = points["ring"], points["column"]
        xyz = points["range_mm"][:, None] / 1000.0 * sensor.direction[ring, column] + sensor.offset[ring, column]
        assert np.allclose(np.stack([points["x"], points["y"], points["z"]], axis=1), xyz, atol=1e-4)


@pytest.mark.parametrize("stem", OUSTER_STEMS)
def test_encoding_a_real_sweep_gives_back_the_vendors_packet_bytes(stem: str) -> None:
    info, packets = real_packets(stem)
    real = np.stack([np.frombuffer(packet, dtype=np.uint8) for packet in packets])
    packet_format = PacketFormat(info)
    columns = packet_format.column_headers(real)
    width, beams = info.columns_per_frame, info.pixels_per_column
    staggered = {
        name: values.reshape(width, beams).T
        for name, values in packet_format.pixel_fields(real).items()
        if not name.startswith("RAW")
    }
    assert "FLAGS" in staggered
    images = {name: destagger(info, image) for name, image in staggered.items()}
    frame_id = packet_format.frame_id(packets[0])
    ours = encode_sweep(info, images, columns["TIMESTAMP"].reshape(-1).astype(np.int64), frame_id)
    footer = info.profile.packet_footer_bytes()
    assert ours.shape == real.shape
    # headers, column headers, pixels: all the vendor's bytes except the (debug) packet footer
    assert np.array_equal(ours[:, : ours.shape[1] - footer], real[:, : real.shape[1] - footer])


def test_encoder_rejects_partial_sweeps() -> None:
    sensor = make_sensor(32, "512x10", DUAL)
    info = replace(sensor.info, column_window=(0, 255))
    with pytest.raises(ValueError, match="whole sweeps"):
        encode_sweep(info, {}, np.zeros(512, dtype=np.int64), 0)


@pytest.mark.ouster_sdk
@pytest.mark.parametrize(
    "sensor", [SensorSpec(32, "1024x10", DUAL), SensorSpec(128, "512x10", DUAL), SensorSpec(32, "512x10", SINGLE)]
)
def test_simulated_capture_decodes_identically_with_ouster_sdk(
    tmp_path: Path, ouster_python: Path, sensor: SensorSpec
) -> None:
    spec = RecordingSpec("sdk-check", "interior-1", sensor, 3.0, lead_in_s=0.0, releases=1)
    plan = replace(plan_recording(spec, MINI.subset("interior-1"), 4), sweeps=4)
    plan = replace(plan, puffs=replace(plan.puffs, t_release=plan.puffs.t_release - 2.0))  # dust from the start
    sweeps: list = []
    capture, meta = tmp_path / "sdk.pcap", tmp_path / "sdk.json"
    write_pcap_recording(plan, capture, meta, sweeps.append)
    assert sum(int((sweep.label == LABEL_DUST).sum()) for sweep in sweeps) > 0
    expected = tmp_path / "expected.npz"
    np.savez(
        expected,
        frame_id=np.array([sweep.frame_id % (1 << 16) for sweep in sweeps]),
        column_timestamp_ns=np.stack([sweep.column_timestamp_ns for sweep in sweeps]),
        range_mm=np.stack([sweep.range_mm for sweep in sweeps]),
        reflectivity=np.stack([sweep.reflectivity for sweep in sweeps]),
        signal=np.stack([sweep.signal for sweep in sweeps]),
        near_ir=np.stack([sweep.near_ir for sweep in sweeps]),
    )
    result = subprocess.run(
        [str(ouster_python), str(HERE / "simulate_ouster_check.py"), str(capture), str(meta), str(expected)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["scans"] >= 3
    wanted = {"RANGE", "REFLECTIVITY", "SIGNAL", "NEAR_IR"} | (
        {"RANGE2", "SIGNAL2"} if sensor.profile == DUAL else set()
    )
    assert wanted <= set(report["fields"])


# --------------------------------------------------------------------------- physics


def test_dust_returns_sit_in_front_of_the_surface_with_the_surface_as_second_return() -> None:
    _, dusty, clean = lab_sweep(32, "512x10", DUAL)
    dust = dusty.label[0] == LABEL_DUST
    assert dust.sum() > 200
    assert not (dusty.label[1] == LABEL_DUST).any()  # the surface behind is never dust
    behind = clean.range_mm[0][dust]
    seen = behind > 0
    assert (dusty.range_mm[0][dust][seen] < behind[seen] - 400).all()
    second = dusty.range_mm[1][dust]
    kept = (second > 0) & seen
    assert kept.mean() > 0.3
    assert np.abs(second[kept].astype(np.int64) - behind[kept]).max() < 200  # the same surface, range noise only
    # dust is dim and low in reflectivity next to the surfaces
    assert np.median(dusty.reflectivity[0][dust]) < 0.5 * np.median(clean.reflectivity[0][clean.range_mm[0] > 0])
    assert np.median(dusty.signal[1][dust][kept]) < np.median(clean.signal[0][dust][kept])


def test_dense_plumes_hide_the_surface_behind() -> None:
    _, thin, _ = lab_sweep(32, "512x10", DUAL, mass=8.0)
    _, dense, _ = lab_sweep(32, "512x10", DUAL, mass=200.0)

    def lost_share(sweep) -> float:
        dust = sweep.label[0] == LABEL_DUST
        return float((sweep.range_mm[1][dust] == 0).mean())

    assert (dense.label[0] == LABEL_DUST).sum() > (thin.label[0] == LABEL_DUST).sum()
    assert lost_share(dense) > lost_share(thin) + 0.1


def test_second_dust_share_gives_dense_plumes_a_dust_second_return_behind_the_first() -> None:
    sensor, off, _ = lab_sweep(32, "512x10", DUAL, mass=60.0)
    scene = lab_room()
    rng = np.random.default_rng(1)
    puffs = make_puffs([Release((2.2, 0.2, 1.0), 0.0, 2.0, 60.0)], scene, rng)
    origin, direction = rays_in_world(sensor, np.eye(3), np.asarray(scene.sensor_position))
    view = static_view(scene.static_boxes(), origin, direction, rng.uniform(size=len(origin)))
    dense = Conditions(view, scene.movers_at(0.0), puffs_at(puffs, 2.5), scene.ambient, 2, second_dust_share=1.0)
    on = to_sweep(
        sensor, simulate_returns(origin, direction, dense, np.random.default_rng(7)), 0, 9, off.column_timestamp_ns
    )
    twice = (on.label[0] == LABEL_DUST) & (on.label[1] == LABEL_DUST) & (on.range_mm[1] > 0)
    assert twice.sum() > 50
    assert not ((off.label[0] == LABEL_DUST) & (off.label[1] == LABEL_DUST) & (off.range_mm[1] > 0)).any()
    gap_mm = on.range_mm[1][twice].astype(np.int64) - on.range_mm[0][twice]
    assert gap_mm.min() >= 499  # at least SECOND_DUST_MIN_GAP_M behind the first
    assert (on.target[1][twice] == 0).all()  # dust hits no object
    # the first returns are the knob-off ones: the second dust is drawn after everything else
    assert np.array_equal(on.range_mm[0], off.range_mm[0])
    assert np.array_equal(on.label[0], off.label[0])
    # where no second dust echo came, the second return is what it was
    alone = ~twice
    assert np.array_equal(on.range_mm[1][alone & (on.range_mm[1] > 0)], off.range_mm[1][alone & (on.range_mm[1] > 0)])


def test_dense_confounders_preset_turns_the_knob_on_for_dusty_recordings_only() -> None:
    plain = get_preset("uchile-confounders")
    dense = get_preset("uchile-confounders-dense")
    assert [recording.name for recording in dense.recordings] == [recording.name for recording in plain.recordings]
    assert all(recording.second_dust_share == 0 for recording in plain.recordings + MINI.recordings)
    assert all((recording.second_dust_share > 0) != recording.clean for recording in dense.recordings)
    with pytest.raises(DustdataError, match="second_dust_share must be in"):
        RecordingSpec("thick", "interior-1", SensorSpec(), 5.0, second_dust_share=1.5)


def test_glass_passes_beams_on_and_mirrors_some_and_dark_surfaces_drop_returns() -> None:
    sensor = make_sensor(32, "1024x10", DUAL)
    scene = lab_room()
    origin, direction = rays_in_world(sensor, np.eye(3), np.asarray(scene.sensor_position))
    view = static_view(scene.static_boxes(), origin, direction, np.random.default_rng(0).uniform(size=len(origin)))
    through = np.isfinite(view.pane_t)
    assert through.sum() > 500
    assert (view.surface.t[through] > view.pane_t[through]).all()  # returns from behind the pane
    ghosts = np.isfinite(view.ghost_t)
    assert 0.1 < ghosts.sum() / through.sum() < 0.5
    assert (view.ghost_t[ghosts] > view.pane_t[ghosts]).all()
    conditions = Conditions(
        view, scene.movers_at(0.0), puffs_at(make_puffs([], scene, np.random.default_rng(0)), 0.0), 40.0, 2
    )
    returns = simulate_returns(origin, direction, conditions, np.random.default_rng(3))
    hit = np.isfinite(view.surface.t)
    dark = hit & (view.surface.reflectivity < 8)
    bright = hit & (view.surface.reflectivity > 40)
    assert dark.sum() > 50
    assert (returns.range_m[0][dark] > 0).mean() < 0.5 < (returns.range_m[0][bright] > 0).mean()


def test_lead_in_is_dust_free_and_the_person_walks_through_after_it() -> None:
    spec = RecordingSpec("walk", "interior-1", SensorSpec(32, "512x10", DUAL), 4.0, lead_in_s=1.0, person=True)
    plan = plan_recording(spec, MINI.subset("interior-1"), 2)
    walker = plan.scene.movers[0]
    assert walker.t_start_s > plan.sweep_start_s(plan.lead_in_sweeps)
    sweeps = list(simulate_sweeps(plan))
    assert len(sweeps) == 40
    dust = [int((sweep.label == LABEL_DUST).sum()) for sweep in sweeps]
    assert sum(dust[: plan.lead_in_sweeps]) == 0
    assert sum(dust[plan.lead_in_sweeps :]) > 0
    inside = [i for i in range(plan.sweeps) if walker.t_start_s + 0.2 < plan.sweep_start_s(i) < walker.t_end_s - 0.2]
    assert inside
    reference = sweeps[0].range_mm[0].astype(np.int64)
    closer = [((sweeps[i].range_mm[0] > 0) & (sweeps[i].range_mm[0] < reference - 1000)).sum() for i in inside]
    assert min(closer) > 5  # something much closer than the room is in view while the person walks


def test_confounders_come_in_after_the_lead_in_and_the_truth_names_them() -> None:
    spec = RecordingSpec("crowd", "interior-1", SensorSpec(32, "512x10", DUAL), 7.0, lead_in_s=1.0, confounders=True)
    plan = plan_recording(spec, MINI.subset("interior-1"), 2)
    first = len(plan.scene.boxes)  # movers' object ids follow the static boxes' (truth ids are 1-based)
    names = [mover.name for mover in plan.scene.movers]
    assert {"person walking (bright)", "person walking (dark)", "cart (dark)", "person standing (dark)"} <= set(names)
    lead_in_end = plan.sweep_start_s(plan.lead_in_sweeps)
    walking = [number for number, mover in enumerate(plan.scene.movers) if not mover.period_s]
    assert all(plan.scene.movers[number].t_start_s >= lead_in_end for number in walking)
    stander = names.index("person standing (dark)")
    sweeps = list(simulate_sweeps(plan))
    seen = [set(np.unique(sweep.target[sweep.range_mm > 0]).tolist()) for sweep in sweeps]
    movers = {first + number + 1 for number in walking}
    assert not any(ids & movers for ids in seen[: plan.lead_in_sweeps])
    assert movers <= set().union(*seen[plan.lead_in_sweeps :])  # every confounder is seen
    assert first + stander + 1 in seen[-1]  # the person who walked in still stands at the end
    label, target = sweeps[-1].label, sweeps[-1].target
    assert not target[label == LABEL_DUST].any()


def test_the_breaker_rests_through_the_lead_in_then_swings_its_hammer() -> None:
    spec = RecordingSpec("machine", "interior-1", SensorSpec(32, "512x10", DUAL), 5.0, lead_in_s=1.0, confounders=True)
    plan = plan_recording(spec, MINI.subset("interior-1"), 2)
    assert HAMMER.name not in [box.name for box in plan.scene.boxes]  # the moving part stands in for it
    hammer = next(mover for mover in plan.scene.movers if mover.replaces == HAMMER.name)
    assert hammer.name == "breaker hammer (moving)"
    lead_in_end = plan.sweep_start_s(plan.lead_in_sweeps)
    at_rest = hammer.box_at(lead_in_end - 0.5)
    assert at_rest is not None
    assert np.allclose(at_rest.lo, HAMMER.lo)
    assert np.allclose(at_rest.hi, HAMMER.hi)
    swung = hammer.box_at(hammer.t_end_s + hammer.period_s / 2)
    assert swung is not None
    assert np.allclose(np.subtract(swung.lo, HAMMER.lo), hammer.stroke)
    assert hammer.t_end_s >= lead_in_end  # it starts moving after the dust-free lead-in
    plain = plan_recording(replace(spec, confounders=False), MINI.subset("interior-1"), 2)
    assert HAMMER in plain.scene.boxes  # without confounders the hammer is part of the static scene
    parts = [len(plan.scene.boxes) + number + 1 for number, mover in enumerate(plan.scene.movers) if mover.period_s]
    assert len(parts) == 2  # the boom and the hammer
    reference = None
    moved = 0
    for sweep in simulate_sweeps(plan):
        hit = np.isin(sweep.target[0], parts) & (sweep.range_mm[0] > 0)
        if sweep.index < plan.lead_in_sweeps:
            reference = hit if reference is None else reference | hit
        elif reference is not None:
            moved += int((hit & ~reference).sum())
    assert moved > 10  # after the lead-in the machine returns from pixels where it never was


def test_uchile_mini_has_confounders_in_a_recording_of_every_subset() -> None:
    with_confounders = {recording.subset for recording in MINI.recordings if recording.confounders}
    assert with_confounders == {subset.name for subset in MINI.subsets}
    # never in a clean reference: what the reference saw is not foreground
    assert not any(recording.confounders for recording in MINI.recordings if recording.clean)


def test_dust_near_surfaces_comes_closer_to_them_than_the_usual_gap() -> None:
    sensor = SensorSpec(32, "512x10", DUAL)
    gaps = []
    for near in (False, True):
        spec = RecordingSpec("wall", "interior-1", sensor, 5.0, lead_in_s=1.0, near_surface_dust=near)
        plan = plan_recording(spec, MINI.subset("interior-1"), 4)
        sweeps = list(simulate_sweeps(plan))
        close = 0
        for sweep in sweeps[plan.lead_in_sweeps :]:
            dusty = (sweep.label[0] == LABEL_DUST) & (sweep.range_mm[1] > 0)
            gap_mm = sweep.range_mm[1].astype(np.int64) - sweep.range_mm[0].astype(np.int64)
            close += int((dusty & (gap_mm < 300)).sum())
        gaps.append(close)
    assert gaps[0] == 0  # the usual gap keeps dust 0.45 m off the surface behind it
    assert gaps[1] > 20


def test_odometry_drifts_a_little_from_the_true_drive() -> None:
    truth = drive_motion(Drive(), 30.0)
    odometry = wheel_odometry(truth, 30.0, np.random.default_rng(5))
    assert np.allclose(np.diff(odometry.t_s), 0.02)
    x, y, _ = truth.planar(odometry.t_s)
    error = np.hypot(odometry.x - x, odometry.y - y)
    assert error[0] == 0.0
    assert 0.005 < error[-1] < 1.0
    assert np.hypot(x[-1] - x[0], y[-1] - y[0]) > 10.0  # the robot really went somewhere


def test_stable_seed_does_not_depend_on_python_hash() -> None:
    code = "from dustdata.simulate.recording import stable_seed; print(stable_seed(3, 'int1-r01'))"
    env = {**os.environ, "PYTHONHASHSEED": "123"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert int(out.stdout) == stable_seed(3, "int1-r01")
    assert stable_seed(3, "int1-r01") != stable_seed(4, "int1-r01")


# --------------------------------------------------------------------------- files


def digests(root: Path) -> dict[str, str]:
    return {
        str(path.relative_to(root)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(root.rglob("*"))
        if path.is_file()
    }


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory):
    """A tenth of uchile-mini, seed 7."""
    root = tmp_path_factory.mktemp("small")
    return root / "sim", simulate(root / "sim", seed=7, scale=0.1)


def test_same_seed_gives_the_same_bytes_and_another_seed_does_not(tmp_path: Path, small) -> None:
    root, report = small
    simulate(tmp_path / "b", seed=7, scale=0.1)
    simulate(tmp_path / "c", seed=8, scale=0.1)
    a, b, c = digests(root), digests(tmp_path / "b"), digests(tmp_path / "c")
    assert a == b
    assert a.keys() == c.keys()
    changed = [name for name in a if a[name] != c[name] and name.startswith(("raw/", "truth/"))]
    assert len(changed) > len(report.recordings)
    assert any(name.endswith(".mcap") for name in a)
    assert any(name.endswith(".db3") for name in a)


def test_truth_rows_match_the_sweeps(small) -> None:
    root, report = small
    for recording in report.recordings:
        stem = recording.name.replace("-", "_")
        table = pq.read_table(root / "truth" / f"{stem}.parquet")
        assert table.schema.names == ["recording", "frame", "ring", "column", "echo", "label", "object"]
        objects = json.loads(table.schema.metadata[b"dustdata.objects"])
        target, label = table.column("object").to_numpy(), table.column("label").to_numpy()
        assert not target[label == 1].any()  # dust hit no object
        assert (target[label == 0] >= 1).all()  # every other return names the object it hit
        assert target.max() <= len(objects)
        assert str(table.schema.field("recording").type) == "string"
        assert table.num_rows == recording.returns
        frames = table.column("frame").to_numpy()
        assert set(np.unique(frames)) == set(range(recording.sweeps))
        assert int(table.column("label").to_numpy().sum()) == recording.dust
        assert set(table.column("recording").unique().to_pylist()) == {recording.name}
        ring, column, echo = (table.column(name).to_numpy().astype(np.int64) for name in ("ring", "column", "echo"))
        keys = (frames.astype(np.int64) << 32) | (ring << 16) | (column << 1) | echo
        assert len(np.unique(keys)) == table.num_rows


def test_cli_simulate_writes_a_config_and_refuses_a_used_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cli"
    with pytest.raises(SystemExit) as done:
        cli_main(["simulate", str(out), "--scale", "0.1", "--seed", "2"])
    assert done.value.code in (0, None)
    assert "interior-1" in capsys.readouterr().out
    assert (out / "dataset.toml").is_file()
    with pytest.raises(SystemExit) as refused:
        cli_main(["simulate", str(out)])
    assert refused.value.code == 2
    assert "holds another simulation (preset uchile-mini, seed 2, scale 0.1)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as unknown:
        cli_main(["simulate", str(tmp_path / "other"), "--preset", "nope"])
    assert unknown.value.code == 2
