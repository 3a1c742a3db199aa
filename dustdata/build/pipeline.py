"""``dustdata build``: a dataset config into a labeled, versioned store.

Per recording (one task each, run by :mod:`dustdata.build.executors`): frames
sliced and renumbered, echoes merged, distance filtered, pre-labeled against
the dust-free reference, manual labels applied on top, streamed into the
recording's partition. The main process skips recordings whose state shows
nothing changed (config hash, input sizes and times); a worker hashes the
inputs and rebuilds only when the fingerprint changed. At the end the main
process assembles ``frames.parquet`` and ``manifest.json`` in sorted order. Every file is
written under a temporary name and renamed, and a per-recording state file is
written last, so a killed build re-runs to the same bytes.

Output layout::

    frames.parquet, manifest.json, points/recording=<name>/part-00000.parquet,
    labels/ (manual labels, never touched), .state/<name>.json, .lock
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import shutil
import time
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dustdata import __version__
from dustdata.build.progress import progress_sink
from dustdata.dataset.config import RecordingConfig, SourceSpec, canonical_json, load_config
from dustdata.errors import BuildError, DustdataError
from dustdata.build.executors import default_jobs, run_tasks
from dustdata.frame import LABEL_DUST
from dustdata.dataset.labels import ManualLabels, label_files
from dustdata.dataset.manifest import RecordingSummary, TruthCounts, manifest_document, subset_summaries, write_manifest
from dustdata.progress import interactive
from dustdata.sources import BAG_SUFFIXES, open_source
from dustdata.steps.distance import filter_distance
from dustdata.steps.echoes import merge_echoes
from dustdata.steps.extract import select_frames
from dustdata.steps.prelabel import MovingReference, StaticReference, prelabel_moving, prelabel_static
from dustdata.dataset.store import PART_NAME, POINTS_DIR, RecordingWriter, write_frames
from dustdata.files import atomic_path
from dustdata.dataset.truth import TruthLookup

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Sequence

    from dustdata.dataset.config import DatasetConfig
    from dustdata.frame import Frame
    from dustdata.sources.base import Source

    SourceOpener = Callable[..., Source]

STATE_DIR = ".state"
LOCK_FILE = ".lock"


# --------------------------------------------------------------------------- tasks and outcomes


@dataclass(frozen=True, slots=True)
class RecordingTask:
    """Everything a worker needs to build one recording (picklable)."""

    recording: RecordingConfig
    out: Path
    force: bool = False
    opener: SourceOpener = open_source
    progress: Any = None


@dataclass(frozen=True, slots=True)
class RecordingOutcome:
    """A recording's result: its summary and frame rows, or the error that stopped it."""

    name: str
    summary: RecordingSummary | None
    rows: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None
    cached: bool = False
    seconds: float = 0.0

    @property
    def failed(self) -> bool:
        """True when the recording is not in the dataset."""
        return self.error is not None


