"""``preview/``: the first frames of each subset, as Parquet and a QA recording, to download first."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pathlib import Path


def write_preview(build: Path, release: Path, frames: int) -> None:
    """Not written yet."""
    raise NotImplementedError(f"{build} {release} {frames}")
