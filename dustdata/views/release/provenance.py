"""``provenance.json``: how a release was made: tool, config, input files, build manifest, labels log.

Nothing in it depends on when the release was made, unless ``SOURCE_DATE_EPOCH`` is set, whose
date it records (``released``), so that the same build gives the same bytes.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
from typing import TYPE_CHECKING, Any

from dustdata import __version__
from dustdata.dataset.label_log import label_log
from dustdata.views.parquet import carried_columns, row_schema
from dustdata.views.release.layout import RELEASE_FORMAT

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.views.release.metadata import ReleaseMetadata


def schema_digest(build: Path) -> str:
    """The digest of the Parquet rows' schema a release of ``build`` has (the version rule of ``changelog``)."""
    return hashlib.sha256(row_schema(carried_columns(build)).to_string().encode()).hexdigest()


def release_date() -> str | None:
    """``SOURCE_DATE_EPOCH`` as ``YYYY-MM-DD``, or None when it is not set."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    if not epoch.isdigit():
        return None
    return dt.datetime.fromtimestamp(int(epoch), dt.UTC).strftime("%Y-%m-%d")


def _labels_log(build: Path) -> list[dict[str, Any]]:
    return [
        {
            "id": entry.id,
            "kind": entry.kind,
            "time": entry.time,
            "rows": entry.rows,
            "recordings": entry.recordings,
            "reverted": entry.reverted,
            "provenance": entry.provenance,
        }
        for entry in label_log(build)
    ]


def provenance_document(build: Path, metadata: ReleaseMetadata, previous: str | None) -> dict[str, Any]:
    """The provenance of a release of ``build``."""
    manifest = metadata.manifest
    inputs = sorted(
        {
            (entry["name"], record["path"], record["sha256"], record["bytes"])
            for entry in manifest.get("recordings", [])
            for record in entry.get("inputs", [])
        }
    )
    document: dict[str, Any] = {
        "format": RELEASE_FORMAT,
        "version": metadata.version,
        "previous": previous,
        "schema": schema_digest(build),
        "tool": {"name": "dustdata", "version": __version__},
        "config": {**manifest.get("config", {}), "text": metadata.config_text},
        "inputs": [
            {"recording": name, "path": path, "sha256": digest, "bytes": size} for name, path, digest, size in inputs
        ],
        "manifest": manifest,
        "labels_log": _labels_log(build),
    }
    date = release_date()
    if date is not None:
        document["released"] = date
    return document


def provenance_text(document: dict[str, Any]) -> str:
    """The JSON text (sorted keys, two-space indent)."""
    return json.dumps(document, indent=2, sort_keys=True) + "\n"
