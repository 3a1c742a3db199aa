from __future__ import annotations

import fcntl
import inspect
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dustdata.build.pipeline import build_dataset
from dustdata.build.worker import source_options
from dustdata.cli import main
from dustdata.dataset.config import load_config
from dustdata.dataset.labels import write_manual_labels
from dustdata.dataset.manifest import TruthCounts
from dustdata.dataset.store import iter_frames, open_points, read_frames
from dustdata.errors import BuildError, OutputError
from dustdata.files import claim_folder
from dustdata.frame import LABEL_DUST, SOURCE_MANUAL

import build_scene

TESTS = Path(__file__).resolve().parent

CONFIG = """
[dataset]
name = "synthetic"
version = "1.0.0"
license = "CC-BY-4.0"

[defaults]
min_range_m = 0.3
max_range_m = 50.0
echoes = "merge"

[[subsets]]
name = "interior"
kind = "static"
split = [80, 10, 10]

[[subsets]]
name = "yard"
kind = "moving"
prelabel = { zeta_m = 0.2 }

[[recordings]]
subset = "interior"
name = "s1"
path = "raw/s1.scene"
reference = { frames = "0:4" }
frames = "4:"
truth = "truth.parquet"

[[recordings]]
subset = "interior"
name = "s2"
path = "raw/s2.scene"
reference = { path = "raw/s2_clean.scene" }
truth = "truth.parquet"

[[recordings]]
subset = "yard"
name = "m1"
path = "raw/m1.scene"
reference = { path = "raw/m1_clean.scene" }
truth = "truth.parquet"
"""


def make_dataset(root: Path, *, delay_s: float = 0.0, config: str = CONFIG) -> Path:
    raw = root / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    build_scene.write_scene(raw / "s1.scene", frames=10, dust_from=4, seed=1, delay_s=delay_s)
    build_scene.write_scene(raw / "s2.scene", frames=6, seed=2, delay_s=delay_s)
    build_scene.write_scene(raw / "s2_clean.scene", frames=4, seed=3, dust_probability=0.0)
    build_scene.write_scene(raw / "m1.scene", frames=10, seed=4, speed_m_s=0.5, delay_s=delay_s)
    build_scene.write_scene(raw / "m1_clean.scene", frames=10, seed=5, speed_m_s=0.5, dust_probability=0.0)
    scenes = {name: raw / f"{name}.scene" for name in ("s1", "s2", "m1")}
    build_scene.write_truth(root / "truth.parquet", scenes)
    path = root / "dataset.toml"
    path.write_text(config, encoding="utf-8")
    return path


def build(config: Path, out: Path, **options: object) -> object:
    return build_dataset(config, out, opener=build_scene.open_scene, **options)  # type: ignore[arg-type]


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        path.relative_to(root).as_posix(): path.read_bytes()
        for path in sorted(root.rglob("*"))
        if path.is_file() and path.name != ".lock"
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("dataset"))


@pytest.fixture(scope="module")
def built(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object]:
    out = tmp_path_factory.mktemp("built") / "out"
    return out, build(dataset, out, jobs=1)


def test_build_writes_store_manifest_and_table(built: tuple[Path, object], dataset: Path) -> None:
    out, result = built
    assert result.ok  # type: ignore[attr-defined]
    frames = read_frames(out)
    assert sorted(set(frames.column("recording").to_pylist())) == ["m1", "s1", "s2"]
    s1 = [row for row in frames.to_pylist() if row["recording"] == "s1"]
    assert [row["frame"] for row in s1] == list(range(6))  # "4:" renumbered from 0
    assert json.loads(s1[0]["attrs"])["source_frame"] == "4"
    points = open_points(out).to_table()
    manifest_text = (out / "manifest.json").read_text()
    manifest = json.loads(manifest_text)
    assert str(dataset.parent) not in manifest_text  # no absolute paths
    assert manifest["config"]["sha256"] == load_config(dataset).sha256
    by_name = {entry["name"]: entry for entry in manifest["recordings"]}
    assert by_name["s1"]["frames"] == 6
    assert sum(entry["points"] for entry in manifest["recordings"]) == points.num_rows
    for entry in manifest["recordings"]:
        assert {item["path"] for item in entry["inputs"]} >= {f"raw/{entry['name']}.scene", "truth.parquet"}
        dust = int(
            np.count_nonzero(
                points.filter(pa.compute.equal(points["recording"], entry["name"]))["label"].to_numpy() == LABEL_DUST
            )
        )
        assert entry["dust"] == dust
    assert "prelabel_score" in points.column_names
    assert set(np.unique(points["label_source"].to_numpy()).tolist()) <= {0, 1}
    subsets = {entry["name"]: entry for entry in manifest["subsets"]}
    assert subsets["interior"]["truth"]["precision"] >= 0.95
    assert subsets["interior"]["truth"]["recall"] >= 0.95
    assert subsets["yard"]["truth"]["precision"] >= 0.9
    assert subsets["yard"]["truth"]["recall"] >= 0.9
    assert 0 < subsets["interior"]["dust_percent"] < 12
    table = result.describe()  # type: ignore[attr-defined]
    assert "interior" in table
    assert "precision" in table
    assert "3 recordings built" in table


