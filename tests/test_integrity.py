"""A build notices corruption: `dustdata check` names damaged files, `dustdata build` rebuilds them."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import dustdata.dataset.integrity as integrity
from dustdata.build.state import STORE_RECORD, read_state, state_path
from dustdata.cli import main
from dustdata.dataset.integrity import FileRecord
from dustdata.dataset.store import FRAMES_FILE

from conftest import OUSTER_DATA, OUSTER_STEMS

RECORDINGS = {"os0-32": OUSTER_STEMS[0], "os0-128": OUSTER_STEMS[1], "os1-32": OUSTER_STEMS[2]}
CONFIG = """
[dataset]
name = "captures"
version = "1.0.0"

[[subsets]]
name = "lab"
kind = "static"
""" + "".join(
    f'\n[[recordings]]\nsubset = "lab"\nname = "{name}"\npath = "{OUSTER_DATA / stem}.pcap"\n'
    'reference = { frames = "0:1" }\n'
    for name, stem in RECORDINGS.items()
)


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        path.relative_to(root).as_posix(): path.read_bytes()
        for path in sorted(root.rglob("*"))
        if path.is_file() and path.name != ".lock"
    }


def part(out: Path, name: str) -> Path:
    return out / "points" / f"recording={name}" / "part-00000.parquet"


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("config") / "dataset.toml"
    path.write_text(CONFIG, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def clean(config: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "out"
    with pytest.raises(SystemExit) as exit_info:
        main(["build", str(config), "--out", str(out), "--jobs", "1"])
    assert exit_info.value.code == 0
    return out


@pytest.fixture
def out(clean: Path, config: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    """A copy of the clean build, brought up to date in place (its states dated after its files)."""
    copy = tmp_path / "out"
    shutil.copytree(clean, copy)
    code, stdout, _ = run(["build", str(config), "--out", str(copy), "--jobs", "1"], capsys)
    assert code == 0
    assert "0 recordings built, 3 up to date" in stdout
    return copy


def flip(path: Path, offset: int, count: int = 64) -> None:
    """Invert ``count`` bytes at ``offset``; size and modification time stay as they were."""
    status = path.stat()
    with path.open("r+b") as handle:
        handle.seek(offset)
        original = handle.read(count)
        handle.seek(offset)
        handle.write(bytes(byte ^ 0xFF for byte in original))
    os.utime(path, ns=(status.st_atime_ns, status.st_mtime_ns))
    assert path.stat().st_size == status.st_size
    assert path.stat().st_mtime_ns == status.st_mtime_ns


def test_clean_build_checks_ok(clean: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, stderr = run(["check", str(clean)], capsys)
    assert code == 0, stdout
    assert len(stdout.strip().splitlines()) == 1  # only the totals line
    assert "5 files" in stdout  # three part files, frames.parquet, manifest.json
    assert stdout.rstrip().endswith(": OK")
    assert stderr == ""
    schemas = [pq.read_schema(part(clean, name)).names for name in RECORDINGS]
    assert all("prelabel_cue" in names and "prelabel_score" in names for names in schemas)  # optional columns


def test_state_records_each_file_as_written(clean: Path) -> None:
    for name in RECORDINGS:
        state = read_state(clean, name)
        assert state is not None
        relative = f"points/recording={name}/part-00000.parquet"
        assert FileRecord.from_json(state["files"][relative]) == FileRecord.of(clean / relative)
    store = json.loads((clean / ".state" / STORE_RECORD).read_text())
    for name in (FRAMES_FILE, "manifest.json"):
        assert FileRecord.from_json(store["files"][name]) == FileRecord.of(clean / name)


@pytest.mark.parametrize("where", ["start", "middle", "end"])
def test_flipped_bytes_are_named_and_rebuilt_to_the_same_bytes(
    out: Path, config: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    before = tree_bytes(out)
    damaged = part(out, "os0-128")
    size = damaged.stat().st_size
    flip(damaged, {"start": 4, "middle": size // 2, "end": size - 200}[where])
    assert tree_bytes(out) != before

    code, stdout, stderr = run(["check", str(out)], capsys)
    assert code == 1
    assert f"{damaged}: checksum mismatch (rebuild with dustdata build)" in stdout.splitlines()
    assert "1 problem(s)" in stdout
    assert "1 damaged or missing file(s)" in stderr

    code, stdout, _ = run(["build", str(config), "--out", str(out), "--jobs", "1"], capsys)
    assert code == 0
    assert "1 recordings built, 2 up to date, 0 failed" in stdout
    assert tree_bytes(out) == before
    assert run(["check", str(out)], capsys)[0] == 0


def test_missing_part_file(out: Path, config: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = tree_bytes(out)
    part(out, "os1-32").unlink()
    code, stdout, _ = run(["check", str(out)], capsys)
    assert code == 1
    assert f"{part(out, 'os1-32')}: missing (rebuild with dustdata build)" in stdout.splitlines()
    code, stdout, _ = run(["build", str(config), "--out", str(out), "--jobs", "1"], capsys)
    assert "1 recordings built, 2 up to date" in stdout
    assert tree_bytes(out) == before


def test_truncated_frames_file(out: Path, config: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = tree_bytes(out)
    frames = out / FRAMES_FILE
    size = frames.stat().st_size
    with frames.open("r+b") as handle:
        handle.truncate(size // 2)
    code, stdout, _ = run(["check", str(out)], capsys)
    assert code == 1
    assert (
        stdout.splitlines()[0]
        == f"{frames}: size mismatch ({size // 2} bytes, {size} written) (rebuild with dustdata build)"
    )
    assert len(stdout.splitlines()) == 2  # the one damaged file and the totals
    code, stdout, _ = run(["build", str(config), "--out", str(out), "--jobs", "1"], capsys)
    assert "0 recordings built, 3 up to date" in stdout  # frames.parquet is rewritten by every build
    assert tree_bytes(out) == before


def test_frames_rows_must_match_the_partitions(out: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A frames.parquet that hashes as recorded but disagrees with the part files (a build's bug) is named."""
    frames = out / FRAMES_FILE
    table = pq.read_table(frames)
    counts = table.column("n_points").to_pylist()
    counts[0] += 1
    pq.write_table(
        table.set_column(table.schema.get_field_index("n_points"), "n_points", pa.array(counts, pa.uint32())), frames
    )
    record = out / ".state" / STORE_RECORD
    document = json.loads(record.read_text())
    document["files"][FRAMES_FILE] = FileRecord.of(frames).to_json()
    record.write_text(json.dumps(document))
    code, stdout, _ = run(["check", str(out)], capsys)
    assert code == 1
    first = table.column("recording")[0].as_py()
    rows = pq.ParquetFile(part(out, first)).metadata.num_rows
    assert f"{frames}: recording {first!r}: {rows + 1} points in 1 frames, its part file holds {rows}" in stdout


