"""The protocol every input source follows."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

    from dustdata.frame import Frame


class Source(Protocol):
    """A recording on disk that yields Frames.

    ``frames`` streams sweep by sweep; ``frame`` indices are 0-based and count
    the sweeps the source yields. Sources never filter or merge returns: every
    return with range > 0 of both echoes is a point.
    """

    path: Path

    def frames(self, recording: str, *, keep_partial: bool = False) -> Iterator[Frame]:
        """Yield the recording's sweeps as Frames, in time order."""
        ...

    def describe(self) -> str:
        """Multi-line human summary (what ``dustdata info`` prints)."""
        ...

    def input_files(self) -> list[Path]:
        """Files whose bytes determine the frames (hashed into manifests)."""
        ...

    def progress_fraction(self) -> float | None:
        """Share of the input consumed so far by ``frames`` (for ETAs); None when unknown."""
        ...
