"""Where a ``dustdata build --jobs 1`` spends its CPU time, step by step: run as a script, prints JSON.

Wraps the steps the worker calls (open sources, decode, align, merge, filter,
pre-label, truth, write, input hashing) with timers that charge the main
thread's CPU time to the innermost step running, so nested steps are not
counted twice. The Parquet encoding the store's writer does on its second
thread is "write (encoder thread)", input hashing on a thread of its own (a
first build) "hash inputs (hash thread)"; CPU of other threads (pyarrow's,
numba's) is "other threads". The imports made before the build starts are "imports";
what no step claims (config, state, lazy imports) is "other". One process, the
recordings one after the other, so the steps add up to the process's CPU time
(``cpu_s``) after start-up; ``wall_s`` is beside it. CPU, not wall, because the
machine is shared: someone else's load stretches wall time, not CPU time.

Usage: python benchmarks/step_profile.py CONFIG OUT
"""

from __future__ import annotations

import functools
import importlib
import json
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from types import ModuleType


class Stopwatch:
    """Exclusive time per step: entering a step pauses the one it runs inside."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[str] = []
        self._since = time.thread_time()

    def _switch(self) -> None:
        now = time.thread_time()
        if self._stack:
            step = self._stack[-1]
            self.seconds[step] = self.seconds.get(step, 0.0) + now - self._since
        self._since = now

    def enter(self, step: str) -> None:
        self._switch()
        self._stack.append(step)

    def leave(self) -> None:
        self._switch()
        self._stack.pop()

    def call(self, step: str, function: Callable[..., Any]) -> Callable[..., Any]:
        """``function`` timed as ``step``."""

        @functools.wraps(function)
        def timed(*args: Any, **kwargs: Any) -> Any:
            self.enter(step)
            try:
                return function(*args, **kwargs)
            finally:
                self.leave()

        return timed

    def generator(self, step: str, function: Callable[..., Iterator[Any]]) -> Callable[..., Iterator[Any]]:
        """A generator function whose every resumption is timed as ``step``."""

        @functools.wraps(function)
        def timed(*args: Any, **kwargs: Any) -> Iterator[Any]:
            iterator = function(*args, **kwargs)
            while True:
                self.enter(step)
                try:
                    item = next(iterator)
                except StopIteration:
                    return
                finally:
                    self.leave()
                yield item

        return timed

    def off_thread(self, step: str, function: Callable[..., Any], thread: str = "encoder") -> Callable[..., Any]:
        """``function`` timed as ``step`` in the main thread, as ``step (<thread> thread)`` elsewhere."""
        main = threading.main_thread()

        @functools.wraps(function)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if threading.current_thread() is main:
                return self.call(step, function)(*args, **kwargs)
            started = time.thread_time()
            try:
                return function(*args, **kwargs)
            finally:
                bucket = f"{step} ({thread} thread)"
                self.seconds[bucket] = self.seconds.get(bucket, 0.0) + time.thread_time() - started

        return timed


def _module(name: str) -> ModuleType | None:
    """The module ``name``, or None in a checkout that does not have it."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError:
        return None


def install(watch: Stopwatch) -> None:
    """Wrap the steps where the build worker and the sources look them up."""
    import pyarrow.parquet as pq  # noqa: PLC0415

    from dustdata.build import pipeline, worker  # noqa: PLC0415
    from dustdata.dataset import manifest  # noqa: PLC0415
    from dustdata.dataset.store import RecordingWriter  # noqa: PLC0415
    from dustdata.dataset.truth import TruthLookup  # noqa: PLC0415
    from dustdata.sources.ouster_pcap import PcapSource  # noqa: PLC0415
    from dustdata.sources.rosbag import source as bag_source  # noqa: PLC0415
    from dustdata.steps.prelabel import MovingReference, StaticReference  # noqa: PLC0415

    moving_labels = _module("dustdata.steps.prelabel.moving")  # None where prelabel was one module
    static_labels = _module("dustdata.steps.prelabel.static")

    pq.ParquetWriter.write_table = watch.off_thread("write", pq.ParquetWriter.write_table)  # type: ignore[method-assign]
    worker._Sources.open = classmethod(watch.call("open sources", worker._Sources.open.__func__))  # type: ignore[method-assign]  # noqa: SLF001
    PcapSource.frames = watch.generator("decode", PcapSource.frames)  # type: ignore[method-assign]
    bag_source.BagSource.frames = watch.generator("decode", bag_source.BagSource.frames)  # type: ignore[method-assign]
    bag_source.posed_frames = watch.generator("align", bag_source.posed_frames)
    for merge in ("echo_mask", "merge_echoes"):  # the step's name before and after the echo mask
        if hasattr(worker, merge):
            setattr(worker, merge, watch.call("merge", getattr(worker, merge)))
    worker.filter_distance = watch.call("filter", worker.filter_distance)
    if hasattr(worker, "prelabel_static"):  # before the stateful static labeler
        worker.prelabel_static = watch.call("pre-label", worker.prelabel_static)
    if hasattr(static_labels, "StaticLabeler"):
        static_labels.StaticLabeler.__call__ = watch.call("pre-label", static_labels.StaticLabeler.__call__)  # type: ignore[method-assign]
    # the worker named the labelers at its import before; now it takes them from their modules when it labels
    for home in (worker, moving_labels):
        if home is not None and hasattr(home, "prelabel_moving"):
            home.prelabel_moving = watch.call("pre-label", home.prelabel_moving)
    for reference in (StaticReference, MovingReference):
        reference.build = classmethod(watch.call("pre-label", reference.build.__func__))  # type: ignore[method-assign]
    TruthLookup.load = classmethod(watch.call("truth", TruthLookup.load.__func__))  # type: ignore[method-assign]
    for lookup in ("dust", "confounder", "classify"):  # classify: both at once, after this change
        if hasattr(TruthLookup, lookup):
            setattr(TruthLookup, lookup, watch.call("truth", getattr(TruthLookup, lookup)))
    manifest.TruthCounts.add = watch.call("truth", manifest.TruthCounts.add)  # type: ignore[method-assign]
    # a first build hashes on a thread of its own beside the build
    worker.hash_inputs = watch.off_thread("hash inputs", worker.hash_inputs, thread="hash")
    RecordingWriter.add = watch.call("write", RecordingWriter.add)  # type: ignore[method-assign]
    RecordingWriter.finish = watch.call("write", RecordingWriter.finish)  # type: ignore[method-assign]
    pipeline.publish = watch.call("write", pipeline.publish)
    pipeline.write_frames = watch.call("write", pipeline.write_frames)
    pipeline.split_build = watch.call("splits, manifest", pipeline.split_build)
    pipeline.write_outputs = watch.call("splits, manifest", pipeline.write_outputs)


def main() -> None:
    started = time.perf_counter()
    cpu_started = time.process_time()
    watch = Stopwatch()
    watch.enter("imports")
    install(watch)
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415
    from dustdata.views.exports import EXPORTERS  # noqa: PLC0415

    watch.leave()
    watch.enter("other")
    build_dataset(Path(sys.argv[1]), Path(sys.argv[2]), jobs=1, force=True, exporters=EXPORTERS)
    watch.leave()
    cpu = time.process_time() - cpu_started
    watch.seconds["other threads"] = max(cpu - sum(watch.seconds.values()), 0.0)
    print(json.dumps({"wall_s": time.perf_counter() - started, "cpu_s": cpu, "steps": watch.seconds}))


if __name__ == "__main__":
    main()
