"""Per-recording progress bars for ``dustdata build`` (rich; only on a terminal).

Workers put ``(recording, frames, points, fraction, finished)`` tuples on the
queue this yields; a thread in the main process draws them as one bar per
recording with its frames/s, points/s and ETA (from the share of the input
consumed). Pool workers get a manager queue (picklable), in-process builds a
plain one.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from dustdata.build.lifetime import end_with
from dustdata.progress import eta_text

if TYPE_CHECKING:
    from collections.abc import Iterator


@contextmanager
def progress_sink(*, enabled: bool, pool: bool) -> Iterator[Any]:
    """A queue workers report frames to, drawn as rich bars on a terminal; ``None`` otherwise."""
    if not enabled:
        yield None
        return
    import multiprocessing  # noqa: PLC0415
    from multiprocessing.managers import SyncManager  # noqa: PLC0415

    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn  # noqa: PLC0415

    manager = None
    if pool:
        # a manager process that ends with the build, like the pool's workers
        manager = SyncManager(ctx=multiprocessing.get_context("spawn"))
        manager.start(end_with, (os.getpid(),))
    sink: Any = manager.Queue() if manager is not None else queue.SimpleQueue()
    columns = (
        SpinnerColumn(),
        TextColumn("{task.description}"),
        TextColumn("{task.completed:.0f} frames"),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
    )
    stop = threading.Event()
    with Progress(*columns, transient=False) as bars:
        bar_ids: dict[str, Any] = {}
        starts: dict[str, float] = {}
        points: dict[str, int] = {}

        def drain() -> None:
            while not stop.is_set() or not sink.empty():
                try:
                    name, frames, n_points, fraction, finished = sink.get(timeout=0.1)
                except (queue.Empty, EOFError, OSError):
                    continue
                if name not in bar_ids:
                    bar_ids[name] = bars.add_task(name, total=None, rate="")
                    starts[name] = time.monotonic()
                    points[name] = 0
                bars.advance(bar_ids[name], frames)
                points[name] += n_points
                done = bars.tasks[bar_ids[name]].completed
                if finished:
                    bars.update(bar_ids[name], total=done)  # stops the spinner and the clock
                    continue
                elapsed = max(time.monotonic() - starts[name], 1e-6)
                rate = f"{done / elapsed:.1f} frames/s, {points[name] / elapsed / 1e6:.2f} M points/s"
                bars.update(bar_ids[name], rate=rate + eta_text(elapsed, fraction))

        drainer = threading.Thread(target=drain, daemon=True)
        drainer.start()
        try:
            yield sink
        finally:
            stop.set()
            drainer.join(timeout=5)
            if manager is not None:
                manager.shutdown()
