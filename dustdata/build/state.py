"""Incremental build state: one ``.state/<recording>.json`` per built recording.

A recording is up to date when the tool version, its effective config and the size and
mtime of every input match what its state recorded (cheap), or, in the worker, when the
content fingerprint does (input hashes reused for files whose size and mtime did not
change). The state file is written last, so its presence means the partition is complete.
Only the build process writes it (see :mod:`dustdata.build.publish`).

The state also records what was written: the size and SHA-256 of the recording's part
file (``files``). The partition is trusted without reading it when its part file has the
recorded size and has not changed since the state file was written (its inode change
time is earlier than the state file's modification time, which :func:`write_state`
makes sure of); otherwise it is hashed (:func:`verify_partition`) and the recording
rebuilt when the hash differs. ``.state/_store.json`` records ``frames.parquet`` and ``manifest.json`` the same
way (an underscore name, which no recording can have). Records hold no times or paths
outside the build, so two builds of the same inputs write the same state bytes.
"""

from __future__ import annotations

import hashlib
import json
import time
from typing import TYPE_CHECKING, Any

from dustdata import __version__
from dustdata.build import STATE_DIR
from dustdata.build.result import RecordingOutcome, Staged
from dustdata.dataset.config import RecordingConfig, canonical_json
from dustdata.dataset.integrity import FileRecord, changed_since, file_sha256, verify
from dustdata.dataset.labels import label_files
from dustdata.dataset.manifest import MANIFEST_FILE, RecordingSummary
from dustdata.dataset.store import FRAMES_FILE, PART_NAME, POINTS_DIR
from dustdata.files import atomic_path

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Sequence
    from pathlib import Path

#: The store-level record in ``STATE_DIR``: checksums of ``frames.parquet`` and ``manifest.json``.
STORE_RECORD = "_store.json"
#: Files the store record covers, written by the build's last step.
STORE_FILES = (FRAMES_FILE, MANIFEST_FILE)
#: How long :func:`write_state` waits at most for the clock to pass a part file's change time.
SETTLE_SECONDS = 0.1
#: State fields that come from the recording's outcome rather than from its worker.
_OUTCOME_FIELDS = ("summary", "rows")


def cached_outcome(name: str, state: dict[str, Any], staged: Staged | None = None) -> RecordingOutcome:
    """The outcome of a recording left as its state recorded it (``staged``: refreshed state)."""
    return RecordingOutcome(
        name, RecordingSummary.from_json(state["summary"]), state["rows"], cached=True, staged=staged
    )


def worker_fields(state: dict[str, Any]) -> dict[str, Any]:
    """A state less what the outcome carries (summary and rows): what :class:`Staged` holds."""
    return {key: value for key, value in state.items() if key not in _OUTCOME_FIELDS}


def unchanged(recording: RecordingConfig, out: Path, state: dict[str, Any]) -> bool:
    """Same tool, same effective config, input files with the same size and mtime, partition in place."""
    if state.get("tool") != __version__ or state.get("effective_sha256") != recording.effective_sha256():
        return False
    stats: dict[str, Any] = state.get("stats", {})
    labels = {f"out:{path.relative_to(out).as_posix()}" for path in label_files(out, recording.name)}
    if labels != {key for key in stats if key.startswith("out:")}:
        return False
    for key, known in stats.items():
        root, relative = key.split(":", 1)
        path = (out if root == "out" else recording.config_dir) / relative
        try:
            status = path.stat()
        except OSError:
            return False
        if (status.st_size, status.st_mtime_ns) != (known["bytes"], known["mtime_ns"]):
            return False
    return verify_partition(out, recording.name, state)


def recording_fingerprint(recording: RecordingConfig, inputs: list[dict[str, Any]]) -> str:
    """Content hash of what a recording's output depends on: tool, effective config, input hashes."""
    document = {"tool": __version__, "effective": recording.effective(), "inputs": inputs}
    return hashlib.sha256(canonical_json(document).encode()).hexdigest()


