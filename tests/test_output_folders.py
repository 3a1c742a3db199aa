"""One output-folder policy for every command that writes: created, ours, or refused; nothing of the user's lost."""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import pytest
from test_build import build, make_dataset

from dustdata.cli import main
from dustdata.dataset.config import config_schema
from dustdata.errors import InvalidNameError, OutputError
from dustdata.files import (
    MARKER,
    NAME_PATTERN,
    check_name,
    claim_folder,
    clean_stale_siblings,
    marker_kind,
    replace_folder,
)

from conftest import DUAL_STEM, OUSTER_DATA

CAPTURE = OUSTER_DATA / f"{DUAL_STEM}.pcap"
META = OUSTER_DATA / f"{DUAL_STEM}.json"


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


def snapshot(root: Path) -> dict[str, bytes]:
    return {path.relative_to(root).as_posix(): path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}


def raw_folder(tmp_path: Path) -> Path:
    raw = tmp_path / "raw"
    raw.mkdir()
    shutil.copy(CAPTURE, raw / "X.pcap")
    shutil.copy(META, raw / "X.json")
    return raw


def test_ingest_into_its_own_input_folder_is_refused_and_deletes_nothing(tmp_path: Path, capsys) -> None:
    raw = raw_folder(tmp_path)
    before = snapshot(raw)
    code, _, err = run(["ingest", str(raw / "X.pcap"), "--out", str(raw)], capsys)
    assert code == 2
    assert err.count("\n") == 1
    assert f"{raw}: is not empty and was not made by dustdata ingest" in err
    assert snapshot(raw) == before


def test_ingest_into_a_built_dataset_keeps_its_manual_labels(tmp_path: Path, capsys) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "built"
    build(config, out, jobs=1)
    labels = out / "labels" / "recording=s1"
    labels.mkdir(parents=True)
    (labels / "fixes.parquet").write_bytes(b"the user's corrections")
    before = snapshot(out)
    code, _, err = run(["ingest", str(CAPTURE), "--out", str(out)], capsys)
    assert code == 2
    assert "holds the output of dustdata build" in err
    assert snapshot(out) == before


def test_ingest_replaces_its_own_store_but_not_a_file_the_user_added(tmp_path: Path, capsys) -> None:
    out = tmp_path / "store"
    assert run(["ingest", str(CAPTURE), "--out", str(out)], capsys)[0] == 0
    first = snapshot(out)
    assert marker_kind(out) == "ingest"
    assert run(["ingest", str(CAPTURE), "--out", str(out)], capsys)[0] == 0
    assert snapshot(out) == first  # replaced by the same bytes
    assert not [entry for entry in tmp_path.iterdir() if entry.name.startswith(".")]  # no temporaries beside it
    (out / "notes.txt").write_text("mine")
    code, _, err = run(["ingest", str(CAPTURE), "--out", str(out)], capsys)
    assert code == 2
    assert "holds 'notes.txt', which dustdata ingest did not write" in err
    assert (out / "notes.txt").read_text() == "mine"
    assert snapshot(out) == {**first, "notes.txt": b"mine"}


@pytest.mark.parametrize("name", ["../../../../escaped", "a/b", "x=y", "..", ".hidden", "", "a" * 129, "s p"])
def test_ingest_names_that_would_become_unsafe_paths_are_refused(tmp_path: Path, capsys, name: str) -> None:
    out = tmp_path / "deep" / "er" / "store"
    code, _, err = run(["ingest", str(CAPTURE), "--out", str(out), "--name", name], capsys)
    assert code == 2
    assert f"--name {name!r} is not a safe name" in err
    assert list(tmp_path.iterdir()) == []


def test_names_have_one_rule_shared_with_the_config_schema() -> None:
    assert config_schema()["$defs"]["name"]["pattern"] == NAME_PATTERN
    assert check_name("int1-r01.v2_b", "recording") == "int1-r01.v2_b"
    with pytest.raises(InvalidNameError, match="recording 'a/b'"):
        check_name("a/b", "recording")


@pytest.mark.parametrize("command", ["ingest", "build", "simulate"])
def test_out_that_is_a_file_or_a_link_is_one_line(tmp_path: Path, capsys, command: str) -> None:
    config = make_dataset(tmp_path / "data")
    target = tmp_path / "a-file"
    target.write_text("keep")
    link = tmp_path / "a-link"
    link.symlink_to(tmp_path / "data")
    for out, problem in ((target, "is a file, not a folder"), (link, "is a symbolic link")):
        argv = {
            "ingest": ["ingest", str(CAPTURE), "--out", str(out)],
            "build": ["build", str(config), "--out", str(out)],
            "simulate": ["simulate", str(out), "--scale", "0.05"],
        }[command]
        code, _, err = run(argv, capsys)
        assert code == 2, err
        assert (
            err
            == f"dustdata: error: {out}: {problem}; give {'the folder it points to, or a new folder' if out == link else 'a new or empty folder'}\n"
        )
    assert target.read_text() == "keep"