@dataclass(frozen=True, slots=True)
class BuildResult:
    """What a build produced; :meth:`describe` is the table the CLI prints."""

    out: Path
    config: DatasetConfig
    outcomes: tuple[RecordingOutcome, ...]
    seconds: float

    @property
    def ok(self) -> bool:
        """True when every recording was built."""
        return not self.failed

    @property
    def failed(self) -> list[RecordingOutcome]:
        """Recordings that did not make it into the dataset."""
        return [outcome for outcome in self.outcomes if outcome.failed]

    @property
    def summaries(self) -> list[RecordingSummary]:
        """Summaries of the recordings in the dataset, by name."""
        return sorted(
            (outcome.summary for outcome in self.outcomes if outcome.summary is not None and not outcome.failed),
            key=lambda summary: summary.name,
        )

    def describe(self) -> str:
        """Per-subset table (recordings, point clouds, points, % dust, pre-label quality)."""
        header = ("subset", "kind", "recordings", "point clouds", "points", "% dust", "precision", "recall", "F1")
        lines = [header]
        totals = [0, 0, 0, 0]
        for subset in subset_summaries(self.config, self.summaries):
            truth = subset.truth
            lines.append(
                (
                    subset.name,
                    subset.kind,
                    str(subset.recordings),
                    str(subset.frames),
                    f"{subset.points:,}",
                    f"{subset.dust_percent:.2f}",
                    *_scores(truth),
                )
            )
            totals = [
                totals[0] + subset.recordings,
                totals[1] + subset.frames,
                totals[2] + subset.points,
                totals[3] + subset.dust,
            ]
        percent = 100.0 * totals[3] / totals[2] if totals[2] else 0.0
        lines.append(("total", "", str(totals[0]), str(totals[1]), f"{totals[2]:,}", f"{percent:.2f}", "", "", ""))
        widths = [max(len(line[column]) for line in lines) for column in range(len(header))]
        text = [
            "  ".join(
                cell.ljust(width) if column < 2 else cell.rjust(width)
                for column, (cell, width) in enumerate(zip(line, widths, strict=True))
            ).rstrip()
            for line in lines
        ]
        built = sum(1 for outcome in self.outcomes if not outcome.failed and not outcome.cached)
        cached = sum(1 for outcome in self.outcomes if outcome.cached)
        text.append(f"{self.out}: {built} recordings built, {cached} up to date, {len(self.failed)} failed")
        text.extend(f"failed: {outcome.name}: {outcome.error}" for outcome in self.failed)
        return "\n".join(text)


def _scores(truth: TruthCounts | None) -> tuple[str, str, str]:
    if truth is None:
        return ("", "", "")
    return tuple("n/a" if value is None else f"{value:.3f}" for value in (truth.precision, truth.recall, truth.f1))  # type: ignore[return-value]


# --------------------------------------------------------------------------- the build


def build_dataset(
    config_path: Path,
    out: Path,
    *,
    jobs: int | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    force: bool = False,
    fail_fast: bool = False,
    opener: SourceOpener = open_source,
) -> BuildResult:
    """Build (or bring up to date) the dataset of ``config_path`` in ``out``.

    Raises:
        ConfigError: the config is invalid.
        BuildError: another build holds ``out``.
    """
    started = time.monotonic()
    config = load_config(Path(config_path))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with _locked(out):
        _check_build_directory(out)
        (out / STATE_DIR).mkdir(exist_ok=True)  # marks out as a build directory before any partition
        _remove_temporaries(out)
        planned = [_plan(recording, out, opener, force=force) for recording in config.recordings]
        tasks = [item for item in planned if isinstance(item, RecordingTask)]
        workers = min(jobs or default_jobs(), max(len(tasks), 1)) if executor == "local" else jobs
        if executor != "local" or (workers or 1) > 1:
            # in parallel, biggest first: a long recording started last would leave the other workers idle
            tasks.sort(key=lambda task: -_input_bytes(task.recording))
        with progress_sink(
            enabled=bool(tasks) and interactive() and executor == "local", pool=(workers or 1) > 1
        ) as sink:
            tasks = [_with_progress(task, sink) for task in tasks]
            results = run_tasks(
                build_recording,
                tasks,
                executor=executor,
                jobs=workers,
                ray_address=ray_address,
                failed=lambda outcome: outcome.failed,
                fail_fast=fail_fast,
                error_result=_executor_failure,
            )
        by_name = {task.recording.name: result for task, result in zip(tasks, results, strict=True)}
        outcomes = tuple(
            item
            if isinstance(item, RecordingOutcome)
            else by_name[item.recording.name]
            or RecordingOutcome(item.recording.name, None, error="not built: the build stopped at the first failure")
            for item in planned
        )
        _assemble(out, config, outcomes)
    return BuildResult(out=out, config=config, outcomes=outcomes, seconds=time.monotonic() - started)


