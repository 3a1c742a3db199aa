"""One recording's build task, run in a worker: sources opened, frames through the steps, partition written.

The worker writes the point file under a temporary name and hands it back with the
state to record; the build process publishes both (:mod:`dustdata.build.publish`).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dustdata import __version__
from dustdata.build.hashes import through_folder
from dustdata.build.references import ReferenceCache, shared_sha256
from dustdata.build.result import RecordingOutcome, Staged
from dustdata.build.state import (
    cached_outcome,
    hash_inputs,
    read_state,
    record_partition,
    recording_fingerprint,
    verify_partition,
    worker_fields,
)
from dustdata.dataset.integrity import file_sha256
from dustdata.dataset.labels import ManualLabels, label_files
from dustdata.dataset.manifest import RecordingSummary, TruthCounts
from dustdata.dataset.store import RecordingWriter
from dustdata.dataset.truth import TruthLookup
from dustdata.errors import BuildError, DustdataError
from dustdata.frame import LABEL_DUST
from dustdata.sources import BAG_SUFFIXES, open_source
from dustdata.steps.distance import filter_distance
from dustdata.steps.echoes import echo_mask
from dustdata.steps.extract import continues_after
from dustdata.steps.temporal import TemporalFeatures

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from dustdata.dataset.config import RecordingConfig, SourceSpec
    from dustdata.frame import Frame
    from dustdata.sources.base import Source

    SourceOpener = Callable[..., Source]


@dataclass(frozen=True, slots=True)
class RecordingTask:
    """Everything a worker needs to build one recording (picklable)."""

    recording: RecordingConfig
    out: Path
    force: bool = False
    opener: SourceOpener = open_source
    progress: Any = None
    #: where workers share the reference model other recordings of this build use too (None: not shared)
    reference_folder: Path | None = None
    #: where the build process leaves input hashes it worked out ahead (:mod:`dustdata.build.hashes`)
    hash_folder: Path | None = None


@dataclass(frozen=True, slots=True)
class _Sources:
    """The opened sources of a recording and of its reference (the same object when shared)."""

    data: Source
    reference: Source

    @classmethod
    def open(cls, recording: RecordingConfig, opener: SourceOpener) -> _Sources:
        source, reference = recording.source, recording.reference
        data = opener(source.path, meta=source.meta, **source_options(recording, source))
        shared = (reference.path, reference.meta, reference.topics, reference.sensor) == (
            source.path,
            source.meta,
            source.topics,
            source.sensor,
        )
        if shared:
            return cls(data, data)
        return cls(data, opener(reference.path, meta=reference.meta, **source_options(recording, reference)))


def _input_files(recording: RecordingConfig, out: Path, sources: _Sources) -> list[tuple[str, str, Path]]:
    """(root, relative path, path) of every file the recording's output depends on."""
    files: list[tuple[str, str, Path]] = []
    for source in {id(sources.data): sources.data, id(sources.reference): sources.reference}.values():
        files.extend(("config", recording.relative(path) or "", Path(path)) for path in source.input_files())
    if recording.truth is not None:
        files.append(("config", recording.relative(recording.truth) or "", recording.truth))
    files.extend(("out", path.relative_to(out).as_posix(), path) for path in label_files(out, recording.name))
    unique = {(root, relative): path for root, relative, path in files}
    return [(root, relative, unique[(root, relative)]) for root, relative in sorted(unique)]


def _sha256(task: RecordingTask, sources: _Sources, references: ReferenceCache | None) -> Callable[[Path], str]:
    """How to hash the recording's inputs: a shared reference's files through the task's folder or ``references``.

    Either way read once: by the first worker that needs them, or in this process's first recording against them.
    Any file the build process hashed ahead is not read at all.
    """
    hashed: Callable[[Path], str]
    if sources.reference is sources.data:
        hashed = file_sha256
    elif task.reference_folder is not None:
        hashed = shared_sha256(task.reference_folder, sources.reference.input_files())
    else:
        hashed = file_sha256 if references is None else references.sha256(sources.reference.input_files())
    return through_folder(task.hash_folder, hashed)


def source_options(recording: RecordingConfig, spec: SourceSpec) -> dict[str, Any]:
    """Options for the source of ``spec``: the sensor serial when given; topics and odometry settings, bags only."""
    path = spec.path
    options: dict[str, Any] = {} if spec.sensor is None else {"sensor": spec.sensor}
    if not (path.is_dir() or path.suffix.lower() in BAG_SUFFIXES):
        return options
    options |= dict(spec.topics)
    params = recording.params
    for key in ("deskew", "time_source", "strict"):
        value = getattr(params, key)
        if value is not None:
            options[key] = value
    return options


def describe_error(error: BaseException) -> str:
    """One line for a recording's failure: our errors as they are, others with their type."""
    if isinstance(error, DustdataError):
        return str(error)
    return f"{type(error).__name__}: {error}"