def test_read_only_filesystem_is_one_line(tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch) -> None:
    real_mkdir = Path.mkdir

    def read_only(self: Path, *args: object, **kwargs: object) -> None:
        if tmp_path in self.parents:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        real_mkdir(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "mkdir", read_only)
    for argv in (
        ["ingest", str(CAPTURE), "--out", str(tmp_path / "store")],
        ["simulate", str(tmp_path / "sim"), "--scale", "0.05"],
    ):
        code, _, err = run(argv, capsys)
        assert code == 2
        assert err.startswith("dustdata: error: ")
        assert "Read-only file system" in err
        assert err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_build_refuses_an_ingest_store_and_adopts_an_unmarked_earlier_build(tmp_path: Path, capsys) -> None:
    config = make_dataset(tmp_path / "data")
    store = tmp_path / "store"
    assert run(["ingest", str(CAPTURE), "--out", str(store)], capsys)[0] == 0
    before = snapshot(store)
    with pytest.raises(OutputError, match="holds the output of dustdata ingest, not of build"):
        build(config, store, jobs=1)
    assert snapshot(store) == before
    out = tmp_path / "earlier-build"
    build(config, out, jobs=1)
    (out / MARKER).unlink()  # as builds were before markers
    build(config, out, jobs=1)
    assert marker_kind(out) == "build"


def test_simulate_refuses_a_foreign_folder_and_may_update_its_own(tmp_path: Path, capsys) -> None:
    foreign = tmp_path / "thesis"
    foreign.mkdir()
    (foreign / "draft.tex").write_text("keep")
    code, _, err = run(["simulate", str(foreign), "--scale", "0.05"], capsys)
    assert code == 2
    assert "was not made by dustdata simulate" in err
    assert sorted(path.name for path in foreign.iterdir()) == ["draft.tex"]
    sim = tmp_path / "sim"
    assert run(["simulate", str(sim), "--scale", "0.05"], capsys)[0] == 0
    first = snapshot(sim)
    assert run(["simulate", str(sim), "--scale", "0.05"], capsys)[0] == 0
    assert snapshot(sim) == first


def test_claim_folder_marks_and_refuses_other_kinds(tmp_path: Path) -> None:
    out = claim_folder(tmp_path / "a" / "b", "build")
    assert json.loads((out / MARKER).read_text()) == {"made_by": "build", "tool": "dustdata"}
    assert claim_folder(out, "build") == out
    with pytest.raises(OutputError, match="holds the output of dustdata build, not of simulate"):
        claim_folder(out, "simulate")


def test_a_swap_killed_between_its_renames_is_undone_at_the_next_run(tmp_path: Path) -> None:
    out = tmp_path / "store"
    with replace_folder(out, "ingest", ["data"]) as new:
        (new / "data").write_text("first")
    # what a kill between `out -> .old` and `.tmp -> out` leaves: the old output aside, a new one unfinished
    (tmp_path / ".store.tmp-0123abcd").mkdir()
    (tmp_path / ".store.tmp-0123abcd" / "data").write_text("half")
    out.rename(tmp_path / ".store.old-89abcdef")
    (tmp_path / ".unrelated.tmp-0123abcd").mkdir()  # not ours to remove: another name
    clean_stale_siblings(out)
    assert (out / "data").read_text() == "first"
    assert sorted(entry.name for entry in tmp_path.iterdir()) == [".unrelated.tmp-0123abcd", "store"]


def test_a_failed_replacement_leaves_the_old_output_untouched(tmp_path: Path) -> None:
    out = tmp_path / "store"
    with replace_folder(out, "ingest", ["data"]) as new:
        (new / "data").write_text("first")
    before = snapshot(out)

    def fill_the_disk() -> None:
        with replace_folder(out, "ingest", ["data"]) as new:
            (new / "data").write_text("second, half")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError, match="No space left"):
        fill_the_disk()
    assert snapshot(out) == before
    assert sorted(entry.name for entry in tmp_path.iterdir()) == ["store"]


def test_disk_full_during_ingest_is_one_line_and_keeps_the_old_store(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "store"
    assert run(["ingest", str(CAPTURE), "--out", str(out)], capsys)[0] == 0
    before = snapshot(out)

    def full(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(out / "frames.parquet"))

    monkeypatch.setattr("dustdata.build.ingest.write_frames", full)
    code, _, err = run(["ingest", str(CAPTURE), "--out", str(out)], capsys)
    assert code == 1
    assert err == f"dustdata: error: {out / 'frames.parquet'}: No space left on device\n"
    assert snapshot(out) == before
    assert sorted(entry.name for entry in tmp_path.iterdir()) == ["store"]