def test_rebuild_is_incremental_and_identical_across_executors(
    built: tuple[Path, object], dataset: Path, tmp_path: Path
) -> None:
    out, _ = built
    again = build(dataset, out, jobs=1)
    assert all(outcome.cached for outcome in again.outcomes)  # type: ignore[attr-defined]
    pooled = tmp_path / "pooled"
    build(dataset, pooled, jobs=2)
    assert tree_bytes(pooled) == tree_bytes(out)


def test_only_changed_recordings_are_rebuilt(dataset: Path, tmp_path: Path) -> None:
    root = tmp_path / "copy"
    config = make_dataset(root)
    out = tmp_path / "out"
    build(config, out, jobs=1)
    config.write_text(CONFIG.replace('frames = "4:"', 'frames = "5:"'), encoding="utf-8")
    result = build(config, out, jobs=1)
    rebuilt = sorted(outcome.name for outcome in result.outcomes if not outcome.cached)  # type: ignore[attr-defined]
    assert rebuilt == ["s1"]
    build_scene.write_scene(root / "raw" / "s2_clean.scene", frames=4, seed=9, dust_probability=0.0)
    result = build(config, out, jobs=1)
    assert sorted(outcome.name for outcome in result.outcomes if not outcome.cached) == ["s2"]  # type: ignore[attr-defined]
    manifest = (out / "manifest.json").read_bytes()
    scene = root / "raw" / "m1.scene"
    os.utime(scene, ns=(scene.stat().st_atime_ns, scene.stat().st_mtime_ns + 10**9))
    touched = build(config, out, jobs=1)
    assert all(outcome.cached for outcome in touched.outcomes)  # type: ignore[attr-defined]
    assert (out / "manifest.json").read_bytes() == manifest
    forced = build(config, out, jobs=1, force=True)
    assert not any(outcome.cached for outcome in forced.outcomes)  # type: ignore[attr-defined]


