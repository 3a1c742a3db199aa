"""What a release says about its dataset: from the build's manifest and, when given, its config file.

The config adds what the manifest does not keep: the BibTeX ``citation`` of ``[dataset]`` and
each subset's ``description``. It must be the file the build was made from (same sha256).
"""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.errors import StoreError
from dustdata.views.release.layout import ReleaseError

if TYPE_CHECKING:
    from pathlib import Path


@dataclass(frozen=True, slots=True)
class ReleaseMetadata:
    """Name, version, licence, citation, and per subset its kind and description."""

    name: str
    version: str
    license: str | None
    description: str
    citation: str
    subsets: tuple[tuple[str, str, str], ...]  # name, kind, description
    manifest: dict[str, Any]
    config_text: str | None


def read_manifest(build: Path) -> dict[str, Any]:
    """The build's manifest.

    Raises:
        StoreError: ``build`` has no readable manifest.
    """
    try:
        document = json.loads((build / MANIFEST_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise StoreError(f"{build / MANIFEST_FILE}: cannot read the build's manifest ({error})") from error
    if not isinstance(document, dict):
        raise StoreError(f"{build / MANIFEST_FILE}: not a build manifest")
    return document


def _config_document(config: Path, manifest: dict[str, Any]) -> tuple[dict[str, Any], str]:
    try:
        data = config.read_bytes()
        document = tomllib.loads(data.decode("utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ReleaseError(f"{config}: cannot read the config ({error})") from error
    expected = manifest.get("config", {}).get("sha256")
    if hashlib.sha256(data).hexdigest() != expected:
        msg = f"{config}: is not the config this build was made from (its sha256 differs from the manifest's)"
        raise ReleaseError(msg)
    return document, data.decode("utf-8")


def bibtex_key(name: str, version: str) -> str:
    """A BibTeX key made of the name and version's letters and digits."""
    return re.sub(r"[^A-Za-z0-9]+", "", f"{name}{version}") or "dataset"


def release_metadata(build: Path, version: str, config: Path | None) -> ReleaseMetadata:
    """Gather what the card and croissant.json state about the dataset."""
    manifest = read_manifest(build)
    dataset = manifest.get("dataset", {})
    document, config_text = _config_document(config, manifest) if config is not None else ({}, None)
    described = {str(entry.get("name")): str(entry.get("description", "")) for entry in document.get("subsets", [])}
    name = str(dataset.get("name", "dataset"))
    citation = str(document.get("dataset", {}).get("citation", "")).strip()
    if not citation:
        citation = f"@misc{{{bibtex_key(name, version)},\n  title = {{{name}}},\n  note = {{Version {version}}}\n}}"
    subsets = tuple(
        (str(entry["name"]), str(entry.get("kind", "")), described.get(str(entry["name"]), ""))
        for entry in manifest.get("subsets", [])
    )
    return ReleaseMetadata(
        name=name,
        version=version,
        license=dataset.get("license"),
        description=str(dataset.get("description") or ""),
        citation=citation,
        subsets=subsets,
        manifest=manifest,
        config_text=config_text,
    )
