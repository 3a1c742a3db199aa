"""A first build hashes its inputs on a thread beside the build (shared between workers): same records, and a failed hash builds nothing."""

from __future__ import annotations

import json
import threading
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from test_build import build, make_dataset

from dustdata.build import STATE_DIR, hashes, pipeline, references, state, worker
from dustdata.build.references import shared_sha256
from dustdata.dataset.config import load_config
from dustdata.dataset.integrity import file_sha256

import build_scene

if TYPE_CHECKING:
    import pytest


def _recorded(out: Path) -> dict[str, Any]:
    """Every recording's fingerprint and input hashes, as its state records them."""
    states = {path.stem: json.loads(path.read_text()) for path in sorted((out / STATE_DIR).glob("*.json"))}
    return {
        name: (state["fingerprint"], state["summary"]["inputs"], state["stats"])
        for name, state in states.items()
        if "fingerprint" in state
    }


def test_hashes_beside_the_build_are_those_a_rebuild_checks(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    out = tmp_path / "out"
    assert build(config, out, jobs=1).ok  # type: ignore[attr-defined]
    first = _recorded(out)
    assert set(first) == {"s1", "s2", "m1"}
    assert all(inputs and fingerprint for fingerprint, inputs, _ in first.values())
    rebuilt = build(config, out, jobs=1)
    assert [outcome.name for outcome in rebuilt.outcomes if outcome.error is None] == ["s1", "s2", "m1"]  # type: ignore[attr-defined]
    assert "0 recordings built" in rebuilt.describe()  # type: ignore[attr-defined]
    assert _recorded(out) == first


def test_a_failed_hash_fails_the_recording_and_leaves_no_point_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The worker itself drops its staged point file (before the build process cleans up)."""
    config = load_config(make_dataset(tmp_path / "data"))
    out = tmp_path / "out"
    (out / STATE_DIR).mkdir(parents=True)

    def unreadable(*_args: object) -> object:
        raise OSError(13, "Permission denied")

    monkeypatch.setattr(worker, "hash_inputs", unreadable)
    for recording in config.recordings:
        outcome = worker.build_recording(worker.RecordingTask(recording, out, opener=build_scene.open_scene))
        assert outcome.failed
        assert outcome.error is not None
        assert "Permission denied" in outcome.error
    assert [path for path in out.rglob("*") if path.is_file()] == []


def _counted_inputs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> tuple[Path, Path, list[tuple[str, str, Path]], Any, list[Path]]:
    """A reference and a recording's own input, their hashes read alone, and the list of files hashed from now on."""
    reference = tmp_path / "clean.bin"
    reference.write_bytes(bytes(range(256)) * 4096)
    own = tmp_path / "data.bin"
    own.write_bytes(b"the recording's own input")
    files = [("config", "clean.bin", reference), ("config", "data.bin", own)]
    alone = state.hash_inputs(files, {})
    read: list[Path] = []

    def counting(path: Path) -> str:
        read.append(path)
        return file_sha256(path)

    monkeypatch.setattr(references, "file_sha256", counting)
    return reference, own, files, alone, read


def test_workers_sharing_a_folder_read_a_file_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    reference, own, files, alone, read = _counted_inputs(tmp_path, monkeypatch)
    shared = tmp_path / "shared"
    shared.mkdir()
    assert state.hash_inputs(files, {}, shared_sha256(shared, [reference])) == alone  # the first worker hashes both
    assert state.hash_inputs(files, {}, shared_sha256(shared, [reference])) == alone  # the next loads the reference
    assert read == [reference, own, own]
    assert len(list(shared.glob("*.pickle"))) == 1  # only the shared file's hash is stored
    reference.write_bytes(b"changed")  # another size and time: hashed again, not taken from the folder
    assert state.hash_inputs(files, {}, shared_sha256(shared, [reference]))[0][0]["sha256"] == file_sha256(reference)
    assert read == [reference, own, own, reference, own]


def test_one_process_reads_a_shared_reference_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # --jobs 1: the recordings against one clean capture are built in turn by one process
    reference, own, files, alone, read = _counted_inputs(tmp_path, monkeypatch)
    cache = references.ReferenceCache()
    assert state.hash_inputs(files, {}, cache.sha256([reference])) == alone
    assert state.hash_inputs(files, {}, cache.sha256([reference])) == alone
    assert read == [reference, own, own]
    reference.write_bytes(b"changed")  # another size and time: read again
    assert state.hash_inputs(files, {}, cache.sha256([reference]))[0][0]["sha256"] == file_sha256(reference)
    assert read == [reference, own, own, reference, own]


def test_hashes_worked_out_ahead_are_taken_and_a_changed_file_is_hashed_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    reference, own, files, alone, _ = _counted_inputs(tmp_path, monkeypatch)
    folder = tmp_path / "ahead"
    folder.mkdir()
    stopped = threading.Event()
    stopped.set()
    hashes.hash_ahead(folder, [reference], stopped)  # told to stop: hashes nothing
    assert list(folder.iterdir()) == []
    hashes.hash_ahead(folder, [tmp_path / "missing.bin", reference], threading.Event())  # the missing file skipped
    assert len(list(folder.iterdir())) == 1
    read: list[Path] = []

    def counting(path: Path) -> str:
        read.append(path)
        return file_sha256(path)

    assert state.hash_inputs(files, {}, hashes.through_folder(folder, counting)) == alone
    assert read == [own]  # the reference's hash was taken from the folder, the other file's left there
    assert state.hash_inputs(files, {}, hashes.through_folder(folder, counting)) == alone
    assert read == [own]
    reference.write_bytes(b"changed")  # another size and time: hashed again
    assert state.hash_inputs(files, {}, hashes.through_folder(folder, counting))[0][0]["sha256"] == file_sha256(
        reference
    )
    assert read == [own, reference]


def test_a_pool_build_records_the_hashes_of_a_one_job_build_and_removes_its_folder(tmp_path: Path) -> None:
    config = make_dataset(tmp_path / "data")
    assert build(config, tmp_path / "one", jobs=1).ok  # type: ignore[attr-defined]
    assert build(config, tmp_path / "pool", jobs=2).ok  # type: ignore[attr-defined]
    assert _recorded(tmp_path / "pool") == _recorded(tmp_path / "one")
    assert [path.name for path in (tmp_path / "pool" / STATE_DIR).iterdir() if path.name.startswith(".")] == []


def test_the_build_process_hashes_ahead_the_later_tasks_inputs_last_first(tmp_path: Path) -> None:
    config = load_config(make_dataset(tmp_path / "data"))
    out = tmp_path / "out"
    (out / STATE_DIR).mkdir(parents=True)
    tasks = [worker.RecordingTask(recording, out) for recording in config.recordings]  # s1, s2, m1
    raw = (tmp_path / "data" / "raw").resolve()
    m1, s2 = [raw / "m1.scene", raw / "m1_clean.scene"], [raw / "s2.scene", raw / "s2_clean.scene"]
    assert [path.resolve() for path in pipeline.ahead_paths(tasks, 1)] == m1 + s2  # s1 starts the pool
    assert pipeline.ahead_paths(tasks, 3) == []  # every task starts it
    (out / STATE_DIR / "m1.json").write_text("{}")  # built before: its worker compares with what it recorded
    assert [path.resolve() for path in pipeline.ahead_paths(tasks, 1)] == s2
    forced = [replace(task, force=True) for task in tasks]
    assert [path.resolve() for path in pipeline.ahead_paths(forced, 1)] == m1 + s2