def test_manual_labels_survive_rebuilds_and_override(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    build(dataset, out, jobs=1)
    first = next(iter_frames(out, "s1"))
    pick = np.flatnonzero(first.points["label"] != LABEL_DUST)[:5]
    labels = pa.table(
        {
            "frame": np.zeros(len(pick), dtype=np.uint32),
            "ring": first.points["ring"][pick],
            "column": first.points["column"][pick],
            "echo": first.points["echo"][pick],
            "label": np.full(len(pick), LABEL_DUST, dtype=np.uint8),
        }
    )
    write_manual_labels(out, "s1", labels)
    result = build(dataset, out, jobs=1)
    assert [outcome.name for outcome in result.outcomes if not outcome.cached] == ["s1"]  # type: ignore[attr-defined]
    for _ in range(2):
        relabeled = next(iter_frames(out, "s1"))
        assert (relabeled.points["label"][pick] == LABEL_DUST).all()
        assert (relabeled.points["label_source"][pick] == SOURCE_MANUAL).all()
        assert np.count_nonzero(relabeled.points["label_source"] == SOURCE_MANUAL) == len(pick)
        manifest = json.loads((out / "manifest.json").read_text())
        assert next(entry for entry in manifest["recordings"] if entry["name"] == "s1")["manual"] == len(pick)
        build(dataset, out, jobs=1, force=True)
    assert (out / "labels" / "recording=s1" / "manual.parquet").is_file()


def test_failed_recording_is_reported_and_others_complete(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    build_scene.write_scene(tmp_path / "data" / "raw" / "s2.scene", frames=6, seed=2, fail_at=3)
    out = tmp_path / "out"
    result = build(config, out, jobs=1)
    assert not result.ok  # type: ignore[attr-defined]
    assert [outcome.name for outcome in result.failed] == ["s2"]  # type: ignore[attr-defined]
    assert "truncated at frame 3" in result.failed[0].error  # type: ignore[attr-defined]
    assert "failed: s2:" in result.describe()  # type: ignore[attr-defined]
    assert sorted(set(read_frames(out).column("recording").to_pylist())) == ["m1", "s1"]
    assert not (out / "points" / "recording=s2").exists()
    assert json.loads((out / "manifest.json").read_text())["failed"] == ["s2"]
    assert not list(out.rglob("*.tmp-*"))

    stopped = build(config, tmp_path / "fast", jobs=1, fail_fast=True)
    errors = {outcome.name: outcome.error for outcome in stopped.outcomes}  # type: ignore[attr-defined]
    assert errors["s1"] is None
    assert "truncated" in errors["s2"]
    assert "stopped at the first failure" in errors["m1"]


def test_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "dataset.toml"
    config.write_text(CONFIG.replace("raw/s1.scene", "raw/missing.pcap"), encoding="utf-8")
    with pytest.raises(SystemExit) as exited:
        main(["build", str(config), "--out", str(tmp_path / "out"), "--jobs", "1"])
    assert exited.value.code == 2  # no recording built (the CLI's opener reads no .scene files)
    captured = capsys.readouterr()
    assert "failed: s1:" in captured.out
    assert "missing.pcap: no such file or directory" in captured.out
    assert f"dustdata: error: {tmp_path / 'out'}: recording s1:" in captured.err
    assert "missing.pcap: no such file or directory" in captured.err
    config.write_text(CONFIG.replace('echoes = "merge"', 'echoes = "all"'), encoding="utf-8")
    with pytest.raises(SystemExit) as exited:
        main(["build", str(config), "--out", str(tmp_path / "out")])
    assert exited.value.code == 2
    assert f"{config}: defaults.echoes" in capsys.readouterr().err


def test_second_build_into_the_same_out_refuses(dataset: Path, tmp_path: Path) -> None:
    out = claim_folder(tmp_path / "out", "build")
    with (out / ".lock").open("a+") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(BuildError, match="another build is writing here"):
            build(dataset, out, jobs=1)
    assert not (out / "manifest.json").exists()


@pytest.mark.parametrize(("marker", "cached"), [(".state", []), (".state/s1.json", ["s1"])])
def test_killed_build_reruns_to_identical_bytes(tmp_path: Path, marker: str, cached: list[str]) -> None:
    config = make_dataset(tmp_path / "slow", delay_s=0.05)
    # the slow copy differs only in the delay; build an uninterrupted twin for comparison.
    twin = tmp_path / "twin"
    build(config, twin, jobs=1)
    out = tmp_path / "out"
    script = (
        f"import sys; sys.path.insert(0, {str(TESTS)!r}); import build_scene; "
        "from dustdata.build.pipeline import build_dataset; "
        f"build_dataset({str(config)!r}, {str(out)!r}, jobs=1, opener=build_scene.open_scene)"
    )
    process = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.monotonic() + 60
    while not (out / marker).exists():
        assert process.poll() is None, "build ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    time.sleep(0.15)  # into the (next) recording's frames
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not (out / "manifest.json").exists()
    result = build(config, out, jobs=1)
    assert result.ok  # type: ignore[attr-defined]
    assert [outcome.name for outcome in result.outcomes if outcome.cached] == cached  # type: ignore[attr-defined]
    assert tree_bytes(out) == tree_bytes(twin)


def test_source_options_go_to_bags_only(tmp_path: Path) -> None:
    text = CONFIG.replace('path = "raw/m1.scene"', 'path = "raw/m1.bag"\nodometry_topic = "/odom"\ndeskew = true')
    config = tmp_path / "dataset.toml"
    config.write_text(text, encoding="utf-8")
    recordings = {recording.name: recording for recording in load_config(config).recordings}
    m1 = recordings["m1"]
    assert source_options(m1, m1.source) == {"odometry_topic": "/odom", "deskew": True}
    assert source_options(recordings["s1"], recordings["s1"].source) == {}


def test_truth_must_have_the_key_columns(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    pq.write_table(pa.table({"frame": [0], "label": [1]}), tmp_path / "data" / "truth.parquet")
    result = build(config, tmp_path / "out", jobs=1)
    assert {outcome.name for outcome in result.failed} == {"s1", "s2", "m1"}  # type: ignore[attr-defined]
    assert "ground truth lacks columns" in result.failed[0].error  # type: ignore[attr-defined]


class FakeRay:
    """Stands in for the ``ray`` module: runs remote calls eagerly, records the calls made."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.initialized = False
        self.results: dict[int, object] = {}
        self.options: dict[str, object] = {}

    def is_initialized(self) -> bool:
        return self.initialized

    def init(self, address: str | None = None, **options: object) -> None:
        self.calls.append(f"init {address}")
        self.options = options
        self.initialized = True

    def shutdown(self) -> None:
        self.calls.append("shutdown")
        self.initialized = False

    def remote(self, function: object) -> object:
        if not inspect.isfunction(function):  # as Ray's decorator: a partial or a callable object is refused
            raise TypeError("The @ray.remote decorator must be applied to either a function or a class.")
        fake = self

        class Remote:
            def remote(self, *args: object) -> object:
                fake.calls.append("submit")
                ref = len(fake.results)
                fake.results[ref] = function(*args)
                return ref

        return Remote()

    def wait(self, pending: list[object], num_returns: int = 1) -> tuple[list[object], list[object]]:
        return pending[:num_returns], pending[num_returns:]

    def get(self, ref: int) -> object:
        return self.results[ref]

    def cancel(self, ref: object, *, force: bool = False) -> None:
        self.calls.append("cancel --force" if force else "cancel")


def test_ray_executor_gives_the_same_bytes(
    built: tuple[Path, object], dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    out = tmp_path / "ray"
    result = build(dataset, out, executor="ray", ray_address="ray://head:10001")
    assert result.ok  # type: ignore[attr-defined]
    assert fake.calls == ["init ray://head:10001", "submit", "submit", "submit", "shutdown"]
    assert tree_bytes(out) == tree_bytes(built[0])
    assert "_system_config" not in fake.options  # a cluster's settings are its own


def test_a_local_ray_instance_runs_its_workers_at_our_priority(
    dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fake = FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    assert build(dataset, tmp_path / "ray", executor="ray").ok  # type: ignore[attr-defined]
    assert fake.calls[0] == "init None"
    assert fake.options["_system_config"] == {"worker_niceness": 0}  # Ray's default, 15, starves them on a busy machine


def test_ray_missing_is_a_clear_error(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(BuildError, match=r"pip install 'dustdata\[ray\]'"):
        build(dataset, tmp_path / "out", executor="ray")


def test_prelabel_quality_on_the_simulator(tmp_path: Path) -> None:
    """The simulator's uchile-mini preset (scaled down): real PCAP and bag decoding, its ground truth."""
    from dustdata.simulate.writer import simulate

    simulate(tmp_path / "sim", seed=0, scale=0.3)
    result = build_dataset(tmp_path / "sim" / "dataset.toml", tmp_path / "out", jobs=2)
    assert result.ok, result.describe()
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    kinds = {entry["kind"] for entry in manifest["subsets"]}
    assert kinds == {"static", "moving"}
    for entry in manifest["subsets"]:
        truth = entry["truth"]
        floor = 0.9 if entry["kind"] == "static" else 0.85  # targets: 0.95 static, 0.90 moving
        assert truth["true_positive"] > 0, entry["name"]
        assert truth["precision"] >= floor, (entry["name"], truth)
        assert truth["recall"] >= floor, (entry["name"], truth)


def test_truth_counts_share_of_confounders_labeled_dust_and_of_changes() -> None:
    counts = TruthCounts()
    predicted = np.array([True, True, False, False, True, False])
    actual = np.array([True, False, True, False, False, False])
    counts.add(predicted, actual)
    assert counts.confounder_share is None
    assert "confounder_points" not in counts.to_json()  # manifests of truth without objects stay as they were
    counts.add(predicted, actual, np.array([False, True, False, True, True, True]))
    assert (counts.confounder_points, counts.confounder_as_dust) == (4, 2)
    assert counts.confounder_share == 0.5
    assert counts.change_share == 6 / 12  # two false positives and one false negative per frame
    assert counts.merged(TruthCounts()).confounder_points == 4
    assert counts.to_json()["confounder_share"] == 0.5


def test_refuses_to_take_over_a_foreign_store(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "store"
    (out / "points" / "recording=other").mkdir(parents=True)
    with pytest.raises(OutputError, match="not made by dustdata build"):
        build(dataset, out, jobs=1)
    assert (out / "points" / "recording=other").is_dir()
    assert sorted(path.name for path in out.iterdir()) == ["points"]


def test_static_reference_needs_organized_points(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")

    def unorganized(path: Path, *, meta: Path | None = None, **options: object) -> object:
        source = build_scene.open_scene(path, meta=meta)
        original = source.frames

        def frames(recording: str, *, keep_partial: bool = False) -> object:
            for frame in original(recording):
                unknown = np.full(frame.n_points, 0xFFFF, dtype=np.uint16)
                yield frame.with_points(ring=unknown, column=unknown)

        source.frames = frames  # type: ignore[method-assign]
        return source

    result = build_dataset(config, tmp_path / "out", jobs=1, opener=unorganized)  # type: ignore[arg-type]
    errors = {outcome.name: outcome.error for outcome in result.failed}
    assert set(errors) == {"s1", "s2"}
    assert 'prelabel.method = "map"' in errors["s1"]
    text = config.read_text().replace("split = [80, 10, 10]", 'split = [80, 10, 10]\nprelabel = { method = "map" }')
    config.write_text(text, encoding="utf-8")
    assert build_dataset(config, tmp_path / "out", jobs=1, opener=unorganized).ok  # type: ignore[arg-type]
