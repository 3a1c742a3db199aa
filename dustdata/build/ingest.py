"""``dustdata ingest``: one recording into a one-recording store, unfiltered."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dustdata.dataset.store import RecordingWriter, new_store, write_frames
from dustdata.errors import DustdataError, InvalidNameError
from dustdata.files import check_name
from dustdata.progress import Progress
from dustdata.sources import open_source

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence

    from dustdata.frame import Frame
    from dustdata.sources.base import Source


@dataclass(frozen=True)
class IngestSummary:
    """Counts of what an ingest wrote."""

    store: Path
    recording: str
    frames: int
    incomplete: int
    points: int
    duration_s: float

    def describe(self) -> str:
        """One line for the terminal."""
        return (
            f"{self.store}: recording {self.recording}: {self.frames} frames "
            f"({self.incomplete} incomplete), {self.points} points, {self.duration_s:.3f} s"
        )


def _counted(frames: Iterable[Frame], progress: Progress, source: Source) -> Iterator[Frame]:
    for frame in frames:
        progress.update(1, frame.n_points, source.progress_fraction())
        yield frame


def _default_name(path: Path) -> str:
    try:
        return check_name(path.stem, "recording name")
    except InvalidNameError as error:
        raise InvalidNameError(f"{path}: {error}; give one with --name") from error


def _nothing_to_ingest(path: Path, source: Source, recording: str, *, keep_partial: bool) -> DustdataError:
    """Why a recording gave no frame: only partial sweeps (say how many, and ``--partial``), or none at all."""
    if not keep_partial:
        incomplete = sum(not frame.complete for frame in source.frames(recording, keep_partial=True))
        if incomplete:
            return DustdataError(f"{path}: no complete sweep ({incomplete} incomplete); --partial keeps partial sweeps")
    return DustdataError(f"{path}: no sweeps to ingest")


def ingest_recording(
    path: Path,
    out: Path,
    *,
    meta: Path | Sequence[Path] | None = None,
    name: str | None = None,
    keep_partial: bool = False,
    **options: Any,
) -> IngestSummary:
    """Decode ``path`` into a new store at ``out`` (replaced only once complete).

    Raises:
        DustdataError: the recording is unreadable or yields no frame (nothing is written then).
    """
    path = Path(path)
    recording = check_name(name, "--name") if name is not None else _default_name(path)
    source = open_source(path, meta=meta, **options)
    with new_store(Path(out)) as tmp, Progress(f"ingest {recording}") as progress:
        with RecordingWriter(tmp, recording) as writer:
            for frame in _counted(source.frames(recording, keep_partial=keep_partial), progress, source):
                writer.add(frame)
            rows = writer.close()
        if not rows:
            raise _nothing_to_ingest(path, source, recording, keep_partial=keep_partial)
        write_frames(tmp, rows)
    starts = [row["t_start_ns"] for row in rows]
    ends = [row["t_end_ns"] for row in rows]
    return IngestSummary(
        store=Path(out),
        recording=recording,
        frames=len(rows),
        incomplete=sum(not row["complete"] for row in rows),
        points=sum(row["n_points"] for row in rows),
        duration_s=(max(ends) - min(starts)) / 1e9 if rows else 0.0,
    )
