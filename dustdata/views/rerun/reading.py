"""Reading the store for the logger: the selected frames of a recording, read ahead by a thread.

The Parquet decode releases the GIL, so a reading thread a few frames ahead overlaps it with
the logging; the queue between them holds at most :data:`READ_AHEAD_FRAMES` frames.
"""

from __future__ import annotations

import threading
from queue import Full, Queue
from typing import TYPE_CHECKING

from dustdata.dataset.store import iter_frames

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

    from dustdata.frame import Frame
    from dustdata.views.rerun.selection import RecordingSelection

#: Frames read ahead of the logger by a reading thread (the Parquet decode runs beside the logging).
READ_AHEAD_FRAMES = 8


def selected_frames(build: Path, recording: RecordingSelection) -> Iterator[Frame]:
    """The recording's selected frames, read in order; reading stops after the last one."""
    wanted = set(recording.frames.tolist())
    last = int(recording.frames[-1])
    for frame in iter_frames(build, recording.name):
        if frame.frame in wanted:
            yield frame
        if frame.frame >= last:
            return


def read_ahead(frames: Iterator[Frame], depth: int = READ_AHEAD_FRAMES) -> Iterator[Frame]:
    """Yield ``frames``, produced by a thread at most ``depth`` frames ahead; its errors re-raised here."""
    queue: Queue[tuple[Frame | None, BaseException | None]] = Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: tuple[Frame | None, BaseException | None]) -> bool:
        while not stop.is_set():
            try:
                queue.put(item, timeout=0.1)
            except Full:
                continue
            return True
        return False

    def produce() -> None:
        try:
            for frame in frames:
                if not put((frame, None)):
                    return
            put((None, None))
        except BaseException as error:  # noqa: BLE001 - handed to the consumer
            put((None, error))

    reader = threading.Thread(target=produce, name="dustdata-qa-read", daemon=True)
    reader.start()
    try:
        while True:
            frame, error = queue.get()
            if error is not None:
                raise error
            if frame is None:
                return
            yield frame
    finally:
        stop.set()
        reader.join()
