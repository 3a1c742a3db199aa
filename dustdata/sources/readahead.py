"""Read a capture in a forked child process while this one decodes it.

Decoding a sweep (numpy) and reading the next one (the record walk and packet
batching, in Python) cost about the same, and the machines this runs on have
two cores or more. So the child reads and groups packets into sweeps and
writes each sweep's packets, back to back, into a slot of an anonymous shared
mapping; the parent decodes straight out of the slot. Only slot numbers,
counts, warnings, errors and the final statistics cross the pipes.

The parent hands a slot back once the sweep in it cannot be referenced any
more: two groups later, because the sweep assembler holds one sweep back and
the frame built from the one before it is already yielded (frames copy what
they keep). Use it only where sweeps are not kept, as frame building does.
"""

from __future__ import annotations

import collections
import contextlib
import mmap
import multiprocessing
import os
import signal
import threading
import traceback
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata import errors
from dustdata.errors import DustdataError
from dustdata.sources.ouster import PacketBlock

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from multiprocessing.connection import Connection

    from dustdata.sources.ouster import Packet

#: Sweeps the child may read ahead of the decoder, plus the two the decoder holds.
SLOTS = 8


def reader_process_available() -> bool:
    """Whether forking a reader makes sense here: a spare core, and no other thread to copy into a fork."""
    return hasattr(os, "fork") and len(os.sched_getaffinity(0)) >= 2 and threading.active_count() == 1


def read_ahead(
    produce: Callable[[], Iterator[tuple[int, list[Packet]]]],
    slot_bytes: int,
    progress: Callable[[], Any],
    report: Callable[[], Any],
    on_progress: Callable[[Any], None],
    on_report: Callable[[Any], None],
) -> Iterator[tuple[int, list[Packet] | PacketBlock]]:
    """The sweeps' packet groups of ``produce()``, computed in a forked child.

    In the child, ``progress()`` is sent along with every sweep and
    ``report()`` once at the end; the parent passes them to ``on_progress``
    and ``on_report``. Errors raised in the child are raised here with the
    same type and message; warnings are warned again here.
    """
    shared = mmap.mmap(-1, SLOTS * slot_bytes)
    results, results_in = multiprocessing.Pipe(duplex=False)
    free_out, free = multiprocessing.Pipe(duplex=False)
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child's coverage is not collected; its work is checked by the parent
        status = 0
        try:
            results.close()
            free.close()
            _child(produce, shared, slot_bytes, progress, report, results_in, free_out)
        except BaseException:  # noqa: BLE001 - nothing may escape a forked child
            status = 1
        finally:
            os._exit(status)
    results_in.close()
    free_out.close()
    try:
        yield from _parent(shared, slot_bytes, results, free, on_progress, on_report)
    finally:
        results.close()
        free.close()
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        with contextlib.suppress(BufferError):  # a sweep still viewing a slot: unmapped with it
            shared.close()


def _parent(
    shared: mmap.mmap,
    slot_bytes: int,
    results: Connection,
    free: Connection,
    on_progress: Callable[[Any], None],
    on_report: Callable[[Any], None],
) -> Iterator[tuple[int, list[Packet] | PacketBlock]]:
    for slot in range(SLOTS):
        free.send(slot)
    in_use: collections.deque[int] = collections.deque()
    while True:
        try:
            message = results.recv()
        except EOFError:
            raise DustdataError("capture reader process ended without a word (killed?)") from None
        kind = message[0]
        if kind == "sweep":
            _, slot, frame_id, count, packet_bytes, reading = message
            on_progress(reading)
            in_use.append(slot)
            while len(in_use) > 2:  # the decoder is done with every sweep but the last two
                with contextlib.suppress(BrokenPipeError):  # the child has read everything and gone
                    free.send(in_use.popleft())
            data = np.frombuffer(shared, dtype=np.uint8, count=count * packet_bytes, offset=slot * slot_bytes)
            yield frame_id, PacketBlock(data, count)
        elif kind == "packets":
            _, frame_id, packets, reading = message
            on_progress(reading)
            yield frame_id, packets
        else:
            _, payload, caught = message
            for category, text in caught:
                warnings.warn(text, category, stacklevel=4)
            if kind == "end":
                on_report(payload)
                return
            error_type, text = payload
            error_class = getattr(errors, error_type, None)
            if isinstance(error_class, type) and issubclass(error_class, DustdataError):
                raise error_class(text)
            raise DustdataError(f"capture reader process failed: {text}")


def _child(
    produce: Callable[[], Iterator[tuple[int, list[Packet]]]],
    shared: mmap.mmap,
    slot_bytes: int,
    progress: Callable[[], Any],
    report: Callable[[], Any],
    results: Connection,
    free: Connection,
) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            for frame_id, packets in produce():
                packet_bytes = len(packets[0])
                if len(packets) * packet_bytes > slot_bytes:  # duplicates beyond a sweep: rare, sent as they are
                    results.send(("packets", frame_id, [bytes(packet) for packet in packets], progress()))
                    continue
                slot = free.recv()
                position = slot * slot_bytes
                for packet in packets:
                    shared[position : position + packet_bytes] = packet
                    position += packet_bytes
                results.send(("sweep", slot, frame_id, len(packets), packet_bytes, progress()))
            outcome: tuple[str, Any] = ("end", report())
        except DustdataError as error:
            outcome = ("error", (type(error).__name__, str(error)))
        except Exception as error:  # noqa: BLE001 - reported to the parent, which raises it
            outcome = ("error", ("", "".join(traceback.format_exception_only(error)).strip()))
    results.send((outcome[0], outcome[1], [(warning.category, str(warning.message)) for warning in caught]))
