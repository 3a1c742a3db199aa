"""A failed rebuild keeps the recording's last good output, marked stale, until a build of it succeeds."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from test_build import CONFIG, build, make_dataset, tree_bytes

from dustdata.dataset.store import read_frames

import build_scene


def built(tmp_path: Path) -> tuple[Path, Path, dict[str, bytes]]:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    assert build(config, out, jobs=1).ok  # type: ignore[attr-defined]
    return config, out, tree_bytes(out)


def frame_rows(out: Path, name: str) -> list[dict[str, object]]:
    return read_frames(out).filter(pc.field("recording") == name).to_pylist()


def assert_kept_stale(result: object, out: Path, before: dict[str, bytes], name: str, message: str) -> None:
    """``name`` failed with ``message``, and its partition, state and frame rows are the old ones."""
    failed = result.failed  # type: ignore[attr-defined]
    assert [outcome.name for outcome in failed] == [name]
    assert failed[0].stale
    assert message in failed[0].error
    assert f"failed: {name}: {failed[0].error} (kept the previous build, stale)" in result.describe()  # type: ignore[attr-defined]
    now = tree_bytes(out)
    for kept in (f"points/recording={name}/part-00000.parquet", f".state/{name}.json"):
        assert now[kept] == before[kept], kept
    assert not list(out.rglob("*.tmp-*"))
    manifest = json.loads((out / "manifest.json").read_text())
    entries = {entry["name"]: entry for entry in manifest["recordings"]}
    assert entries[name]["stale"] is True
    assert message in entries[name]["error"]
    assert manifest["failed"] == [name]
    old = {entry["name"]: entry for entry in json.loads(before["manifest.json"])["recordings"]}
    assert {key: value for key, value in entries[name].items() if key not in {"stale", "error"}} == old[name]
    assert sorted(set(read_frames(out).column("recording").to_pylist())) == ["m1", "s1", "s2"]


def old_frame_rows(before: dict[str, bytes], name: str, tmp_path: Path) -> list[dict[str, object]]:
    copy = tmp_path / "before-frames.parquet"
    copy.write_bytes(before["frames.parquet"])
    return pq.read_table(copy).filter(pc.field("recording") == name).to_pylist()


def test_missing_input_keeps_the_last_good_build(tmp_path: Path) -> None:
    config, out, before = built(tmp_path)
    scene = tmp_path / "data" / "raw" / "s2.scene"
    scene.rename(scene.with_suffix(".away"))
    result = build(config, out, jobs=1)
    assert_kept_stale(result, out, before, "s2", "s2.scene")
    assert frame_rows(out, "s2") == old_frame_rows(before, "s2", tmp_path)
    scene.with_suffix(".away").rename(scene)  # back, same size and time: up to date again
    again = build(config, out, jobs=1)
    assert again.ok  # type: ignore[attr-defined]
    assert all(outcome.cached for outcome in again.outcomes)  # type: ignore[attr-defined]
    assert tree_bytes(out) == before  # stale cleared: the manifest is the good build's again


def test_full_disk_during_force_keeps_the_last_good_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config, out, before = built(tmp_path)
    write_table = pq.ParquetWriter.write_table

    def full_disk(self: pq.ParquetWriter, table: object, *args: object, **kwargs: object) -> None:
        if "recording=s1" in str(self.where):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        write_table(self, table, *args, **kwargs)

    monkeypatch.setattr(pq.ParquetWriter, "write_table", full_disk)
    result = build(config, out, jobs=1, force=True)
    message = "recording=s1/part-00000.parquet: cannot write the point file: No space left on device"
    assert_kept_stale(result, out, before, "s1", message)
    monkeypatch.undo()
    assert build(config, out, jobs=1).ok  # type: ignore[attr-defined]
    assert tree_bytes(out) == before


def test_full_disk_while_publishing_keeps_the_last_good_build(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config, out, before = built(tmp_path)
    write_text = Path.write_text

    def full_disk(self: Path, *args: object, **kwargs: object) -> int:
        if self.parent.name == ".state" and self.name.startswith(".m1.json.tmp-"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return write_text(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, "write_text", full_disk)
    result = build(config, out, jobs=1, force=True)
    assert_kept_stale(result, out, before, "m1", f"{out}: cannot publish the build of m1: No space left on device")
    monkeypatch.undo()
    assert build(config, out, jobs=1).ok  # type: ignore[attr-defined]
    assert tree_bytes(out) == before


def test_stray_label_file_keeps_the_last_good_build(tmp_path: Path) -> None:
    config, out, before = built(tmp_path)
    stray = out / "labels" / "recording=s1" / "stray.parquet"
    stray.parent.mkdir(parents=True)
    stray.write_bytes(b"not a parquet file")
    result = build(config, out, jobs=1)
    assert_kept_stale(result, out, before, "s1", "stray.parquet: not a manual label file")
    assert frame_rows(out, "s1") == old_frame_rows(before, "s1", tmp_path)
    stray.unlink()
    again = build(config, out, jobs=1)
    assert again.ok  # type: ignore[attr-defined]
    assert tree_bytes(out) == before


def test_recordings_not_built_after_a_fail_fast_stop_keep_their_last_good_build(tmp_path: Path) -> None:
    config, out, before = built(tmp_path)
    build_scene.write_scene(tmp_path / "data" / "raw" / "s2.scene", frames=6, seed=2, fail_at=3)
    result = build(config, out, jobs=1, fail_fast=True, force=True)
    outcomes = {outcome.name: outcome for outcome in result.outcomes}  # type: ignore[attr-defined]
    assert outcomes["s1"].error is None
    assert "truncated at frame 3" in outcomes["s2"].error
    assert "stopped at the first failure" in outcomes["m1"].error
    assert outcomes["s2"].stale
    assert outcomes["m1"].stale
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["failed"] == ["m1", "s2"]
    assert [entry["name"] for entry in manifest["recordings"] if entry.get("stale")] == ["m1", "s2"]
    now = tree_bytes(out)
    for name in ("m1", "s2"):
        assert (
            now[f"points/recording={name}/part-00000.parquet"] == before[f"points/recording={name}/part-00000.parquet"]
        )


def test_recordings_removed_from_the_config_are_dropped(tmp_path: Path) -> None:
    config, out, before = built(tmp_path)
    labels = out / "labels" / "recording=m1" / "mine.txt"
    labels.parent.mkdir(parents=True)
    labels.write_text("a user's file", encoding="utf-8")
    without_m1 = CONFIG[: CONFIG.rindex("[[recordings]]")]
    # m1 was the yard subset's only recording: the subset goes too (an empty subset is a config error)
    without_m1 = without_m1.replace('[[subsets]]\nname = "yard"\nkind = "moving"\nprelabel = { zeta_m = 0.2 }\n\n', "")
    assert "yard" not in without_m1
    config.write_text(without_m1, encoding="utf-8")
    result = build(config, out, jobs=1)
    assert result.ok  # type: ignore[attr-defined]
    assert not (out / "points" / "recording=m1").exists()
    assert not (out / ".state" / "m1.json").exists()
    assert sorted(set(read_frames(out).column("recording").to_pylist())) == ["s1", "s2"]
    assert labels.read_text(encoding="utf-8") == "a user's file"
    assert tree_bytes(out)["points/recording=s1/part-00000.parquet"] == before["points/recording=s1/part-00000.parquet"]