def test_foreign_and_unlisted_files_are_named(out: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stray = part(out, "os0-32").with_name("part-00001.parquet")
    shutil.copy(part(out, "os0-32"), stray)
    unlisted = out / "points" / "recording=other"
    unlisted.mkdir()
    code, stdout, _ = run(["check", str(out)], capsys)
    assert code == 1
    assert f"{stray}: not written by dustdata build (readers of points/ include it: move it)" in stdout
    assert f"{unlisted}: a partition manifest.json does not list (rebuild with dustdata build)" in stdout


def test_missing_state_and_store_record(out: Path, capsys: pytest.CaptureFixture[str]) -> None:
    state_path(out, "os0-32").unlink()
    (out / ".state" / STORE_RECORD).unlink()
    code, stdout, _ = run(["check", str(out)], capsys)
    assert code == 1
    assert f"{state_path(out, 'os0-32')}: missing or unreadable (rebuild with dustdata build)" in stdout
    assert f"{out / '.state' / STORE_RECORD}: missing or unreadable (rebuild with dustdata build)" in stdout


def test_a_changed_but_intact_part_file_is_hashed_not_rebuilt(
    out: Path, config: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """chmod changes the inode, not the content: the next build hashes that file once and keeps it."""
    before = tree_bytes(out)
    hashed: list[Path] = []
    real = integrity.file_sha256

    def counting(path: Path) -> str:
        hashed.append(path)
        return real(path)

    monkeypatch.setattr(integrity, "file_sha256", counting)
    build = ["build", str(config), "--out", str(out), "--jobs", "1"]
    code, stdout, _ = run(build, capsys)
    assert "0 recordings built, 3 up to date" in stdout
    assert [path for path in hashed if "points" in path.parts] == []  # a no-op build reads no part file
    damaged = part(out, "os0-32")
    damaged.chmod(0o600)
    hashed.clear()
    code, stdout, _ = run(build, capsys)
    assert code == 0
    assert "0 recordings built, 3 up to date" in stdout
    assert [path for path in hashed if "points" in path.parts] == [damaged]
    hashed.clear()
    run(build, capsys)
    assert [path for path in hashed if "points" in path.parts] == []  # trusted again
    assert tree_bytes(out) == before


def test_not_a_build_folder_is_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, stderr = run(["check", str(tmp_path / "nowhere")], capsys)
    assert code == 2
    assert (
        stderr.strip() == f"dustdata: error: {tmp_path / 'nowhere'}: not a build folder (no .state/ of dustdata build)"
    )
    store = tmp_path / "store"
    assert run(["ingest", str(OUSTER_DATA / f"{OUSTER_STEMS[0]}.pcap"), "--out", str(store)], capsys)[0] == 0
    code, _, stderr = run(["check", str(store)], capsys)
    assert code == 2
    assert "not a build folder" in stderr


def test_a_state_without_checksums_is_named_and_rebuilt(
    out: Path, config: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A state an older dustdata wrote (the part file's size only) is not trusted: rebuilt, then recorded."""
    before = tree_bytes(out)
    path = state_path(out, "os0-32")
    state = json.loads(path.read_text())
    old = {key: value for key, value in state.items() if key != "files"} | {
        "part_bytes": part(out, "os0-32").stat().st_size
    }
    path.write_text(json.dumps(old, sort_keys=True) + "\n")
    code, stdout, _ = run(["check", str(out)], capsys)
    assert code == 1
    assert f"{path}: records no checksums (an older dustdata wrote it) (rebuild with dustdata build)" in stdout
    code, stdout, _ = run(["build", str(config), "--out", str(out), "--jobs", "1"], capsys)
    assert "1 recordings built, 2 up to date" in stdout
    assert tree_bytes(out) == before


def test_check_refuses_while_a_build_writes(out: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with (out / ".lock").open("a+") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        code, _, stderr = run(["check", str(out)], capsys)
    assert code == 2
    assert "a build is writing here" in stderr
    assert run(["check", str(out)], capsys)[0] == 0
