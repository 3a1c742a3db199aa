"""dustdata release and verify: a release of a small build, byte-identical twice, and tampering caught."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import tarfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dustdata.cli import main
from dustdata.dataset.labels import write_manual_labels
from dustdata.dataset.store import iter_frames
from dustdata.errors import DustdataError
from dustdata.frame import LABEL_DUST
from dustdata.views.release.assemble import ReleaseRequest, make_release
from dustdata.views.release.checksums import sums_text
from dustdata.views.release.contents import parse_contents
from dustdata.views.release.layout import ReleaseError
from dustdata.views.release.verify import verify_release

import split_builds

CITATION = "@article{dust2026,\n  title = {Dusty LiDAR},\n  year = {2026}\n}"


def _members(archive: Path) -> list[tarfile.TarInfo]:
    with pa.input_stream(str(archive), compression="zstd") as stream, tarfile.open(fileobj=stream, mode="r|") as tar:
        return list(tar)


def _tree(root: Path) -> dict[str, bytes]:
    return {path.relative_to(root).as_posix(): path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}


@pytest.fixture(scope="module")
def build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("release-build")
    config = split_builds.make_scenes(root)
    text = config.read_text().replace(
        'license = "CC-BY-4.0"\n', f'license = "CC-BY-4.0"\ncitation = """{CITATION}"""\n', 1
    )
    text = text.replace('name = "hall"\n', 'name = "hall"\ndescription = "a hall with a dust cloud"\n', 1)
    config.write_text(text)
    result = split_builds.build(config, root / "out")
    assert result.ok
    return root / "out"


@pytest.fixture(scope="module")
def release(build: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("release") / "r"
    make_release(build, out, ReleaseRequest("1.0.0", config=build.parent / "dataset.toml"))
    return out


@pytest.fixture
def copy(release: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy"
    shutil.copytree(release, target)
    return target


def test_release_layout(release: Path) -> None:
    names = {path.relative_to(release).as_posix() for path in release.rglob("*") if path.is_file()}
    for expected in ("README.md", "croissant.json", "provenance.json", "CHANGELOG.md", "SHA256SUMS"):
        assert expected in names
    assert any(name.startswith("data/test-") for name in names)
    assert {"splits/splits.json", "splits/hall/test.txt", "s3dis/hall.tar.zst", "s3dis/spare.tar.zst"} <= names
    assert not any(".dust-per-frame" in name or "export-state" in name for name in names)
    listed = {line.split("  ", 1)[1] for line in (release / "SHA256SUMS").read_text().splitlines()}
    assert listed == names - {"SHA256SUMS", ".dustdata"}
    for line in (release / "SHA256SUMS").read_text().splitlines():
        digest, path = line.split("  ", 1)
        assert hashlib.sha256((release / path).read_bytes()).hexdigest() == digest


def test_same_build_released_twice_is_byte_identical(build: Path, release: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    make_release(build, again, ReleaseRequest("1.0.0", config=build.parent / "dataset.toml"))
    assert _tree(again) == _tree(release)
    # and released again into the same folder: replaced, still the same bytes
    make_release(build, again, ReleaseRequest("1.0.0", config=build.parent / "dataset.toml"))
    assert _tree(again) == _tree(release)


def test_card_header_stats_citation(build: Path, release: Path) -> None:
    card = (release / "README.md").read_text()
    header = card.split("---\n")[1]
    assert "license: cc-by-4.0" in header
    for split in ("train", "validation", "test"):
        assert f"  - split: {split}\n    path: data/{split}-*" in header
    assert "size_categories:\n- n<1K" in header
    assert CITATION in card
    assert "a hall with a dust cloud" in card
    for section in ("Motivation", "Composition", "Collection", "Preprocessing and labeling", "Uses"):
        assert f"## {section}" in card or f"### {section}" in card
    assert "Glass and wet surfaces" in card
    counts = parse_contents(card)
    assert counts is not None
    rows = {}
    for path in sorted((release / "data").iterdir()):
        table = pq.read_table(path, columns=["subset", "n_points"]).to_pylist()
        split = path.name.split("-")[0]
        for row in table:
            clouds, points = rows.get((row["subset"], split), (0, 0))
            rows[row["subset"], split] = (clouds + 1, points + row["n_points"])
    assert {key: value[:2] for key, value in counts.items()} == rows


def test_the_pre_labelers_score_and_cue_stay_in_the_build(build: Path, release: Path) -> None:
    stored = {name for path in (build / "points").glob("recording=*/*.parquet") for name in pq.read_schema(path).names}
    assert {"prelabel_score", "prelabel_cue"} <= stored
    names = {name for path in (release / "data").iterdir() for name in pq.read_schema(path).names}
    assert {"label", "label_source"} <= names
    assert not names & {"prelabel_score", "prelabel_cue"}
    document = json.loads((release / "croissant.json").read_text())
    points = next(entry for entry in document["recordSet"] if entry["@id"] == "point_clouds")
    fields = {field["name"] for field in points["field"]}
    assert fields == names | {"split"}
    card = (release / "README.md").read_text()
    assert "0 none (unlabeled), 1 pre-label, 2 manual correction, 3 simulation ground truth" in card


def test_provenance_holds_config_inputs_manifest(build: Path, release: Path) -> None:
    document = json.loads((release / "provenance.json").read_text())
    assert document["version"] == "1.0.0"
    assert document["config"]["text"] == (build.parent / "dataset.toml").read_text()
    assert document["manifest"] == json.loads((build / "manifest.json").read_text())
    assert {entry["recording"] for entry in document["inputs"]} == {"h1", "h2", "h3", "h4", "h5", "h6", "s1"}
    assert document["labels_log"] == []
    assert "released" not in document


def test_archives_are_relative_sorted_fixed(release: Path) -> None:
    members = _members(release / "s3dis" / "hall.tar.zst")
    names = [member.name for member in members]
    assert names == sorted(names)
    assert names[0] == "Area_1"
    assert "meta/class_names.txt" in names
    assert all(not name.startswith("/") and ".." not in name.split("/") for name in names)
    assert {(member.mtime, member.uid, member.gid, member.uname) for member in members} == {(0, 0, 0, "")}
    assert (release / "s3dis" / "hall.tar.zst").read_bytes()[:4] == b"\x28\xb5\x2f\xfd"  # zstd frame
    listing = subprocess.run(
        ["tar", "--zstd", "-tf", str(release / "s3dis" / "hall.tar.zst")], capture_output=True, text=True, check=True
    )
    assert listing.stdout.splitlines() == [
        name + "/" if member.isdir() else name for name, member in zip(names, members, strict=True)
    ]


def test_verify_passes_and_cli(release: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert verify_release(release).ok
    with pytest.raises(SystemExit) as exit_info:
        main(["verify", str(release)])
    assert exit_info.value.code == 0
    assert "release verified" in capsys.readouterr().out


def _problems(root: Path) -> str:
    result = verify_release(root)
    assert not result.ok
    return "\n".join(result.problems)


def test_verify_reports_a_flipped_byte(copy: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = copy / "s3dis" / "hall.tar.zst"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    assert "s3dis/hall.tar.zst: sha256 differs" in _problems(copy)
    with pytest.raises(SystemExit) as exit_info:
        main(["verify", str(copy)])
    assert exit_info.value.code == 1
    captured = capsys.readouterr()
    assert "s3dis/hall.tar.zst" in captured.out
    assert "dustdata: error: 1 problem(s)" in captured.err


def test_verify_reports_a_removed_file(copy: Path) -> None:
    (copy / "splits" / "hall" / "val.txt").unlink()
    problems = _problems(copy)
    assert "splits/hall/val.txt: listed in SHA256SUMS but missing" in problems


def test_verify_reports_an_unlisted_file(copy: Path) -> None:
    (copy / "data" / "notes.txt").write_text("mine\n")
    assert "data/notes.txt: is not listed in SHA256SUMS" in _problems(copy)


def test_verify_refuses_a_symlink_out_of_the_tree(copy: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside.parquet"
    shutil.copyfile(next((copy / "data").glob("test-*")), outside)
    (copy / "data" / "extra.parquet").symlink_to(outside)
    (copy / "splits" / "hall" / "test.txt").unlink()
    (copy / "splits" / "hall" / "test.txt").symlink_to("/etc/hostname")
    (copy / "s3dis" / "elsewhere").symlink_to(tmp_path, target_is_directory=True)
    problems = _problems(copy)
    assert "s3dis/elsewhere: is a symbolic link" in problems
    assert "outside.parquet" not in problems  # the linked folder was not entered
    assert "data/extra.parquet: is a symbolic link" in problems
    assert "splits/hall/test.txt: is a symbolic link" in problems


@pytest.mark.parametrize("path", ["../outside.txt", "/etc/hostname", "data/../README.md", "./README.md"])
def test_verify_refuses_dotdot_and_absolute_paths(copy: Path, path: str) -> None:
    sums = copy / "SHA256SUMS"
    sums.write_text(sums.read_text() + f"{'0' * 64}  {path}\n")
    assert f"{path!r}" in _problems(copy)
    assert "refused" in _problems(copy)


def test_verify_reports_card_and_split_mismatches(copy: Path) -> None:
    card = copy / "README.md"
    text = card.read_text()
    line = next(line for line in text.splitlines() if line.startswith("| hall | test |"))
    card.write_text(text.replace(line, line.replace("| hall | test | ", "| hall | test | 9")))
    test_list = copy / "splits" / "hall" / "test.txt"
    moved = test_list.read_text().splitlines()[0]
    with (copy / "splits" / "hall" / "train.txt").open("a") as handle:
        handle.write(moved + "\n")
    # keep the digests right so that only the meanings are wrong
    (copy / "SHA256SUMS").write_text(sums_text(copy))
    problems = _problems(copy)
    assert "README.md: hall test: states" in problems
    assert f"{moved} is in both" in problems
    assert "data/train-*" in problems


def test_verify_reports_a_schema_change(copy: Path) -> None:
    path = next((copy / "data").glob("validation-*"))
    table = pq.read_table(path).drop_columns(["echo"])
    pq.write_table(table, path)
    (copy / "SHA256SUMS").write_text(sums_text(copy))
    assert f"data/{path.name}: schema differs" in _problems(copy)


def test_version_rule_and_changelog(build: Path, release: Path, tmp_path: Path) -> None:
    with pytest.raises(ReleaseError, match=r"does not move forward from 1\.0\.0"):
        make_release(build, tmp_path / "same", ReleaseRequest("1.0.0", previous=release))
    with pytest.raises(ReleaseError, match=r"not X\.Y\.Z"):
        make_release(build, tmp_path / "bad", ReleaseRequest("1.0"))
    patch = tmp_path / "patch"
    make_release(build, patch, ReleaseRequest("1.0.1", previous=release))
    assert "No frames added or removed, no labels changed." in (patch / "CHANGELOG.md").read_text()
    assert not (tmp_path / "same").exists()


def test_labels_changed_needs_a_minor_version(build: Path, release: Path, tmp_path: Path) -> None:
    relabeled = tmp_path / "build"
    shutil.copytree(build, relabeled)
    config = relabeled.parent / "dataset.toml"
    shutil.copyfile(build.parent / "dataset.toml", config)
    shutil.copytree(build.parent / "raw", relabeled.parent / "raw")
    recording, _, source = (build / "splits" / "hall" / "test.txt").read_text().splitlines()[0].partition("/")
    frame = next(
        frame for frame in iter_frames(relabeled, recording) if int(frame.attrs["source_frame"]) == int(source)
    )
    keys = pa.table(
        {
            "source_frame": pa.array(np.full(3, int(source)), pa.uint32()),
            "ring": pa.array(frame.points["ring"][:3]),
            "column": pa.array(frame.points["column"][:3]),
            "echo": pa.array(frame.points["echo"][:3]),
            "label": pa.array(np.where(frame.points["label"][:3] == LABEL_DUST, 0, LABEL_DUST).astype(np.uint8)),
        }
    )
    write_manual_labels(relabeled, recording, keys)
    assert split_builds.build(config, relabeled).ok
    with pytest.raises(ReleaseError, match=r"labels changed since 1\.0\.0: the version must be 1\.1\.0"):
        make_release(relabeled, tmp_path / "r", ReleaseRequest("1.0.1", previous=release))
    make_release(relabeled, tmp_path / "r", ReleaseRequest("1.1.0", previous=release))
    changelog = (tmp_path / "r" / "CHANGELOG.md").read_text()
    assert "| hall | test | 0 | 0 | 1 |" in changelog


def test_release_refuses_a_config_of_another_build(build: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.toml"
    other.write_text((build.parent / "dataset.toml").read_text() + "\n# changed\n")
    with pytest.raises(ReleaseError, match="is not the config this build was made from"):
        make_release(build, tmp_path / "r", ReleaseRequest("1.0.0", config=other))


def test_release_cli_refuses_a_foreign_folder(build: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("mine")
    with pytest.raises(SystemExit) as exit_info:
        main(["release", str(build), "--version", "1.0.0", "--out", str(out)])
    assert exit_info.value.code == 2
    assert "dustdata: error:" in capsys.readouterr().err
    assert (out / "thesis.tex").read_text() == "mine"


def test_preview_holds_n_frames_per_subset(build: Path, tmp_path: Path) -> None:
    out = tmp_path / "with-preview"
    make_release(build, out, ReleaseRequest("1.0.0", preview=3))
    table = pq.read_table(out / "preview" / "frames.parquet")
    assert table.column("subset").to_pylist() == ["hall"] * 3 + ["spare"] * 3
    assert table.column("recording").to_pylist() == ["h1"] * 3 + ["s1"] * 3
    first = next(iter_frames(build, "h1"))
    assert np.array_equal(np.asarray(table.column("x")[0].as_py(), np.float32), first.points["x"])
    assert (out / "preview" / "qa.rrd").read_bytes()[:3] == b"RRF"
    listed = (out / "SHA256SUMS").read_text()
    assert "  preview/frames.parquet\n" in listed
    assert "  preview/qa.rrd\n" in listed
    assert verify_release(out).ok


def test_source_date_epoch_is_the_only_date(
    build: Path, release: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1767225600")  # 2026-01-01
    dated = tmp_path / "dated"
    make_release(build, dated, ReleaseRequest("1.0.0", config=build.parent / "dataset.toml"))
    assert json.loads((dated / "provenance.json").read_text())["released"] == "2026-01-01"
    assert json.loads((dated / "croissant.json").read_text())["datePublished"] == "2026-01-01"
    assert {member.mtime for member in _members(dated / "s3dis" / "spare.tar.zst")} == {1767225600}
    changed = {name for name, data in _tree(dated).items() if _tree(release).get(name) != data}
    assert changed == {"provenance.json", "croissant.json", "s3dis/hall.tar.zst", "s3dis/spare.tar.zst", "SHA256SUMS"}


def test_release_of_a_build_without_splits_is_refused(tmp_path: Path) -> None:
    config = split_builds.make_scenes(tmp_path)
    config.write_text(config.read_text().replace("split = [60, 20, 20]\n", ""))
    assert split_builds.build(config, tmp_path / "out").ok
    with pytest.raises(DustdataError, match="no point cloud is in a split"):
        make_release(tmp_path / "out", tmp_path / "r", ReleaseRequest("1.0.0"))
    assert not (tmp_path / "r").exists()


def test_verify_of_no_folder_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["verify", str(tmp_path / "missing")])
    assert exit_info.value.code == 2
    assert "is not a release folder" in capsys.readouterr().err


def test_verify_without_sha256sums(copy: Path) -> None:
    (copy / "SHA256SUMS").unlink()
    assert "SHA256SUMS: cannot read" in _problems(copy)


def test_verify_reports_croissant_digests_and_paths(copy: Path) -> None:
    path = copy / "croissant.json"
    document = json.loads(path.read_text())
    objects = [entry for entry in document["distribution"] if entry["@type"] == "cr:FileObject"]
    objects[0]["sha256"] = "0" * 64
    objects[1]["contentUrl"] = "../../etc/hostname"
    path.write_text(json.dumps(document))
    (copy / "SHA256SUMS").write_text(sums_text(copy))
    problems = _problems(copy)
    assert f"croissant.json: {objects[0]['contentUrl']}: its sha256 differs" in problems
    assert "'../../etc/hostname' holds '..'" in problems


def test_an_interrupted_release_leaves_the_previous_one(
    build: Path, release: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "r"
    shutil.copytree(release, out)
    before = _tree(out)

    def broken(*_: object) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("dustdata.views.release.assemble.write_archives", broken)
    with pytest.raises(OSError, match="No space left"):
        make_release(build, out, ReleaseRequest("1.0.0", config=build.parent / "dataset.toml"))
    assert _tree(out) == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["r"]
    monkeypatch.undo()
    make_release(build, out, ReleaseRequest("1.0.0", config=build.parent / "dataset.toml"))
    assert _tree(out) == before
