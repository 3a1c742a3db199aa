"""Run an I/O-bound iterator in a background thread so reading overlaps decoding.

Bag readers spend their time in file reads and decompression, which release the GIL,
while the consumer decodes with numpy: a small bounded queue between the two keeps
both busy. Errors raised by the producer are re-raised in the consumer; closing the
consumer stops the producer.
"""

from __future__ import annotations

import queue
import threading
from typing import TYPE_CHECKING, Generic, TypeVar

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

T = TypeVar("T")

_POLL_S = 0.1


class _Done:
    """End of the producer's stream (optionally with the error that ended it)."""

    def __init__(self, error: BaseException | None = None) -> None:
        self.error = error


class _Producer(Generic[T]):
    def __init__(self, items: Iterable[T], depth: int) -> None:
        self.items = items
        self.queue: queue.Queue[T | _Done] = queue.Queue(maxsize=depth)
        self.stop = threading.Event()

    def _put(self, item: T | _Done) -> bool:
        while not self.stop.is_set():
            try:
                self.queue.put(item, timeout=_POLL_S)
            except queue.Full:
                continue
            return True
        return False

    def run(self) -> None:
        try:
            for item in self.items:
                if not self._put(item):
                    return
        except BaseException as error:  # noqa: BLE001 - handed to the consumer, which re-raises it
            self._put(_Done(error))
            return
        self._put(_Done())


def prefetched(items: Iterable[T], depth: int = 4) -> Iterator[T]:
    """Yield ``items`` in order while a background thread reads up to ``depth`` ahead."""
    producer = _Producer(items, depth)
    thread = threading.Thread(target=producer.run, name="dustdata-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = producer.queue.get()
            if isinstance(item, _Done):
                if item.error is not None:
                    raise item.error
                return
            yield item
    finally:
        producer.stop.set()
        thread.join()