def _input_bytes(recording: RecordingConfig) -> int:
    """Size of the recording's raw input (its reference too): how long its task will take, roughly."""
    total = 0
    for path in {recording.source.path, recording.reference.path}:
        with suppress(OSError):
            files = sorted(path.rglob("*")) if path.is_dir() else [path]
            total += sum(file.stat().st_size for file in files if file.is_file())
    return total


def _executor_failure(task: RecordingTask, error: Exception) -> RecordingOutcome:
    """The outcome of a task the executor could not run (worker died, task not importable)."""
    return RecordingOutcome(task.recording.name, None, error=f"the executor could not run it: {_describe_error(error)}")


def _with_progress(task: RecordingTask, sink: Any) -> RecordingTask:
    return RecordingTask(task.recording, task.out, task.force, task.opener, sink)


@contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold an exclusive ``fcntl`` lock on ``out/.lock`` for the whole build."""
    path = out / LOCK_FILE
    with path.open("a+") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as error:
            raise BuildError(f"{out}: another build is writing here (lock {path} is held)") from error
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _check_build_directory(out: Path) -> None:
    """Refuse to take over a store that no build made (its partitions would be replaced)."""
    made_by_build = (out / STATE_DIR).is_dir() or (out / "manifest.json").is_file()
    if (out / POINTS_DIR).is_dir() and not made_by_build:
        raise BuildError(f"{out}: holds a store that dustdata build did not make; choose another --out")


def _remove_temporaries(out: Path) -> None:
    """Drop half-written files an interrupted build left (``.<name>.tmp-<id>``)."""
    for directory in (out, out / POINTS_DIR, out / STATE_DIR):
        if not directory.is_dir():
            continue
        candidates = [*directory.glob(".*.tmp-*"), *directory.glob("*/.*.tmp-*")]
        for path in sorted(candidates):
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                with suppress(FileNotFoundError):
                    path.unlink()


def _assemble(out: Path, config: DatasetConfig, outcomes: Sequence[RecordingOutcome]) -> None:
    """Drop partitions that are not part of this dataset, then write frames.parquet and the manifest."""
    keep = {outcome.name for outcome in outcomes if not outcome.failed}
    points = out / POINTS_DIR
    points.mkdir(exist_ok=True)
    for partition in sorted(points.glob("recording=*")):
        if partition.name.removeprefix("recording=") not in keep:
            shutil.rmtree(partition)
    state = out / STATE_DIR
    if state.is_dir():
        for path in sorted(state.glob("*.json")):
            if path.stem not in keep:
                path.unlink()
    rows = [row for outcome in outcomes if not outcome.failed for row in outcome.rows]
    write_frames(out, rows)
    summaries = [outcome.summary for outcome in outcomes if outcome.summary is not None and not outcome.failed]
    failed = [outcome.name for outcome in outcomes if outcome.failed]
    write_manifest(out, manifest_document(config, summaries, failed))


# --------------------------------------------------------------------------- planning


def _plan(
    recording: RecordingConfig, out: Path, opener: SourceOpener, *, force: bool
) -> RecordingTask | RecordingOutcome:
    """The cached outcome when nothing the recording depends on changed, else a task.

    The check here is cheap (file sizes and times, config hash) so that an
    up-to-date dataset is not re-opened; the worker does the full check by
    content hash before rebuilding.
    """
    previous = _read_state(out, recording.name)
    if not force and previous is not None and _unchanged(recording, out, previous):
        return _cached(recording.name, previous)
    return RecordingTask(recording=recording, out=out, force=force, opener=opener)


def _cached(name: str, state: dict[str, Any]) -> RecordingOutcome:
    return RecordingOutcome(name, RecordingSummary.from_json(state["summary"]), state["rows"], cached=True)


def _unchanged(recording: RecordingConfig, out: Path, state: dict[str, Any]) -> bool:
    """Same tool, same effective config, input files with the same size and mtime, partition in place."""
    if state.get("tool") != __version__ or state.get("effective_sha256") != recording.effective_sha256():
        return False
    stats: dict[str, Any] = state.get("stats", {})
    labels = {f"out:{path.relative_to(out).as_posix()}" for path in label_files(out, recording.name)}
    if labels != {key for key in stats if key.startswith("out:")}:
        return False
    for key, known in stats.items():
        root, relative = key.split(":", 1)
        path = (out if root == "out" else recording.config_dir) / relative
        try:
            status = path.stat()
        except OSError:
            return False
        if (status.st_size, status.st_mtime_ns) != (known["bytes"], known["mtime_ns"]):
            return False
    return _partition_intact(out, recording.name, state)


def _fingerprint(recording: RecordingConfig, inputs: list[dict[str, Any]]) -> str:
    document = {"tool": __version__, "effective": recording.effective(), "inputs": inputs}
    return hashlib.sha256(canonical_json(document).encode()).hexdigest()


@dataclass(frozen=True, slots=True)
class _Sources:
    """The opened sources of a recording and of its reference (the same object when shared)."""

    data: Source
    reference: Source

    @classmethod
    def open(cls, recording: RecordingConfig, opener: SourceOpener) -> _Sources:
        source, reference = recording.source, recording.reference
        data = opener(source.path, meta=source.meta, **source_options(recording, source))
        shared = (reference.path, reference.meta, reference.topics) == (source.path, source.meta, source.topics)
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


def _hash_inputs(
    files: Sequence[tuple[str, str, Path]], cached: dict[str, Any]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Hash inputs, reusing hashes of files whose size and mtime did not change."""
    inputs: list[dict[str, Any]] = []
    stats: dict[str, Any] = {}
    for root, relative, path in files:
        status = path.stat()
        key = f"{root}:{relative}"
        known = cached.get(key)
        if known and known["bytes"] == status.st_size and known["mtime_ns"] == status.st_mtime_ns:
            digest = known["sha256"]
        else:
            digest = _sha256(path)
        stats[key] = {"bytes": status.st_size, "mtime_ns": status.st_mtime_ns, "sha256": digest}
        inputs.append({"root": root, "path": relative, "bytes": status.st_size, "sha256": digest})
    return inputs, stats


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


