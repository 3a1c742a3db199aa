"""Incremental build state: one ``.state/<recording>.json`` per built recording.

A recording is up to date when the tool version, its effective config and the size and
mtime of every input match what its state recorded (cheap), or, in the worker, when the
content fingerprint does (input hashes reused for files whose size and mtime did not
change). The state file is written last, so its presence means the partition is complete.
"""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Any

from dustdata import __version__
from dustdata.dataset.config import RecordingConfig, canonical_json
from dustdata.dataset.labels import label_files
from dustdata.dataset.manifest import RecordingSummary
from dustdata.dataset.store import PART_NAME, POINTS_DIR
from dustdata.files import atomic_path

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence
    from pathlib import Path

    from dustdata.sources.base import Source

    SourceOpener = Callable[..., Source]

from dustdata.build.result import RecordingOutcome

STATE_DIR = ".state"


def cached_outcome(name: str, state: dict[str, Any]) -> RecordingOutcome:
    """The outcome of a recording left as its state recorded it."""
    return RecordingOutcome(name, RecordingSummary.from_json(state["summary"]), state["rows"], cached=True)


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
    return partition_intact(out, recording.name, state)


def recording_fingerprint(recording: RecordingConfig, inputs: list[dict[str, Any]]) -> str:
    """Content hash of what a recording's output depends on: tool, effective config, input hashes."""
    document = {"tool": __version__, "effective": recording.effective(), "inputs": inputs}
    return hashlib.sha256(canonical_json(document).encode()).hexdigest()


def hash_inputs(
    files: Sequence[tuple[str, str, Path]], cached: dict[str, Any]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Hash inputs, reusing hashes of files whose size and mtime did not change."""
    inputs: list[dict[str, Any]] = []
    stats: dict[str, Any] = {}
    for root, relative, path in files:
        status = path.stat()
        key = f"{root}:{relative}"
        known = cached.get(key)
        if known and known["bytes"] == status.st_size and known["mtime_ns"] == status.st_mtime_ns:
            digest = known["sha256"]
        else:
            digest = _sha256(path)
        stats[key] = {"bytes": status.st_size, "mtime_ns": status.st_mtime_ns, "sha256": digest}
        inputs.append({"root": root, "path": relative, "bytes": status.st_size, "sha256": digest})
    return inputs, stats


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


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


def partition_intact(out: Path, name: str, state: dict[str, Any]) -> bool:
    """True when the recording's part file is present with the size its state recorded."""
    part = out / POINTS_DIR / f"recording={name}" / PART_NAME
    return part.is_file() and part.stat().st_size == state.get("part_bytes")


def write_state(out: Path, state: dict[str, Any]) -> None:
    """Write a recording's state file last: its presence means the partition is complete."""
    path = state_path(out, state["summary"]["name"])
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(state, sort_keys=True) + "\n", encoding="utf-8")