def build_recording(task: RecordingTask, references: ReferenceCache | None = None) -> RecordingOutcome:
    """Build one recording into a staged point file; never raises for a bad recording.

    ``references``: moving reference maps built by earlier tasks of this process, reused
    by recordings with the same reference.
    """
    started = time.monotonic()
    recording = task.recording
    try:
        previous = read_state(task.out, recording.name)
        recording.check_inputs()
        sources = _Sources.open(recording, task.opener)
        files = _input_files(recording, task.out, sources)
        cached_stats = previous.get("stats", {}) if previous else {}
        if task.force or previous is None:
            # Nothing to compare the hashes with: hash beside the build, on a second thread
            # (hashing releases the GIL), rather than before it.
            with ThreadPoolExecutor(max_workers=1, thread_name_prefix="dustdata-hash") as hashing:
                hashed = hashing.submit(hash_inputs, files, cached_stats, _sha256(task, sources, references))
                summary = _summary(recording, fingerprint="", inputs=[])
                written = _build(task, summary, sources, references)
                with _dropped_on_error(written.part):
                    inputs, stats = hashed.result()
            summary.fingerprint, summary.inputs = recording_fingerprint(recording, inputs), inputs
            return _built(recording, summary, written, _state(summary, written.part, stats), started)
        inputs, stats = hash_inputs(files, cached_stats, _sha256(task, sources, references))
        fingerprint = recording_fingerprint(recording, inputs)
        if previous.get("fingerprint") == fingerprint and verify_partition(task.out, recording.name, previous):
            # same content (e.g. a file touched): refresh the recorded stats, keep the partition
            refreshed = worker_fields(previous) | {"stats": stats, "effective_sha256": recording.effective_sha256()}
            return cached_outcome(recording.name, previous, Staged(refreshed))
        summary = _summary(recording, fingerprint=fingerprint, inputs=inputs)
        written = _build(task, summary, sources, references)
        return _built(recording, summary, written, _state(summary, written.part, stats), started)
    except Exception as error:  # noqa: BLE001 - reported as this recording's failure
        return RecordingOutcome(recording.name, None, error=describe_error(error))


def _summary(recording: RecordingConfig, *, fingerprint: str, inputs: list[dict[str, Any]]) -> RecordingSummary:
    """An empty summary of ``recording``, filled in by :func:`_build`."""
    return RecordingSummary(
        name=recording.name,
        subset=recording.subset,
        kind=recording.kind,
        fingerprint=fingerprint,
        effective_config_sha256=recording.effective_sha256(),
        inputs=inputs,
    )


@contextmanager
def _dropped_on_error(part: Path) -> Iterator[None]:
    """Remove the staged point file ``part`` when the block fails: the recording is not built."""
    try:
        yield
    except BaseException:
        part.unlink(missing_ok=True)
        raise


def _state(summary: RecordingSummary, part: Path, stats: dict[str, Any]) -> Staged:
    """The staged point file with the state to record for it."""
    with _dropped_on_error(part):
        files = record_partition(part, summary.name)
    state = {
        "tool": __version__,
        "fingerprint": summary.fingerprint,
        "effective_sha256": summary.effective_config_sha256,
        "files": files,
        "stats": stats,
    }
    return Staged(state, part)


@dataclass(frozen=True, slots=True)
class _Written:
    """A recording streamed into its staged point file: the file, its frame rows, each row's dust points."""

    part: Path
    rows: list[dict[str, Any]]
    dust: tuple[int, ...]


def _built(
    recording: RecordingConfig, summary: RecordingSummary, written: _Written, staged: Staged, started: float
) -> RecordingOutcome:
    seconds = time.monotonic() - started
    return RecordingOutcome(recording.name, summary, written.rows, seconds=seconds, staged=staged, dust=written.dust)


def _build(
    task: RecordingTask, summary: RecordingSummary, sources: _Sources, references: ReferenceCache | None = None
) -> _Written:
    """Stream the recording through the steps into a staged point file; ``summary`` is filled in."""
    recording = task.recording
    params = recording.params
    method = params.prelabel.resolved_method(recording.kind)
    reference_frames, data_frames = _passes(recording, sources)
    labeler = _reference_labeler(
        task,
        method,
        reference_frames,
        ReferenceCache() if references is None else references,
        _reference_key(recording, sources),
    )
    manual = ManualLabels.load(task.out, recording.name)
    truth = None if recording.truth is None else TruthLookup.load(recording.truth, recording.name)
    if truth is not None:
        summary.truth = TruthCounts()
    source = sources.data
    temporal = TemporalFeatures(params.temporal)  # frames pass through unless the config asks for them
    dust: list[int] = []  # per written frame, as frames.parquet's rows: the split counts these
    with RecordingWriter(task.out, recording.name) as writer:
        for frame in data_frames():
            merged = echo_mask(frame, params.echoes, params.echo_tolerance_mm)
            kept = filter_distance(frame, params.min_range_m, params.max_range_m, params.crop_box, merged)
            labeled = labeler(kept)
            if truth is not None and summary.truth is not None:
                summary.truth.add(labeled.points["label"] == LABEL_DUST, *truth.classify(labeled))
            final = temporal(manual.apply(labeled))
            dust.append(summary.add(final))
            writer.add(final)
            if task.progress is not None:
                task.progress.put((recording.name, 1, final.n_points, source.progress_fraction(), False))
        part = writer.finish()
        manual.warn_unmatched()
        if task.progress is not None:
            task.progress.put((recording.name, 0, 0, 1.0, True))
    return _Written(part, writer.rows, tuple(dust))


