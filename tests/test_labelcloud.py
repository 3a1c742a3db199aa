"""labelCloud projects through the CLI: export, import, propagate, the label log, stable keys, bad input.

The round trip through labelCloud's own code is in test_labelcloud_consumer.py; here the
annotator's edits are made by writing the segmentation files directly.
"""

from __future__ import annotations

import configparser
import hashlib
import json
import shutil
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from test_build import CONFIG, build, make_dataset

from dustdata.dataset.label_keys import FRAME_KEYED_DIR
from dustdata.dataset.labels import label_files, write_manual_labels
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_MANUAL, Frame, make_points
from dustdata.steps.prelabel import Cue
from dustdata.views.labelcloud.clouds import cloud_array, exported_mask

from labelcloud_util import (
    copy_build,
    manifest,
    ok,
    one_error_line,
    point_labels,
    run,
    segmentation,
    store_frames,
    tree,
)

if TYPE_CHECKING:
    from pathlib import Path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("dataset"))


@pytest.fixture(scope="module")
def built(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("built") / "out"
    build(dataset, out, jobs=1)
    return out


@pytest.fixture
def fresh(built: Path, tmp_path: Path) -> Path:
    """A copy of the built dataset that a test may change."""
    return copy_build(built, tmp_path / "build")


def export(build_dir: Path, project: Path, capsys: pytest.CaptureFixture[str], *options: str) -> str:
    return ok(["labelcloud", "export", str(build_dir), "--out", str(project), *options], capsys)


def flip(project: Path, stem: str, every: int) -> np.ndarray:
    """Change every ``every``-th point's class, as an annotator would; return the indices."""
    classes = segmentation(project, stem)
    changed = np.arange(0, len(classes), every)
    classes[changed] = 1 - classes[changed]
    classes.tofile(project / "segmentation" / f"{stem}.bin")
    return changed


# --------------------------------------------------------------------------- export


def test_export_writes_a_project_labelcloud_opens(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    project = tmp_path / "project"
    stdout = export(fresh, project, capsys, "--recording", "s1", "--frames", "1:3")
    assert "2 frames" in stdout
    config = configparser.ConfigParser()
    config.read(project / "config.ini")
    assert config.sections() == ["FILE", "POINTCLOUD", "LABEL", "USER_INTERFACE"]
    files = config["FILE"]
    assert set(files) == {
        "pointcloud_folder",
        "label_folder",
        "class_definitions",
        "calib_folder",
        "segmentation_folder",
        "image_folder",
    }
    clouds, labels = files["pointcloud_folder"].rstrip("/"), files["segmentation_folder"].rstrip("/")
    assert not labels.startswith(clouds)  # labelCloud scans the cloud folder recursively
    assert (project / files["class_definitions"]).is_file()
    classes = json.loads((project / "_classes.json").read_text())
    assert [(c["name"], c["id"]) for c in classes["classes"]] == [("nondust", 0), ("dust", 1)]
    assert (classes["default"], classes["type"], classes["format"]) == (0, "semantic_segmentation", "binary")

    document = manifest(project)
    stored = store_frames(fresh, "s1")
    assert [(f["recording"], f["frame"], f["source_frame"]) for f in document["frames"]] == [("s1", 1, 5), ("s1", 2, 6)]
    for entry in document["frames"]:
        frame = stored[entry["source_frame"]]
        cloud = np.fromfile(project / entry["files"]["cloud"]["path"], dtype=np.float32).reshape(-1, 4)
        assert cloud.shape == (frame.n_points, 4) == (entry["points"], 4)
        np.testing.assert_array_equal(cloud[:, 0], frame.points["x"])
        np.testing.assert_array_equal(cloud[:, 3], frame.points["intensity"])
        seg = segmentation(project, entry["stem"])
        np.testing.assert_array_equal(seg, frame.points["label"].astype(np.int8))  # nothing unlabeled here
        sidecar = pq.read_table(project / entry["files"]["sidecar"]["path"])
        assert sidecar.column("recording").to_pylist() == ["s1"] * frame.n_points
        assert set(sidecar.column("source_frame").to_pylist()) == {entry["source_frame"]}
        for name in ("ring", "column", "echo", "label", "label_source"):
            np.testing.assert_array_equal(sidecar.column(name).to_numpy(), frame.points[name])
        for item in entry["files"].values():
            assert hashlib.sha256((project / item["path"]).read_bytes()).hexdigest() == item["sha256"]
    built = {entry["name"]: entry for entry in json.loads((fresh / "manifest.json").read_text())["recordings"]}
    assert document["build"]["recordings"] == {"s1": built["s1"]["fingerprint"]}


def test_unlabeled_points_start_with_the_class_their_score_leans_to(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    frame = store_frames(fresh, "s1")[4]
    score = frame.points["prelabel_score"]
    pick = np.concatenate([np.flatnonzero(score > 0.5)[:5], np.flatnonzero(score <= 0.5)[:5]])
    rows = {
        "source_frame": np.full(len(pick), 4, dtype=np.uint32),
        "ring": frame.points["ring"][pick],
        "column": frame.points["column"][pick],
        "echo": frame.points["echo"][pick],
        "label": np.full(len(pick), LABEL_UNLABELED, dtype=np.uint8),
    }
    write_manual_labels(fresh, "s1", pa.table(rows))
    project = tmp_path / "project"
    export(fresh, project, capsys, "--recording", "s1", "--frames", "0")  # labels overlaid before a rebuild
    seg = segmentation(project, "s1-0000004")
    assert (seg[pick[:5]] == LABEL_DUST).all()
    assert (seg[pick[5:]] == LABEL_NONDUST).all()
    sidecar = pq.read_table(project / "sidecars" / "s1-0000004.parquet")
    assert (sidecar.column("label").to_numpy()[pick] == LABEL_UNLABELED).all()
    assert (sidecar.column("label_source").to_numpy()[pick] == SOURCE_MANUAL).all()


def test_points_labelcloud_would_drop_are_not_exported() -> None:
    points = make_points(4, x=[1.0, np.nan, 2.0, 3.0], y=[0.0, 0.0, np.inf, 1.0], z=[0.0] * 4, intensity=[5.0] * 4)
    frame = Frame("r", 0, 0, 0, 1, points)
    kept = frame.select(exported_mask(frame))
    assert kept.n_points == 2
    assert cloud_array(kept).tolist() == [[1.0, 0.0, 0.0, 5.0], [3.0, 1.0, 0.0, 5.0]]


def test_review_exports_the_frames_most_likely_wrong(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    project = tmp_path / "project"
    stdout = export(fresh, project, capsys, "--recording", "s1", "--recording", "s2", "--review", "3")
    expected = []
    for recording in ("s1", "s2"):
        for source, frame in store_frames(fresh, recording).items():
            score = frame.points["prelabel_score"].astype(np.float64)
            label = frame.points["label"]
            wrong = np.where(label == LABEL_DUST, 1 - score, score)
            wrong = np.where(label == LABEL_UNLABELED, np.minimum(score, 1 - score), wrong)
            # unseen pixels' score is the configured unseen_score, not a measurement: a coin flip
            wrong = np.where(frame.points["prelabel_cue"] == Cue.UNSEEN, 0.5, wrong).sum()
            expected.append((-round(float(wrong), 3), recording, source))
    expected.sort()
    review = manifest(project)["review"]
    assert [(entry["recording"], entry["source_frame"]) for entry in review] == [(r, s) for _, r, s in expected[:3]]
    assert [entry["expected_wrong"] for entry in review] == pytest.approx([-w for w, _, _ in expected[:3]], abs=2e-3)
    assert all(sum(entry["by_cue"].values()) == pytest.approx(entry["expected_wrong"], abs=1e-2) for entry in review)
    assert [entry["rank"] for entry in review] == [1, 2, 3]
    exported = {(entry["recording"], entry["source_frame"]) for entry in manifest(project)["frames"]}
    assert exported == {(r, s) for _, r, s in expected[:3]}
    assert review[0]["stem"] in stdout


def test_export_bytes_are_reproducible(
    fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    first, second = tmp_path / "a", tmp_path / "b"
    export(fresh, first, capsys, "--recording", "s2", "--format", "pcd")
    export(fresh, second, capsys, "--recording", "s2", "--format", "pcd")
    assert tree(first) == tree(second)
    assert manifest(first)["exported_at"] == "2023-11-14T22:13:20Z"
    assert sorted(path.suffix for path in (first / "pointclouds").iterdir()) == [".pcd"] * 6


# --------------------------------------------------------------------------- import


def test_import_writes_exactly_the_changes_and_a_rebuild_keeps_them(
    dataset: Path, fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    project = tmp_path / "project"
    export(fresh, project, capsys, "--recording", "s1", "--frames", "0:2")
    before = point_labels(fresh, "s1")
    changed = {stem: flip(project, stem, 50) for stem in ("s1-0000004", "s1-0000005")}
    exported = {entry["stem"]: entry for entry in manifest(project)["frames"]}

    stdout = ok(["labelcloud", "import", str(fresh), str(project), "--dry-run"], capsys)
    assert "dry run: nothing written" in stdout
    assert not (fresh / "labels").exists()
    for stem, indices in changed.items():
        sidecar = pq.read_table(project / "sidecars" / f"{stem}.parquet")
        was = sidecar.column("class").to_numpy()[indices]
        line = next(line for line in stdout.splitlines() if line.startswith(f"{stem}:"))
        assert f"{int((was == 1).sum())} dust -> nondust, {int((was == 0).sum())} nondust -> dust" in line
    assert "pre-label precision" in stdout

    stdout = ok(["labelcloud", "import", str(fresh), str(project), "--annotator", "ana"], capsys)
    assert "wrote manual label set" in stdout
    files = label_files(fresh, "s1")
    assert len(files) == 1
    again = ok(["labelcloud", "import", str(fresh), str(project)], capsys)
    assert "already in the manual-label layer: nothing written" in again
    assert label_files(fresh, "s1") == files

    build(dataset, fresh, jobs=1)
    after = point_labels(fresh, "s1")
    assert after.keys() == before.keys()
    flipped = set()
    for stem, indices in changed.items():
        sidecar = pq.read_table(project / "sidecars" / f"{stem}.parquet").to_pydict()
        source = exported[stem]["source_frame"]
        for index in indices.tolist():
            flipped.add((source, sidecar["ring"][index], sidecar["column"][index], sidecar["echo"][index]))
    exported_keys = {key for key in after if key[0] in {4, 5}}
    for key, (label, origin) in after.items():
        if key in flipped:
            assert (label, origin) == (1 - before[key][0], SOURCE_MANUAL)
        elif key in exported_keys:
            assert (label, origin) == (before[key][0], SOURCE_MANUAL)
        else:
            assert (label, origin) == before[key]

    second = tmp_path / "second"
    export(fresh, second, capsys, "--recording", "s1", "--frames", "0:2")
    for stem in changed:
        np.testing.assert_array_equal(segmentation(second, stem), segmentation(project, stem))


def test_labels_log_and_revert(dataset: Path, fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    project = tmp_path / "project"
    export(fresh, project, capsys, "--recording", "s2", "--frames", "0")
    before = point_labels(fresh, "s2")
    flip(project, "s2-0000000", 7)
    ok(["labelcloud", "import", str(fresh), str(project), "--annotator", "ana"], capsys)
    build(dataset, fresh, jobs=1)
    assert point_labels(fresh, "s2") != before
    log = ok(["labels", "log", str(fresh)], capsys).splitlines()
    assert log[0].split() == ["ID", "KIND", "TIME", "ANNOTATOR", "POINTS", "RECORDINGS", "FROM"]
    entry = log[1].split()
    set_id = entry[0]
    assert entry[1:2] + entry[3:] == [
        "labelcloud-import",
        "ana",
        str(len(segmentation(project, "s2-0000000"))),
        "s2",
        "project",
    ]

    code, _, stderr = run(["labels", "revert", str(fresh), "nope"], capsys)
    assert code == 2
    assert "no manual label set 'nope'" in one_error_line(stderr)
    stdout = ok(["labels", "revert", str(fresh), set_id], capsys)
    assert f"reverted labelcloud-import {set_id}" in stdout
    assert label_files(fresh, "s2") == []
    assert len(list((fresh / "labels" / "reverted").rglob("*.parquet"))) == 1  # moved, not deleted
    assert "(reverted)" in ok(["labels", "log", str(fresh)], capsys)
    code, _, stderr = run(
        ["labelcloud", "export", str(fresh), "--out", str(tmp_path / "p2"), "--recording", "s2"], capsys
    )
    assert code == 2
    assert "which is gone (reverted?); run dustdata build" in one_error_line(stderr)
    build(dataset, fresh, jobs=1)
    assert point_labels(fresh, "s2") == before


def test_export_keeps_unimported_edits(fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    project = tmp_path / "project"
    export(fresh, project, capsys, "--recording", "s2", "--frames", "0:2")
    (project / "boxes").mkdir()
    (project / "boxes" / "s2-0000000.json").write_text("{}")
    flip(project, "s2-0000001", 3)
    edited = tree(project)
    code, _, stderr = run(["labelcloud", "export", str(fresh), "--out", str(project), "--recording", "s2"], capsys)
    assert code == 2
    assert one_error_line(stderr).endswith(
        f"{project}/segmentation/s2-0000001.bin: holds edits not imported into {fresh}; run dustdata labelcloud "
        f"import {fresh} {project} first, or export to another folder (nothing was changed)"
    )
    assert tree(project) == edited
    ok(["labelcloud", "import", str(fresh), str(project)], capsys)
    export(fresh, project, capsys, "--recording", "s2")
    assert len(manifest(project)["frames"]) == 6
    assert (project / "boxes" / "s2-0000000.json").read_text() == "{}"  # labelCloud's box labels carried over
    np.testing.assert_array_equal(
        segmentation(project, "s2-0000001"), np.frombuffer(edited["segmentation/s2-0000001.bin"], np.int8)
    )


def test_export_refuses_a_foreign_folder(fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    code, _, stderr = run(["labelcloud", "export", str(fresh), "--out", str(folder)], capsys)
    assert code == 2
    assert "not empty" in one_error_line(stderr)
    assert sorted(path.name for path in folder.iterdir()) == ["notes.txt"]


# --------------------------------------------------------------------------- bad input, nothing written


def _foreign(project: Path, build_dir: Path) -> Path:
    path = project / "segmentation" / "other-0000001.bin"
    path.write_bytes(b"\0" * 10)
    return path


def _short(project: Path, build_dir: Path) -> Path:
    path = project / "segmentation" / "s2-0000001.bin"
    path.write_bytes(path.read_bytes()[:-1])
    return path


def _unknown_id(project: Path, build_dir: Path) -> Path:
    path = project / "segmentation" / "s2-0000001.bin"
    classes = np.fromfile(path, dtype=np.int8)
    classes[[3, 9]] = 5
    classes.tofile(path)
    return path


def _edited_cloud(project: Path, build_dir: Path) -> Path:
    path = project / "pointclouds" / "s2-0000000.bin"
    cloud = np.fromfile(path, dtype=np.float32)
    cloud[0] += 1.0
    cloud.tofile(path)
    return path


def _edited_sidecar(project: Path, build_dir: Path) -> Path:
    path = project / "sidecars" / "s2-0000000.parquet"
    path.write_bytes(path.read_bytes() + b"\0")
    return path


def _classes_renamed(project: Path, build_dir: Path) -> Path:
    path = project / "_classes.json"
    document = json.loads(path.read_text())
    document["classes"][1]["name"] = "rock"
    path.write_text(json.dumps(document))
    return path


def _not_a_project(project: Path, build_dir: Path) -> Path:
    (project / "manifest.json").unlink()
    return project


def _another_build(project: Path, build_dir: Path) -> Path:
    # the same recording name, other points: as if rebuilt with other settings
    part = build_dir / "points" / "recording=s2" / "part-00000.parquet"
    table = pq.read_table(part)
    x = table.column("x").to_numpy().copy()
    x[0] += 0.5
    pq.write_table(table.set_column(table.schema.get_field_index("x"), "x", pa.array(x)), part)
    return build_dir


BAD = {
    "foreign file": (_foreign, "not a file this project exported"),
    "wrong length": (_short, "labels but"),
    "unknown id": (_unknown_id, "point 3 has class id 5, not one of 0 (nondust), 1 (dust) (2 such points)"),
    "edited point cloud": (_edited_cloud, "the point cloud was changed since export"),
    "edited sidecar": (_edited_sidecar, "the sidecar was changed since export"),
    "classes renamed": (_classes_renamed, "class id 1 is 'rock', not 'dust'"),
    "not a project": (_not_a_project, "not a dustdata labelCloud project (no manifest.json)"),
    "another build": (_another_build, "source frame 0 holds other points than were exported to s2-0000000"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_projects_fail_with_one_line_and_write_nothing(
    case: str, fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    project = tmp_path / "project"
    export(fresh, project, capsys, "--recording", "s2", "--frames", "0:2")
    flip(project, "s2-0000000", 5)
    spoil, expected = BAD[case]
    named = spoil(project, fresh)
    before = tree(fresh)
    code, stdout, stderr = run(["labelcloud", "import", str(fresh), str(project)], capsys)
    assert code == 2, stdout
    line = one_error_line(stderr)
    assert line.startswith(f"dustdata: error: {named}")
    assert expected in line
    assert tree(fresh) == before
    assert not (fresh / "labels").exists()


def test_import_after_a_slice_change_that_drops_an_exported_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    build(config, out, jobs=1)
    project = tmp_path / "project"
    export(out, project, capsys, "--recording", "s1", "--frames", "0:2")
    flip(project, "s1-0000004", 9)
    config.write_text(CONFIG.replace('frames = "4:"', 'frames = "5:"'), encoding="utf-8")
    build(config, out, jobs=1)
    code, _, stderr = run(["labelcloud", "import", str(out), str(project)], capsys)
    assert code == 2
    assert "recording s1 has no source frame 4 (exported as s1-0000004)" in one_error_line(stderr)
    assert not (out / "labels").exists()


# --------------------------------------------------------------------------- stable keys


def test_a_frames_slice_change_keeps_every_manual_label_on_its_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    build(config, out, jobs=1)
    project = tmp_path / "project"
    export(out, project, capsys, "--recording", "s1", "--frames", "1:3")
    flip(project, "s1-0000005", 11)
    flip(project, "s1-0000006", 13)
    ok(["labelcloud", "import", str(out), str(project)], capsys)
    build(config, out, jobs=1)
    labeled = {key: value for key, value in point_labels(out, "s1").items() if value[1] == SOURCE_MANUAL}
    assert {key[0] for key in labeled} == {5, 6}
    for text in ('frames = "5:"', 'frames = "6:"', 'frames = "::1"'):
        config.write_text(CONFIG.replace('frames = "4:"', text), encoding="utf-8")
        build(config, out, jobs=1)
        now = point_labels(out, "s1")
        assert {key: now[key] for key in labeled if key in now} == {
            key: value for key, value in labeled.items() if key[0] >= int(text.split('"')[1].split(":")[0] or 0)
        }
        assert sum(1 for value in now.values() if value[1] == SOURCE_MANUAL) == sum(1 for key in labeled if key in now)
    assert all(key in now for key in labeled)  # the last slice keeps every frame


def test_frame_keyed_label_files_are_converted_once(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    build(config, out, jobs=1)
    frame = store_frames(out, "s1")[6]  # dataset frame 2 of the slice "4:"
    pick = np.arange(0, frame.n_points, 17)
    old = {
        "frame": np.full(len(pick), 2, dtype=np.uint32),
        "ring": frame.points["ring"][pick],
        "column": frame.points["column"][pick],
        "echo": frame.points["echo"][pick],
        "label": np.where(frame.points["label"][pick] == LABEL_DUST, LABEL_NONDUST, LABEL_DUST).astype(np.uint8),
    }
    path = out / "labels" / "recording=s1" / "legacy.parquet"
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table(old), path)
    original = path.read_bytes()
    config.write_text(CONFIG.replace('frames = "4:"', 'frames = "5:"'), encoding="utf-8")
    build(config, out, jobs=1)  # the slice changes in the same build that converts
    converted = pq.read_table(path)
    assert converted.column_names == ["source_frame", "ring", "column", "echo", "label"]
    assert set(converted.column("source_frame").to_pylist()) == {6}
    assert (path.parent / FRAME_KEYED_DIR / "legacy.parquet").read_bytes() == original
    labels = point_labels(out, "s1")
    for ring, column, echo, label in zip(old["ring"], old["column"], old["echo"], old["label"], strict=True):
        assert labels[(6, int(ring), int(column), int(echo))] == (int(label), SOURCE_MANUAL)
    build(config, out, jobs=1)
    assert pq.read_table(path).equals(converted)


# --------------------------------------------------------------------------- propagate


def test_propagate_applies_a_static_correction_to_the_other_frames(
    dataset: Path, fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    project = tmp_path / "project"
    export(fresh, project, capsys, "--recording", "s2", "--frames", "2")
    sidecar = pq.read_table(project / "sidecars" / "s2-0000002.parquet").to_pydict()
    classes = segmentation(project, "s2-0000002")
    pillar = np.flatnonzero(classes == LABEL_NONDUST)[:40]  # a "standing confounder": claim these are dust
    classes[pillar] = LABEL_DUST
    classes.tofile(project / "segmentation" / "s2-0000002.bin")
    ok(["labelcloud", "import", str(fresh), str(project)], capsys)
    stored = store_frames(fresh, "s2")
    reference = stored[2]
    corrected = {
        (sidecar["ring"][i], sidecar["column"][i], sidecar["echo"][i]): int(reference.points["range_mm"][i])
        for i in pillar.tolist()
    }
    expected: dict[int, int] = {}
    for source, frame in stored.items():
        if source == 2:
            continue
        count = 0
        for ring, column, echo, range_mm, label in zip(
            frame.points["ring"].tolist(),
            frame.points["column"].tolist(),
            frame.points["echo"].tolist(),
            frame.points["range_mm"].tolist(),
            frame.points["label"].tolist(),
            strict=True,
        ):
            target = corrected.get((ring, column, echo))
            if target is not None and abs(range_mm - target) <= 4 and label != LABEL_DUST:
                count += 1
        expected[source] = count
    # the surface is seen again in the other frames; range noise (5 mm) puts some returns outside 4 mm
    assert 40 < sum(expected.values()) < 40 * (len(stored) - 1)
    stdout = ok(["labelcloud", "propagate", str(fresh), "--recording", "s2", "--tolerance-m", "0.004"], capsys)
    for source, count in expected.items():
        if count:
            assert f"s2 frame {source} (source frame {source}): {count} points changed" in stdout
    assert f"{sum(expected.values())} points changed" in stdout
    again = ok(["labelcloud", "propagate", str(fresh), "--recording", "s2", "--tolerance-m", "0.004"], capsys)
    assert "nothing to propagate: nothing written" in again
    build(dataset, fresh, jobs=1)
    labels = point_labels(fresh, "s2")
    assert sum(1 for key, value in labels.items() if key[0] != 2 and value == (LABEL_DUST, SOURCE_MANUAL)) == sum(
        expected.values()
    )
    assert "nothing to propagate" in ok(
        ["labelcloud", "propagate", str(fresh), "--recording", "s2", "--tolerance-m", "0.004"], capsys
    )
    kinds = [line.split()[1] for line in ok(["labels", "log", str(fresh)], capsys).splitlines()[1:]]
    assert kinds == ["labelcloud-import", "propagate"]


def test_propagate_only_for_static_recordings(fresh: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, stderr = run(["labelcloud", "propagate", str(fresh), "--recording", "m1"], capsys)
    assert code == 2
    assert "recording m1 is moving: propagation needs a static sensor" in one_error_line(stderr)
    code, _, stderr = run(["labelcloud", "propagate", str(fresh), "--recording", "zz"], capsys)
    assert code == 2
    assert "has no recording 'zz'" in one_error_line(stderr)


def test_export_bad_requests(fresh: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "p"
    for argv, expected in (
        (["--recording", "nope"], "has no recording 'nope'"),
        (["--frames", "x:y"], "--frames x:y: 'x:y' is not python slice syntax"),
        (["--review", "0"], "--review 0: give a number of frames, at least 1"),
        (["--recording", "s1", "--frames", "40:"], "the selection picks no frames"),
    ):
        code, _, stderr = run(["labelcloud", "export", str(fresh), "--out", str(out), *argv], capsys)
        assert code == 2
        assert expected in one_error_line(stderr)
        assert not out.exists()
    code, _, stderr = run(["labelcloud", "export", str(tmp_path / "nobuild"), "--out", str(out)], capsys)
    assert code == 2
    assert "not a dustdata build (no manifest.json)" in one_error_line(stderr)
    shutil.rmtree(tmp_path / "nobuild", ignore_errors=True)
