"""``dustdata build``: a dataset config into a labeled, versioned store.

Per recording (one task each, run by :mod:`dustdata.build.executors`): frames
sliced and renumbered, echoes merged, distance filtered, pre-labeled against
the dust-free reference, manual labels applied on top, streamed into the
recording's partition. The main process skips recordings whose state shows
nothing changed (config hash, input sizes and times); a worker hashes the
inputs and rebuilds only when the fingerprint changed. Workers write under
temporary names; the main process, holding the lock, renames each finished
recording into place and writes its state file last (:mod:`dustdata.build.publish`),
so a killed build re-runs to the same bytes and a worker that outlives its build
changes nothing. A recording whose rebuild fails keeps its last good partition,
marked stale. At the end the main process assembles ``frames.parquet`` and
``manifest.json`` in sorted order, then writes the split manifests and the configured
exports (:mod:`dustdata.build.outputs`).

Output layout::

    frames.parquet, manifest.json, points/recording=<name>/part-00000.parquet,
    splits/<subset>/{train,val,test}.txt, splits/splits.json, exports/<format>/,
    labels/ (manual labels, never touched), .state/<name>.json, .state/_store.json, .lock
"""

from __future__ import annotations

import fcntl
import json
import shutil
import time
from concurrent.futures.process import BrokenProcessPool
from contextlib import AbstractContextManager, contextmanager, nullcontext, suppress
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dustdata.build import STATE_DIR
from dustdata.build.executors import default_jobs, run_tasks
from dustdata.build.hashes import hashing_ahead, input_paths
from dustdata.build.outputs import write_outputs
from dustdata.build.progress import progress_sink
from dustdata.build.publish import keep_last_good, publish
from dustdata.build.references import ReferenceCache
from dustdata.build.result import BuildResult, RecordingOutcome
from dustdata.build.state import (
    STORE_RECORD,
    cached_outcome,
    read_state,
    state_path,
    unchanged,
    write_store_record,
)
from dustdata.build.worker import RecordingTask, build_recording, describe_error, reference_settings
from dustdata.dataset.config import RecordingConfig, load_config
from dustdata.dataset.label_keys import migrate_label_files
from dustdata.dataset.manifest import manifest_document, write_manifest
from dustdata.dataset.splits import SplitPlan, Splits, split_build
from dustdata.dataset.store import POINTS_DIR, write_frames
from dustdata.errors import BuildError
from dustdata.files import claim_folder, temporary_sibling
from dustdata.progress import interactive
from dustdata.sources import open_source

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence

    from dustdata.build.outputs import ExportWriter
    from dustdata.dataset.config import DatasetConfig
    from dustdata.sources.base import Source

    SourceOpener = Callable[..., Source]

LOCK_FILE = ".lock"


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
    exporters: Mapping[str, ExportWriter] | None = None,
) -> BuildResult:
    """Build (or bring up to date) the dataset of ``config_path`` in ``out``.

    ``exporters`` maps the export formats the config may name to their writers
    (:data:`dustdata.views.exports.EXPORTERS`).

    Raises:
        ConfigError: the config is invalid.
        BuildError: another build holds ``out``, or the config names an export without a writer.
    """
    started = time.monotonic()
    config = load_config(Path(config_path))
    out = Path(out)
    claim_folder(out, "build", adopt=_made_by_build)
    with _locked(out) as share_lock:
        (out / STATE_DIR).mkdir(exist_ok=True)  # marks out as a build directory before any partition
        _remove_temporaries(out)
        migrate_label_files(out)  # frame-keyed manual labels, mapped with the frames they were made on
        planned = [_plan(recording, out, opener, force=force) for recording in config.recordings]
        tasks = [item for item in planned if isinstance(item, RecordingTask)]
        workers = min(jobs or default_jobs(), max(len(tasks), 1)) if executor == "local" else jobs
        shared = ahead = None
        if executor != "local" or (workers or 1) > 1:
            shared = temporary_sibling(out / STATE_DIR / "references")  # removed with the other temporaries
            tasks = _scheduled(tasks, shared, workers or default_jobs())
        if executor == "local" and (workers or 1) > 1:
            ahead = temporary_sibling(out / STATE_DIR / "hashes")
            tasks = [replace(task, hash_folder=ahead) for task in tasks]
        with (
            progress_sink(
                enabled=bool(tasks) and interactive() and executor == "local", pool=(workers or 1) > 1
            ) as sink,
            _removed_after(shared),
            _removed_after(ahead),
            _hashed_ahead(ahead, tasks, workers or 1) as stop_hashing_ahead,
        ):
            tasks = [_with_progress(task, sink) for task in tasks]
            results = run_tasks(
                partial(build_recording, references=ReferenceCache()),  # reused in-process (one job)
                tasks,
                executor=executor,
                jobs=workers,
                ray_address=ray_address,
                failed=lambda outcome: outcome.failed,
                fail_fast=fail_fast,
                on_result=partial(_published, out, stop_hashing_ahead),
                error_result=_executor_failure,
            )
        by_name = {task.recording.name: result for task, result in zip(tasks, results, strict=True)}
        outcomes = tuple(
            keep_last_good(out, recording, _outcome(item, by_name))
            for recording, item in zip(config.recordings, planned, strict=True)
        )
        _assemble(out, config, outcomes)
        share_lock()  # the store is complete: exports read it under a shared lock, as any reader
        notes = write_outputs(out, config, exporters, _counted_dust(outcomes))
    return BuildResult(
        out=out, config=config, outcomes=outcomes, seconds=time.monotonic() - started, notes=tuple(notes)
    )