def _state_path(out: Path, name: str) -> Path:
    return out / STATE_DIR / f"{name}.json"


def _read_state(out: Path, name: str) -> dict[str, Any] | None:
    path = _state_path(out, name)
    try:
        state: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return state


def _partition_intact(out: Path, name: str, state: dict[str, Any]) -> bool:
    part = out / POINTS_DIR / f"recording={name}" / PART_NAME
    return part.is_file() and part.stat().st_size == state.get("part_bytes")


def source_options(recording: RecordingConfig, spec: SourceSpec) -> dict[str, Any]:
    """Options for the source of ``spec``: topics and odometry settings, bags only."""
    path = spec.path
    if not (path.is_dir() or path.suffix.lower() in BAG_SUFFIXES):
        return {}
    options: dict[str, Any] = dict(spec.topics)
    params = recording.params
    for key in ("deskew", "time_source", "strict"):
        value = getattr(params, key)
        if value is not None:
            options[key] = value
    return options


def _describe_error(error: BaseException) -> str:
    if isinstance(error, DustdataError):
        return str(error)
    return f"{type(error).__name__}: {error}"


# --------------------------------------------------------------------------- the worker


def build_recording(task: RecordingTask) -> RecordingOutcome:
    """Build one recording into its partition; never raises for a bad recording."""
    started = time.monotonic()
    recording = task.recording
    try:
        previous = _read_state(task.out, recording.name)
        sources = _Sources.open(recording, task.opener)
        files = _input_files(recording, task.out, sources)
        inputs, stats = _hash_inputs(files, previous.get("stats", {}) if previous else {})
        fingerprint = _fingerprint(recording, inputs)
        if (
            not task.force
            and previous is not None
            and previous.get("fingerprint") == fingerprint
            and _partition_intact(task.out, recording.name, previous)
        ):
            # same content (e.g. a file touched): refresh the recorded stats, keep the partition
            _write_state(task.out, previous | {"stats": stats, "effective_sha256": recording.effective_sha256()})
            return _cached(recording.name, previous)
        summary = RecordingSummary(
            name=recording.name,
            subset=recording.subset,
            kind=recording.kind,
            fingerprint=fingerprint,
            effective_config_sha256=recording.effective_sha256(),
            inputs=inputs,
        )
        rows = _build(task, summary, stats, sources)
    except Exception as error:  # noqa: BLE001 - reported as this recording's failure
        return RecordingOutcome(recording.name, None, error=_describe_error(error))
    return RecordingOutcome(recording.name, summary, rows, seconds=time.monotonic() - started)