class _CompleteCount:
    """Passes a source's frames through, counting the complete ones (what frame selections count)."""

    def __init__(self, frames: Iterator[Frame]) -> None:
        self.frames = frames
        self.count = 0

    def __iter__(self) -> Iterator[Frame]:
        return self

    def __next__(self) -> Frame:
        frame = next(self.frames)
        self.count += frame.complete
        return frame


def _passes(recording: RecordingConfig, sources: _Sources) -> tuple[Iterator[Frame], Callable[[], Iterator[Frame]]]:
    """The reference's selected frames, and a function that gives the data's once the reference is built.

    When the reference is the data's own source and ends where the data starts
    (``reference = { frames = "0:20" }``, ``frames = "20:"``), the data goes on from
    the reference's pass instead of decoding the reference's frames again.
    """
    name, reference, data = recording.name, recording.reference, recording.source
    if sources.reference is not sources.data or not continues_after(reference.selection(), data.selection()):
        return reference.select(sources.reference.frames(name)), lambda: data.select(sources.data.frames(name))
    stream = _CompleteCount(iter(sources.data.frames(name)))
    return reference.select(stream), lambda: data.select(stream, skipped=stream.count)


def _reference_labeler(
    task: RecordingTask, method: str, selected: Iterator[Frame], references: ReferenceCache, key: str | None
) -> Callable[[Frame], Frame]:
    """Build the reference model from its ``selected`` frames and return the frame labeler that uses it.

    A moving reference map is taken from ``references`` when built there before for
    ``key``, or from the task's ``reference_folder`` when another worker built it
    (``selected`` is then not read), and kept there otherwise.
    """
    # the labelers import scipy: loaded where a recording is labeled (the pool's fork server
    # preloads them), not in a build process that only hands out tasks
    from dustdata.steps.prelabel.moving import MovingReference, prelabel_moving  # noqa: PLC0415
    from dustdata.steps.prelabel.moving_cues import SolidObjects  # noqa: PLC0415
    from dustdata.steps.prelabel.static import StaticLabeler, StaticReference  # noqa: PLC0415

    recording = task.recording
    params = recording.params
    frames = (filter_distance(frame, params.min_range_m, params.max_range_m, params.crop_box) for frame in selected)
    if method == "range_image":
        try:
            static = StaticReference.build(frames, params.prelabel)
        except ValueError as error:
            raise BuildError(f"recording {recording.name}: the reference selects no frames") from error
        if not static.return_fraction.any():
            raise BuildError(
                f"recording {recording.name}: the reference has no returns with a (ring, column) pixel; "
                'an unorganized cloud needs prelabel.method = "map"'
            )
        return StaticLabeler(static, params.prelabel)  # stateful: one per recording, frames in order
    moving = references.get_or_build(
        key, lambda: MovingReference.build(frames, params.prelabel), MovingReference, task.reference_folder
    )
    if len(moving.map_points) == 0:
        raise BuildError(f"recording {recording.name}: the reference map is empty (no reference frames or points)")
    solid = SolidObjects(params.prelabel)  # remembers the recording's previous sweeps: frames in order
    return lambda frame: prelabel_moving(frame, moving, params.prelabel, solid)


def _reference_key(recording: RecordingConfig, sources: _Sources) -> str | None:
    """What the recording's reference model depends on, as a key; None when it must be built here.

    A reference read from the data's own source is not shared (its pass may be the
    start of the data's stream). The key: the reference's files (path, size, change
    time in ns: the cache lives for one build process, and a first build hashes its
    inputs beside the build, after this), its frame selection and source options, the
    range filter and the pre-label parameters.
    """
    if sources.reference is sources.data:
        return None
    files = []
    for path in sources.reference.input_files():
        resolved = Path(path).resolve()
        status = resolved.stat()
        files.append((str(resolved), status.st_size, status.st_mtime_ns, status.st_ctime_ns))
    return json.dumps([__version__, files, reference_settings(recording)], sort_keys=True)


def reference_settings(recording: RecordingConfig) -> list[Any]:
    """What the reference model depends on besides its files: frame selection, source options, ranges, pre-label."""
    params, spec = recording.params, recording.reference
    options = {key: repr(value) for key, value in source_options(recording, spec).items()}
    return [spec.frames, options, params.min_range_m, params.max_range_m, repr(params.crop_box), repr(params.prelabel)]
