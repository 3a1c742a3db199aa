"""What an export keeps from its previous run: per recording, a content key and its files.

An export run by ``dustdata build`` (``[exports]``) rewrites only the recordings whose inputs
changed: the new export is still built beside the old one and swapped in whole, but the files of
a recording whose content key is unchanged are hard-linked from the old export instead of
written again. The keys live in the export's ``.export-state.json``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from typing import TYPE_CHECKING, Any

from dustdata.dataset.manifest import MANIFEST_FILE

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

STATE_FILE = ".export-state.json"


def content_key(document: dict[str, Any]) -> str:
    """The SHA-256 of a JSON document (sorted keys): what a recording's exported bytes depend on."""
    return hashlib.sha256(json.dumps(document, sort_keys=True).encode()).hexdigest()


def recording_fingerprints(build: Path) -> dict[str, str]:
    """Each recording's build fingerprint (inputs, labels, config), from the build's manifest."""
    try:
        manifest = json.loads((build / MANIFEST_FILE).read_text(encoding="utf-8"))
        return {entry["name"]: str(entry["fingerprint"]) for entry in manifest["recordings"]}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def previous_state(out: Path) -> dict[str, Any]:
    """The previous export's state (recording -> entry), empty when there is none or it is unreadable."""
    try:
        state = json.loads((out / STATE_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return state if isinstance(state, dict) else {}


def write_state(folder: Path, state: dict[str, Any]) -> None:
    """Write the state of the export being built in ``folder``."""
    (folder / STATE_FILE).write_text(json.dumps(state, sort_keys=True) + "\n", encoding="utf-8")


def link_trees(pairs: Sequence[tuple[Path, Path]]) -> bool:
    """Hard-link every file of each ``(source, target)`` folder; on any failure undo all and say False."""
    try:
        for source, target in pairs:
            files = sorted(path for path in source.rglob("*") if path.is_file())
            if not files:
                raise FileNotFoundError(source)
            for path in files:
                (target / path.relative_to(source)).parent.mkdir(parents=True, exist_ok=True)
                os.link(path, target / path.relative_to(source))
    except OSError:
        for _, target in pairs:
            shutil.rmtree(target, ignore_errors=True)
        return False
    return True