def hash_inputs(
    files: Sequence[tuple[str, str, Path]], cached: dict[str, Any], sha256: Callable[[Path], str] = file_sha256
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Hash inputs with ``sha256``, reusing hashes of files whose size and mtime did not change."""
    inputs: list[dict[str, Any]] = []
    stats: dict[str, Any] = {}
    for root, relative, path in files:
        status = path.stat()
        key = f"{root}:{relative}"
        known = cached.get(key)
        if known and known["bytes"] == status.st_size and known["mtime_ns"] == status.st_mtime_ns:
            digest = known["sha256"]
        else:
            digest = sha256(path)
        stats[key] = {"bytes": status.st_size, "mtime_ns": status.st_mtime_ns, "sha256": digest}
        inputs.append({"root": root, "path": relative, "bytes": status.st_size, "sha256": digest})
    return inputs, stats


def state_path(out: Path, name: str) -> Path:
    """Where the state file of recording ``name`` lives."""
    return out / STATE_DIR / f"{name}.json"


def read_state(out: Path, name: str) -> dict[str, Any] | None:
    """A recording's state, or None when it has none (or an unreadable one)."""
    path = state_path(out, name)
    try:
        state: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return state


def part_path(out: Path, name: str) -> Path:
    """The point file of recording ``name``."""
    return out / POINTS_DIR / f"recording={name}" / PART_NAME


def part_relative(name: str) -> str:
    """The part file of recording ``name``, relative to the build directory."""
    return f"{POINTS_DIR}/recording={name}/{PART_NAME}"


def record_partition(part: Path, name: str) -> dict[str, Any]:
    """The ``files`` entry of a state: size and SHA-256 of recording ``name``'s part file ``part``.

    ``part`` may be the file under its temporary name: the record keys it by where it is published.
    """
    return {part_relative(name): FileRecord.of(part).to_json()}


def recorded_files(state: dict[str, Any]) -> dict[str, FileRecord] | None:
    """The files a state records (relative path -> record), None when it records none."""
    try:
        files = {relative: FileRecord.from_json(values) for relative, values in state["files"].items()}
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    return files or None


def partition_intact(out: Path, name: str, state: dict[str, Any]) -> bool:
    """Cheap: the part files are present with their recorded sizes and unchanged since the state was written."""
    files = recorded_files(state)
    try:
        written_ns = state_path(out, name).stat().st_mtime_ns
    except OSError:
        return False
    if files is None:
        return False
    for relative, record in files.items():
        path = out / relative
        if changed_since(path, written_ns) or path.stat().st_size != record.size:
            return False
    return True


def verify_partition(out: Path, name: str, state: dict[str, Any]) -> bool:
    """The part files hold what the state recorded: cheap when unchanged since, else hashed.

    Part files that changed (a copy, ``chmod``) but hash as recorded get the state file
    re-dated, so that the next build trusts them without reading them again.
    """
    if partition_intact(out, name, state):
        return True
    files = recorded_files(state)
    if files is None or any(verify(out / relative, record) is not None for relative, record in files.items()):
        return False
    _settle(state_path(out, name), [out / relative for relative in files])
    return True


def write_state(out: Path, state: dict[str, Any], *, before_rename: Callable[[], object] | None = None) -> None:
    """Write a recording's state file last: its presence means the partition is complete.

    ``before_rename`` runs once the state is written under its temporary name (a full
    disk fails before it), just before that is renamed into place.
    """
    path = state_path(out, state["summary"]["name"])
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(state, sort_keys=True) + "\n", encoding="utf-8")
        if before_rename is not None:
            before_rename()
    _settle(path, [out / relative for relative in state.get("files", {})])


def _settle(path: Path, files: Iterable[Path]) -> None:
    """Set ``path``'s time later than the last change of ``files`` (a coarse clock may need a tick).

    After this, a change to any of ``files`` (a write, a rename, times set back with
    ``os.utime``) gives it a change time no earlier than ``path``'s modification time.
    Gives up after :data:`SETTLE_SECONDS`; the next build then hashes the files once.
    """
    changes = [file.stat().st_ctime_ns for file in files if file.exists()]
    if not changes:
        return
    latest = max(changes)
    deadline = time.monotonic() + SETTLE_SECONDS
    while path.stat().st_mtime_ns <= latest and time.monotonic() < deadline:
        time.sleep(0.001)
        path.touch()


def write_store_record(out: Path) -> None:
    """Record ``frames.parquet`` and ``manifest.json`` as just written (``.state/_store.json``)."""
    document = {"files": {name: FileRecord.of(out / name).to_json() for name in STORE_FILES}}
    path = out / STATE_DIR / STORE_RECORD
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(document, sort_keys=True) + "\n", encoding="utf-8")


def read_store_record(out: Path) -> dict[str, FileRecord] | None:
    """The store record (file name -> record), None when it is missing or unreadable."""
    try:
        document = json.loads((out / STATE_DIR / STORE_RECORD).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return recorded_files(document) if isinstance(document, dict) else None
