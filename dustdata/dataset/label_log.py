"""The history of the manual-label layer: label sets written by commands, listed and taken back.

A *label set* is what one command wrote (a labelCloud import, a propagation): one label
file per recording it touched, all with the same id and provenance (kind, time, annotator,
what it came from). Its id is a hash of its labels, so writing the same labels again finds
the set already there and writes nothing. Files are named ``<time>-<kind>-<id>.parquet``,
so name order (the layer's application order) is the order they were written in.
Reverting a set moves its files to ``labels/reverted/`` (the layer no longer reads them,
nothing is deleted); the next build rebuilds the recordings they touched. Files of other
tools (no provenance) are listed too, each its own set named by its file stem.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import pyarrow.parquet as pq

from dustdata.dataset.labels import (
    LABELS_DIR,
    LABELS_SCHEMA,
    PROVENANCE_KEY,
    label_files,
    labeled_recordings,
    labels_dir,
    read_provenance,
)
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.errors import StoreError
from dustdata.files import check_name, temporary_sibling

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    import pyarrow as pa

#: Where reverted label files go, under ``labels/`` (``reverted/recording=<name>/``).
REVERTED_DIR = "reverted"
ID_LENGTH = 12


@dataclass(frozen=True, slots=True)
class LabelSet:
    """One entry of the layer's history: the files one command wrote, and where they came from."""

    id: str
    kind: str
    time: str
    provenance: Mapping[str, Any]
    files: tuple[Path, ...]
    rows: int
    reverted: bool = False

    @property
    def recordings(self) -> list[str]:
        """The recordings the set labels."""
        return sorted({path.parent.name.removeprefix("recording=") for path in self.files})