def split_dataset(out: Path, config_path: Path | None = None, **overrides: Any) -> Splits:
    """``dustdata split``: re-split a build, holding its lock.

    The targets and ``[splits]`` come from ``config_path``, else from the build's
    ``splits/splits.json``; ``overrides`` (``granularity``, ``segment_s``, ``guard_s``) replace settings.

    Raises:
        BuildError: ``out`` is not a build folder, or another build holds it.
        SplitError: no config and no splits file, or the split leaks.
    """
    out = Path(out)
    if not (out / STATE_DIR).is_dir():
        raise BuildError(f"{out}: not a build folder (no {STATE_DIR}/ of dustdata build)")
    plan = SplitPlan.from_config(load_config(config_path)) if config_path else SplitPlan.from_splits_file(out)
    plan = plan.overridden(**overrides)
    with _locked(out):
        return split_build(out, plan)


def _outcome(item: RecordingTask | RecordingOutcome, by_name: dict[str, RecordingOutcome | None]) -> RecordingOutcome:
    """A planned recording's outcome: cached, built, failed, or not run after a failure."""
    if isinstance(item, RecordingOutcome):
        return item
    name = item.recording.name
    return by_name[name] or RecordingOutcome(name, None, error="not built: the build stopped at the first failure")


def _scheduled(tasks: list[RecordingTask], shared: Path, workers: int) -> list[RecordingTask]:
    """The tasks for a pool, biggest first, those whose moving reference others use too sharing it in ``shared``.

    Biggest first: a long recording started last would leave the other workers idle.
    A shared reference counts towards the first of its recordings only (the others
    load it), and none of those others is among the ``workers`` tasks that start the
    pool: a worker that started with one would wait, idle, while the first builds the map.
    """
    users: dict[str, list[int]] = {}
    for index, task in enumerate(tasks):
        recording = task.recording
        if recording.reference.path != recording.source.path and _maps(recording):
            users.setdefault(_map_settings(recording), []).append(index)
    later = {index for indices in users.values() if len(indices) > 1 for index in indices[1:]}
    sharing = {index for indices in users.values() if len(indices) > 1 for index in indices}
    if sharing:
        shared.mkdir(parents=True, exist_ok=True)
    sized = [
        (-_input_bytes(task.recording, with_reference=index not in later), index, task)
        for index, task in enumerate(tasks)
    ]
    order = [index for _, index, _ in sorted(sized)]
    starting = [index for index in order if index not in later][:workers]
    order = starting + [index for index in order if index not in starting]
    return [replace(tasks[index], reference_folder=shared) if index in sharing else tasks[index] for index in order]


def _map_settings(recording: RecordingConfig) -> str:
    """What makes two recordings' reference maps one: the worker's key with the path for the files."""
    return json.dumps([str(recording.reference.path.resolve()), reference_settings(recording)], sort_keys=True)


def _maps(recording: RecordingConfig) -> bool:
    """Whether the recording is labeled against a reference map (the model workers can share)."""
    return recording.params.prelabel.resolved_method(recording.kind) == "map"


def _hashed_ahead(
    folder: Path | None, tasks: Sequence[RecordingTask], workers: int
) -> AbstractContextManager[Callable[[], None]]:
    """Hash :func:`ahead_paths` while the pool starts (:mod:`dustdata.build.hashes`); yields what stops it."""
    if folder is None:
        return nullcontext(lambda: None)
    return hashing_ahead(folder, ahead_paths(tasks, workers))


def ahead_paths(tasks: Sequence[RecordingTask], workers: int) -> list[Path]:
    """The raw input files the build process hashes ahead for a pool of ``workers``: the later tasks', last first.

    Only of tasks with nothing recorded to compare with (first or forced builds), whose
    workers hash every input; none of the files of the ``workers`` tasks that start the
    pool, which their workers hash at once.
    """

    def files(recordings: Iterable[RecordingConfig]) -> list[Path]:
        return [
            path
            for recording in recordings
            for root in (recording.source.path, recording.reference.path)
            for path in input_paths(root)
        ]

    later = [
        task.recording
        for task in tasks[workers:]
        if task.force or not state_path(task.out, task.recording.name).is_file()
    ]
    starting = set(files(task.recording for task in tasks[:workers]))
    return [path for path in dict.fromkeys(files(reversed(later))) if path not in starting]


