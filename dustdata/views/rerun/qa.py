"""``dustdata qa``: a build's recordings as one Rerun recording, to an .rrd file or a viewer.

The store is read one recording at a time, frame by frame (``store.iter_frames``); every
frame is logged as it is read and then forgotten. An .rrd is written under a temporary name
and renamed when complete; an existing path is overwritten only when it is a Rerun file.
Nothing logged carries wall-clock time (Rerun's ``log_time`` and ``log_tick`` timelines are
off, the recording id follows from the build and the selection); Rerun still stamps its own
row ids. An .rrd is tied to the Rerun version that wrote it: the Parquet store stays the source
of truth and an .rrd is remade from it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING

import rerun as rr

from dustdata.errors import OutputError
from dustdata.files import atomic_path
from dustdata.views.rerun.classes import CLASSES
from dustdata.views.rerun.cues import CUE_CLASSES
from dustdata.views.rerun.layout import blueprint
from dustdata.views.rerun.logger import RecordingLogger
from dustdata.views.rerun.reading import read_ahead, selected_frames
from dustdata.views.rerun.reference import build_model

if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path

    from dustdata.views.rerun.selection import Selection

APPLICATION_ID = "dustdata-qa"
#: Every Rerun file (.rrd, .rbl) starts with these bytes and a format digit.
RRD_MAGIC = b"RRF"


@dataclass(frozen=True, slots=True)
class QaSummary:
    """What a call showed and, for an .rrd, how large it is."""

    recordings: int
    frames: int
    out: Path | None = None
    rrd_bytes: int = 0

    def describe(self) -> str:
        """One line for the terminal."""
        shown = f"{self.recordings} recording(s), {self.frames} frame(s)"
        if self.out is None:
            return f"logged {shown}"
        per_frame = self.rrd_bytes / max(self.frames, 1)
        return f"wrote {self.out}: {shown}, {self.rrd_bytes / 1e6:.1f} MB ({per_frame / 1e3:.0f} kB per frame)"


def check_rrd_target(path: Path) -> None:
    """Refuse an .rrd path that is a folder, has another suffix, or is a file Rerun did not write.

    Raises:
        OutputError: ``path`` cannot be (over)written with an .rrd.
    """
    if path.suffix != ".rrd":
        raise OutputError(f"{path}: an .rrd file name must end in .rrd")
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; give the path of an .rrd file")
    if path.exists():
        try:
            with path.open("rb") as existing:
                head = existing.read(len(RRD_MAGIC) + 1)
        except OSError as error:
            raise OutputError(f"{path}: cannot read it: {error.strerror or error}") from error
        if not (head.startswith(RRD_MAGIC) and head[len(RRD_MAGIC) :].isdigit()):
            raise OutputError(f"{path}: exists and is not a Rerun .rrd file; give another path (nothing was changed)")


def _stream(selection: Selection) -> rr.RecordingStream:
    """A recording stream that adds no wall-clock time of its own accord."""
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=selection.recording_id, send_properties=False)
    stream.set_log_time_enabled(False)
    stream.set_log_tick_enabled(False)
    return stream


def log_selection(stream: rr.RecordingStream, selection: Selection) -> None:
    """Log everything the selection shows into ``stream``."""
    stream.send_recording_name(selection.build.resolve().name)
    with_cues = any(recording.has_cue for recording in selection.recordings)
    stream.log("/", rr.AnnotationContext([*CLASSES, *(CUE_CLASSES if with_cues else ())]), static=True, strict=True)
    for recording in selection.recordings:
        logger = RecordingLogger(stream, recording, selection.epoch_time)
        logger.log_poses()
        # the frames are logged as the reference model pulls them: one read of the recording
        model = build_model(
            recording.kind,
            (logger.log_frame(frame) for frame in read_ahead(selected_frames(selection.build, recording))),
        )
        model.log(stream, logger.entities)
        logger.log_series()


def write_rrd(selection: Selection, out: Path) -> QaSummary:
    """Write the selection to the .rrd file ``out`` (atomically).

    Raises:
        OutputError: ``out`` exists and is not a Rerun file, or is not an .rrd path.
    """
    check_rrd_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out) as tmp:
        stream = _stream(selection)
        try:
            stream.save(tmp, default_blueprint=blueprint(selection))
            log_selection(stream, selection)
            stream.flush()
        finally:
            stream.disconnect()  # finishes the file (its footer) before it is renamed
    return QaSummary(len(selection.recordings), selection.n_frames, out, out.stat().st_size)


def spawn_viewer(selection: Selection) -> QaSummary:
    """Start a Rerun viewer and stream the selection to it."""
    stream = _stream(selection)
    stream.spawn(default_blueprint=blueprint(selection))
    try:
        log_selection(stream, selection)
        stream.flush()
    finally:
        stream.disconnect()
    return QaSummary(len(selection.recordings), selection.n_frames)


def serve(selection: Selection, announce: Callable[[str], None]) -> None:
    """Serve the selection over gRPC (``rerun --connect URI``) until interrupted."""
    stream = _stream(selection)
    uri = stream.serve_grpc(default_blueprint=blueprint(selection))
    announce(f"serving at {uri} (open it with: rerun --connect {uri}); Ctrl-C stops")
    try:
        log_selection(stream, selection)
        stream.flush()
        threading.Event().wait()
    finally:
        stream.disconnect()