def utc_now() -> str:
    """The current time as ``YYYY-MM-DDTHH:MM:SSZ`` (``SOURCE_DATE_EPOCH`` when set, for reproducible runs)."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    moment = dt.datetime.fromtimestamp(int(epoch), dt.UTC) if epoch else dt.datetime.now(dt.UTC)
    return moment.strftime("%Y-%m-%dT%H:%M:%SZ")


def label_set_id(tables: Mapping[str, pa.Table]) -> str:
    """The id of a set of label tables: a hash of their recordings, keys and labels."""
    digest = hashlib.sha256()
    for recording in sorted(tables):
        digest.update(recording.encode() + b"\0")
        table = tables[recording].select(LABELS_SCHEMA.names).cast(LABELS_SCHEMA)
        for column in table.columns:
            digest.update(column.to_numpy().tobytes())
    return digest.hexdigest()[:ID_LENGTH]


def write_label_set(
    store: Path, kind: str, tables: Mapping[str, pa.Table], provenance: Mapping[str, Any]
) -> tuple[LabelSet, bool]:
    """Write one label file per recording of ``tables`` as one set; return it and whether it was written.

    A set with the same id already in the layer is returned as it is (nothing written).
    Every file is written under a temporary name first and all are renamed at the end,
    so a failure leaves none; a re-run after an interruption completes the set.

    Raises:
        StoreError: a file cannot be written.
    """
    check_name(kind, "label set kind")
    set_id = label_set_id(tables)
    existing = {entry.id: entry for entry in label_log(store) if not entry.reverted}.get(set_id)
    present = {path.parent.name.removeprefix("recording=") for path in existing.files} if existing else set()
    if existing is not None and present >= set(tables):
        return existing, False
    time = existing.time if existing is not None else utc_now()
    document = {**provenance, "id": set_id, "kind": kind, "time": time, "recordings": sorted(tables)}
    name = f"{time.replace('-', '').replace(':', '')}-{kind}-{set_id}.parquet"
    staged: list[tuple[Path, Path]] = []
    try:
        for recording in sorted(set(tables) - present):
            path = labels_dir(store, recording) / name
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = temporary_sibling(path)
            staged.append((tmp, path))
            schema = LABELS_SCHEMA.with_metadata({PROVENANCE_KEY: _json(document)})
            extra = [field for field in tables[recording].schema if field.name not in LABELS_SCHEMA.names]
            table = tables[recording]
            body = table.select(LABELS_SCHEMA.names).cast(LABELS_SCHEMA)
            for field in extra:
                body = body.append_column(field, table.column(field.name))
            pq.write_table(body.replace_schema_metadata(schema.metadata), tmp)
        for tmp, path in staged:
            tmp.replace(path)
    except OSError as error:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise StoreError(f"{store}: cannot write manual labels: {error.strerror or error}") from error
    entry = next(item for item in label_log(store) if item.id == set_id and not item.reverted)
    return entry, True


def _json(document: Mapping[str, Any]) -> bytes:
    return json.dumps(dict(document), sort_keys=True).encode()


def label_log(store: Path) -> list[LabelSet]:
    """Every label set of ``store`` in application order, then the reverted ones."""
    active = _collect([(path, False) for name in labeled_recordings(store) for path in label_files(store, name)])
    reverted_root = store / LABELS_DIR / REVERTED_DIR
    reverted = sorted(reverted_root.glob("recording=*/*.parquet")) if reverted_root.is_dir() else []
    return [*active, *_collect([(path, True) for path in reverted])]


def _collect(files: list[tuple[Path, bool]]) -> list[LabelSet]:
    groups: dict[tuple[str, bool], list[tuple[Path, dict[str, Any]]]] = {}
    for path, reverted in sorted(files, key=lambda item: (item[0].name, item[0].parent.name)):
        provenance = read_provenance(path) or {}
        set_id = str(provenance.get("id") or path.stem)
        groups.setdefault((set_id, reverted), []).append((path, provenance))
    entries = []
    for (set_id, reverted), members in groups.items():
        provenance = members[0][1]
        rows = sum(_row_count(path) for path, _ in members)
        entries.append(
            LabelSet(
                id=set_id,
                kind=str(provenance.get("kind", "file")),
                time=str(provenance.get("time", "")),
                provenance=provenance,
                files=tuple(path for path, _ in members),
                rows=rows,
                reverted=reverted,
            )
        )
    return entries


def _row_count(path: Path) -> int:
    try:
        return int(pq.read_metadata(path).num_rows)
    except (OSError, ValueError):
        return 0


def describe_log(store: Path) -> str:
    """The log as a table for the terminal: one line per label set.

    Raises:
        StoreError: ``store`` is not a build.
    """
    _check_build(store)
    entries = label_log(store)
    if not entries:
        return f"{store}: no manual labels"
    header = ("ID", "KIND", "TIME", "ANNOTATOR", "POINTS", "RECORDINGS", "FROM")
    rows = [header]
    for entry in entries:
        source = entry.provenance.get("project") or ""
        if entry.kind == "file":
            source = ", ".join(path.name for path in entry.files)
        kind = f"{entry.kind} (reverted)" if entry.reverted else entry.kind
        annotator = str(entry.provenance.get("annotator") or "")
        rows.append((entry.id, kind, entry.time, annotator, str(entry.rows), ",".join(entry.recordings), str(source)))
    widths = [max(len(row[column]) for row in rows) for column in range(len(header))]
    return "\n".join(
        "  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip() for row in rows
    )


def _check_build(store: Path) -> None:
    if not (store / MANIFEST_FILE).is_file() and not (store / LABELS_DIR).is_dir():
        raise StoreError(f"{store}: not a dustdata build (no {MANIFEST_FILE})")


def revert_label_set(store: Path, set_id: str) -> LabelSet:
    """Take a label set back: its files move to ``labels/reverted/`` and the layer stops reading them.

    Raises:
        StoreError: ``store`` is not a build, or no active set has that id.
    """
    _check_build(store)
    entry = next((item for item in label_log(store) if item.id == set_id and not item.reverted), None)
    if entry is None:
        raise StoreError(f"{store}: no manual label set {set_id!r} (dustdata labels log {store} lists them)")
    for path in entry.files:
        target = _free_name(store / LABELS_DIR / REVERTED_DIR / path.parent.name / path.name)
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            path.rename(target)
        except OSError as error:
            raise StoreError(f"{path}: cannot move it to {target}: {error.strerror or error}") from error
    return entry


def _free_name(path: Path) -> Path:
    candidate = path
    counter = 1
    while candidate.exists():
        counter += 1
        candidate = path.with_name(f"{path.stem}-{counter}{path.suffix}")
    return candidate