def _published(out: Path, stop_hashing_ahead: Callable[[], None], outcome: RecordingOutcome) -> RecordingOutcome:
    """Publish a finished recording; hashing ahead stops: the pool starts the tasks it hashed for from now on."""
    stop_hashing_ahead()
    return publish(out, outcome)


@contextmanager
def _removed_after(folder: Path | None) -> Iterator[None]:
    """Remove ``folder`` (the build's own temporary) when the block ends, however it ends."""
    try:
        yield
    finally:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)


def _input_bytes(recording: RecordingConfig, *, with_reference: bool = True) -> int:
    """Size of the recording's raw input (its reference too): how long its task will take, roughly."""
    total = 0
    for path in {recording.source.path, recording.reference.path} if with_reference else {recording.source.path}:
        with suppress(OSError):
            files = sorted(path.rglob("*")) if path.is_dir() else [path]
            total += sum(file.stat().st_size for file in files if file.is_file())
    return total


def _executor_failure(task: RecordingTask, error: Exception) -> RecordingOutcome:
    """The outcome of a task the executor could not run (worker died, task not importable)."""
    if isinstance(error, BrokenProcessPool):
        reason = "its worker process died (killed, or out of memory?)"
    else:
        reason = f"the executor could not run it: {describe_error(error)}"
    return RecordingOutcome(task.recording.name, None, error=reason)


def _with_progress(task: RecordingTask, sink: Any) -> RecordingTask:
    return replace(task, progress=sink)


@contextmanager
def _locked(out: Path) -> Iterator[Callable[[], None]]:
    """Hold an exclusive ``fcntl`` lock on ``out/.lock`` for the whole build.

    Yields a function that turns it into a shared lock: once the store is complete, the exports
    read it as every reader does (under a shared lock), and another build still cannot start.
    """
    path = out / LOCK_FILE
    with path.open("a+") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as error:
            raise BuildError(f"{out}: another build is writing here (lock {path} is held)") from error
        try:
            yield lambda: fcntl.flock(handle.fileno(), fcntl.LOCK_SH)
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _made_by_build(out: Path) -> bool:
    """A build folder from before output folders were marked: it has build state or a manifest."""
    return (out / STATE_DIR).is_dir() or (out / "manifest.json").is_file()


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
    """Drop partitions that are not part of this dataset, then write frames.parquet and the manifest.

    A recording is part of it when built, up to date, or kept stale from its last good
    build; partitions of recordings gone from the config are dropped, and so are
    temporary files that workers which died left behind.
    """
    _remove_temporaries(out)
    keep = {outcome.name for outcome in outcomes if outcome.included}
    points = out / POINTS_DIR
    points.mkdir(exist_ok=True)
    for partition in sorted(points.glob("recording=*")):
        if partition.name.removeprefix("recording=") not in keep:
            shutil.rmtree(partition)
    state = out / STATE_DIR
    if state.is_dir():
        for path in sorted(state.glob("*.json")):
            if path.stem not in keep and path.name != STORE_RECORD:
                path.unlink()
    rows = [row for outcome in outcomes if outcome.included for row in outcome.rows]
    write_frames(out, rows)
    summaries = [outcome.summary for outcome in outcomes if outcome.summary is not None]
    failed = [outcome.name for outcome in outcomes if outcome.failed]
    stale = {outcome.name: outcome.error for outcome in outcomes if outcome.stale and outcome.error is not None}
    write_manifest(out, manifest_document(config, summaries, failed, stale))
    write_store_record(out)


def _counted_dust(outcomes: Sequence[RecordingOutcome]) -> dict[str, tuple[str, dict[int, int]]]:
    """Dust per frame of the recordings this build wrote, as their workers counted it: the split reads no point file."""
    return {
        outcome.name: (
            outcome.summary.fingerprint,
            {row["frame"]: dust for row, dust in zip(outcome.rows, outcome.dust, strict=True)},
        )
        for outcome in outcomes
        if outcome.summary is not None and not outcome.failed and len(outcome.dust) == len(outcome.rows) > 0
    }


def _plan(
    recording: RecordingConfig, out: Path, opener: SourceOpener, *, force: bool
) -> RecordingTask | RecordingOutcome:
    """The cached outcome when nothing the recording depends on changed, else a task.

    The check here is cheap (file sizes and times, config hash) so that an
    up-to-date dataset is not re-opened; the worker does the full check by
    content hash before rebuilding.
    """
    previous = read_state(out, recording.name)
    if not force and previous is not None and unchanged(recording, out, previous):
        return cached_outcome(recording.name, previous)
    return RecordingTask(recording=recording, out=out, force=force, opener=opener)