def _build(
    task: RecordingTask, summary: RecordingSummary, stats: dict[str, Any], sources: _Sources
) -> list[dict[str, Any]]:
    """Stream the recording through the steps into its partition; ``summary`` is filled in."""
    recording = task.recording
    params = recording.params
    method = params.prelabel.resolved_method(recording.kind)
    labeler = _reference_labeler(task, method, sources.reference)
    manual = ManualLabels.load(task.out, recording.name)
    truth = None if recording.truth is None else TruthLookup.load(recording.truth, recording.name)
    if truth is not None:
        summary.truth = TruthCounts()
    source = sources.data
    with RecordingWriter(task.out, recording.name) as writer:
        for frame in select_frames(source.frames(recording.name), recording.source.selection()):
            merged = merge_echoes(frame, params.echoes, params.echo_tolerance_mm)
            kept = filter_distance(merged, params.min_range_m, params.max_range_m, params.crop_box)
            labeled = labeler(kept)
            if truth is not None and summary.truth is not None:
                summary.truth.add(labeled.points["label"] == LABEL_DUST, truth.dust(labeled))
            final = manual.apply(labeled)
            summary.add(final)
            writer.add(final)
            if task.progress is not None:
                task.progress.put((recording.name, 1, final.n_points, source.progress_fraction(), False))
        rows = writer.close()
    if task.progress is not None:
        task.progress.put((recording.name, 0, 0, 1.0, True))
    state = {
        "tool": __version__,
        "fingerprint": summary.fingerprint,
        "effective_sha256": summary.effective_config_sha256,
        "part_bytes": (writer.partition / PART_NAME).stat().st_size,
        "stats": stats,
        "summary": summary.to_json(),
        "rows": rows,
    }
    _write_state(task.out, state)
    return rows


def _reference_labeler(task: RecordingTask, method: str, source: Source) -> Callable[[Frame], Frame]:
    """Build the reference model and return the frame labeler that uses it."""
    recording = task.recording
    params = recording.params
    spec = recording.reference
    frames = (
        filter_distance(frame, params.min_range_m, params.max_range_m, params.crop_box)
        for frame in select_frames(source.frames(recording.name), spec.selection())
    )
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
        return lambda frame: prelabel_static(frame, static, params.prelabel)
    moving = MovingReference.build(frames, params.prelabel)
    if len(moving.map_points) == 0:
        raise BuildError(f"recording {recording.name}: the reference map is empty (no reference frames or points)")
    return lambda frame: prelabel_moving(frame, moving, params.prelabel)


def _write_state(out: Path, state: dict[str, Any]) -> None:
    """Write a recording's state file last: its presence means the partition is complete."""
    path = _state_path(out, state["summary"]["name"])
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(state, sort_keys=True) + "\n", encoding="utf-8")


__all__ = ["BuildResult", "RecordingOutcome", "RecordingTask", "build_dataset", "build_recording"]
