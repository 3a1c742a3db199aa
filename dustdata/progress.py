"""Progress display: frames, points/s and ETA on a terminal, silent in pipes and CI."""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Self, TextIO

if TYPE_CHECKING:
    from types import TracebackType


def interactive(stream: TextIO | None = None) -> bool:
    """True when progress should be drawn: a terminal, and not CI."""
    target = sys.stderr if stream is None else stream
    return bool(target.isatty()) and not os.environ.get("CI")


def eta_text(elapsed_s: float, fraction: float | None) -> str:
    """``", ETA 12 s"`` from the time spent and the share done; empty when unknown."""
    if fraction is None or fraction <= 0.0:
        return ""
    remaining = elapsed_s * max(1.0 - fraction, 0.0) / fraction
    return f", ETA {remaining:.0f} s"


@dataclass
class Progress:
    """A one-line progress meter for a stream of frames.

    The ETA comes from the share of the input consumed (``fraction`` passed to
    :meth:`update`, e.g. bytes read of a capture). Draws at most ten times a
    second and only when :func:`interactive` says so.
    """

    label: str
    stream: TextIO = field(default_factory=lambda: sys.stderr)
    enabled: bool | None = None
    frames: int = 0
    points: int = 0
    fraction: float | None = None
    _start: float = field(default_factory=time.monotonic)
    _drawn: float = 0.0

    def __post_init__(self) -> None:
        """Decide once whether to draw."""
        if self.enabled is None:
            self.enabled = interactive(self.stream)

    def update(self, frames: int = 1, points: int = 0, fraction: float | None = None) -> None:
        """Count finished frames and their points; ``fraction`` is the share of input consumed."""
        self.frames += frames
        self.points += points
        if fraction is not None:
            self.fraction = fraction
        now = time.monotonic()
        if self.enabled and now - self._drawn >= 0.1:
            self._drawn = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        elapsed = max(now - self._start, 1e-9)
        text = (
            f"\r{self.label}: {self.frames} frames, {self.frames / elapsed:.1f} frames/s, "
            f"{self.points / elapsed / 1e6:.2f} M points/s{eta_text(elapsed, self.fraction)}"
        )
        self.stream.write(text + "\x1b[K")
        self.stream.flush()

    def close(self) -> None:
        """Finish the line."""
        if self.enabled:
            self._draw(time.monotonic())
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
