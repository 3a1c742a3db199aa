"""Frame extraction: the config's ``frames`` slice over a stream of sweeps.

Sources stream sweeps, so the slice is applied without knowing the length:
a negative stop delays frames by ``-stop``, a negative start keeps only the
last ``-start`` frames; either way at most a few frames are held. Kept
frames are renumbered from 0 and remember their source index in
``attrs["source_frame"]`` (ground truth and reference frames are keyed by it).
A slice that is empty for every length is rejected when parsed; one that is
empty only for this recording (``"500:"`` of 300 frames) is reported once the
stream ends, when the caller names the selection.
"""

from __future__ import annotations

import itertools
import re
from collections import deque
from typing import TYPE_CHECKING

from dustdata.errors import DustdataError

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator

    from dustdata.frame import Frame

SOURCE_FRAME_ATTR = "source_frame"

_SLICE = re.compile(r"^\s*(-?\d*)\s*(?::\s*(-?\d*)\s*(?::\s*(\d*)\s*)?)?$")


def parse_frame_slice(text: str) -> slice:
    """Parse python slice syntax (``"20:"``, ``"0:20"``, ``":-5"``, ``"::2"``, ``"7"``).

    A single index selects one frame. Steps must be positive.

    Raises:
        ValueError: the text is not a slice with a positive step, or selects
            nothing whatever the recording's length (``"5:5"``, ``":0"``).
    """
    match = _SLICE.match(text)
    if match is None or (":" not in text and not match.group(1)):
        raise ValueError(f"{text!r} is not python slice syntax (e.g. '20:', '0:20', ':-5', '::2')")
    start_text, stop_text, step_text = match.groups()
    start = int(start_text) if start_text else None
    if ":" not in text:
        assert start is not None
        return slice(start, None if start == -1 else start + 1, 1)
    stop = int(stop_text) if stop_text else None
    step = int(step_text) if step_text else 1
    if step < 1:
        raise ValueError(f"{text!r}: the slice step must be a positive integer")
    if _always_empty(start, stop):
        raise ValueError(f"{text!r} selects no frames whatever the recording's length")
    return slice(start, stop, step)


def _always_empty(start: int | None, stop: int | None) -> bool:
    """True when ``start:stop`` is empty for every sequence length."""
    if stop == 0:
        return True
    if start is None or stop is None or (start < 0) != (stop < 0):
        return False
    return start >= stop


class EmptySelectionError(DustdataError):
    """A frame selection picked nothing from a recording."""


def select_frames(
    frames: Iterable[Frame], selection: slice, *, named: str | None = None, skipped: int = 0
) -> Iterator[Frame]:
    """Yield the complete frames ``selection`` picks, renumbered from 0.

    Incomplete sweeps are skipped before slicing, so indices count complete
    sweeps as the source yields them. With ``named`` (how the user wrote the
    selection, e.g. ``"dataset.toml: recordings[3].frames = '500:'"``), a
    selection that picks nothing raises instead of yielding nothing.
    ``skipped``: ``frames`` continue a stream whose first ``skipped`` complete
    frames were read already (see :func:`continues_after`).

    Raises:
        EmptySelectionError: ``named`` is given and no frame was picked.
    """
    counted = _Counter(frame for frame in frames if frame.complete)
    index = -1
    for index, frame in enumerate(_slice_stream(iter(counted), _shifted(selection, skipped))):
        attrs = {**frame.attrs, SOURCE_FRAME_ATTR: str(frame.frame)}
        yield frame.with_meta(frame=index, attrs=attrs)
    if index < 0 and named is not None:
        available = counted.drain() + skipped
        raise EmptySelectionError(f"{named} selects no frames: the recording has {available} complete frames")


def continues_after(first: slice, then: slice) -> bool:
    """True when ``then`` picks only frames after those ``first`` reads, counted from the start.

    ``first`` must then end at a known index (not counted from the end), so that one pass
    over a source can serve ``first`` and go on to ``then`` (``select_frames(..., skipped=)``).
    """
    first_start = 0 if first.start is None else first.start
    then_start = 0 if then.start is None else then.start
    return first_start >= 0 and first.stop is not None and 0 <= first.stop <= then_start


def _shifted(selection: slice, skipped: int) -> slice:
    """``selection`` over a stream that lost its first ``skipped`` items (indices from the end stay)."""
    if not skipped:
        return selection
    start = 0 if selection.start is None else selection.start
    if not 0 <= skipped <= start:
        raise ValueError(f"cannot shift frames {selection} by the {skipped} read already")
    stop = selection.stop
    return slice(start - skipped, stop - skipped if stop is not None and stop >= 0 else stop, selection.step)


class _Counter:
    """Passes frames through and counts them."""

    def __init__(self, frames: Iterator[Frame]) -> None:
        self.frames = frames
        self.count = 0

    def __iter__(self) -> Iterator[Frame]:
        for frame in self.frames:
            self.count += 1
            yield frame

    def drain(self) -> int:
        """Count what is left (nothing, when the slice already ran to the end) and return the total."""
        self.count += sum(1 for _ in self.frames)
        return self.count


def source_frame(frame: Frame) -> int:
    """The frame's index in its source (before the slice renumbered it)."""
    return int(frame.attrs.get(SOURCE_FRAME_ATTR, frame.frame))


def _slice_stream(items: Iterator[Frame], selection: slice) -> Iterator[Frame]:
    start, stop, step = selection.start, selection.stop, selection.step or 1
    if (start is None or start >= 0) and (stop is None or stop >= 0):
        yield from itertools.islice(items, start, stop, step)
        return
    if start is not None and start < 0:
        tail: deque[Frame] = deque(maxlen=-start)
        count = 0
        for item in items:
            tail.append(item)
            count += 1
        first = count - len(tail)
        wanted = range(*selection.indices(count))
        for index in wanted:
            if index >= first:
                yield tail[index - first]
        return
    # start >= 0 and stop < 0: an item is known to be before the stop once -stop more arrived.
    begin = start or 0
    lag = -stop
    pending: deque[tuple[int, Frame]] = deque()
    for index, item in enumerate(items):
        pending.append((index, item))
        if len(pending) > lag:
            held_index, held = pending.popleft()
            if held_index >= begin and (held_index - begin) % step == 0:
                yield held
