"""``CHANGELOG.md`` and the version rule: what changed since ``--previous``, and whether the version says so.

A release after a previous one must have a higher version: a changed row schema needs a
higher major version; frames added or removed, or labels changed, a higher major or minor
version; a patch release changes none of these (only the card, metadata or archives).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING

from dustdata.views.release.contents import count_data
from dustdata.views.release.layout import DATA_DIR, PROVENANCE_FILE, ReleaseError, parse_version

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.views.release.contents import DataContents


@dataclass(frozen=True, slots=True)
class PreviousRelease:
    """The release a new one is compared with."""

    path: Path
    version: str
    schema: str | None
    contents: DataContents


def previous_release(path: Path, version: str) -> PreviousRelease:
    """Read the release at ``path`` and refuse ``version`` unless it is higher.

    Raises:
        ReleaseError: ``path`` is not a release, or ``version`` does not move forward.
    """
    try:
        document = json.loads((path / PROVENANCE_FILE).read_text(encoding="utf-8"))
        previous = str(document["version"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ReleaseError(f"{path / PROVENANCE_FILE}: not a release's provenance ({error})") from error
    if parse_version(version) <= parse_version(previous):
        raise ReleaseError(f"version {version} does not move forward from {previous} ({path})")
    schema = document.get("schema")
    return PreviousRelease(path, previous, schema if isinstance(schema, str) else None, count_data(path / DATA_DIR))


@dataclass(frozen=True, slots=True)
class Change:
    """Per subset and split: frames added, removed, and kept with other labels."""

    added: int = 0
    removed: int = 0
    relabeled: int = 0


def changes(new: DataContents, old: DataContents) -> dict[tuple[str, str], Change]:
    """What changed from ``old`` to ``new``, per (subset, split); a frame that moved split is removed and added."""
    found: dict[tuple[str, str], list[int]] = {}
    for key, (subset, split, digest) in new.labels.items():
        before = old.labels.get(key)
        if before is None or before[1] != split:
            found.setdefault((subset, split), [0, 0, 0])[0] += 1
        elif before[2] != digest:
            found.setdefault((subset, split), [0, 0, 0])[2] += 1
    for key, (subset, split, _) in old.labels.items():
        after = new.labels.get(key)
        if after is None or after[1] != split:
            found.setdefault((subset, split), [0, 0, 0])[1] += 1
    return {key: Change(*counts) for key, counts in sorted(found.items())}


def check_version_rule(version: str, previous: PreviousRelease, schema: str, changed: bool) -> None:
    """Refuse a version too small for what changed (see the module docstring).

    Raises:
        ReleaseError: naming what changed and the smallest acceptable version.
    """
    major, minor, _ = parse_version(version)
    old_major, old_minor, _ = parse_version(previous.version)
    if previous.schema is not None and previous.schema != schema and major <= old_major:
        raise ReleaseError(
            f"the row schema changed since {previous.version}: the version must be {old_major + 1}.0.0 or higher"
        )
    if changed and (major, minor) <= (old_major, old_minor):
        raise ReleaseError(
            f"frames or labels changed since {previous.version}: "
            f"the version must be {old_major}.{old_minor + 1}.0 or higher"
        )


def changelog_text(version: str, contents: DataContents, previous: PreviousRelease | None) -> str:
    """The changelog of a release: against ``previous``, or the first release's contents."""
    lines = ["# Changelog", "", f"## {version}", ""]
    if previous is None:
        clouds = sum(row[0] for row in contents.counts.values())
        lines += [f"First release: {clouds} point clouds.", ""]
        return "\n".join(lines)
    found = changes(contents, previous.contents)
    lines += [f"Compared with {previous.version}.", ""]
    if not found:
        lines += ["No frames added or removed, no labels changed.", ""]
        return "\n".join(lines)
    lines += ["| subset | split | frames added | frames removed | labels changed |", "|---|---|---:|---:|---:|"]
    for (subset, split), change in found.items():
        lines.append(f"| {subset} | {split} | {change.added} | {change.removed} | {change.relabeled} |")
    return "\n".join([*lines, ""])
