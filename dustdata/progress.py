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


@dataclass
class Progress:
    """A one-line progress meter for a stream of frames.

    ``total`` is the expected frame count when known (for the ETA). Draws at
    most ten times a second and only when :func:`interactive` says so.
    """

    label: str
    total: int | None = None
    stream: TextIO = field(default_factory=lambda: sys.stderr)
    enabled: bool | None = None
    frames: int = 0
    points: int = 0
    _start: float = field(default_factory=time.monotonic)
    _drawn: float = 0.0

    def __post_init__(self) -> None:
        """Decide once whether to draw."""
        if self.enabled is None:
            self.enabled = interactive(self.stream)

    def update(self, frames: int = 1, points: int = 0) -> None:
        """Count finished frames and their points."""
        self.frames += frames
        self.points += points
        now = time.monotonic()
        if self.enabled and now - self._drawn >= 0.1:
            self._drawn = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        elapsed = max(now - self._start, 1e-9)
        rate = self.frames / elapsed
        text = f"\r{self.label}: {self.frames}"
        if self.total:
            text += f"/{self.total} frames"
            if rate > 0:
                text += f", ETA {max(self.total - self.frames, 0) / rate:.0f} s"
        else:
            text += " frames"
        text += f", {rate:.1f} frames/s, {self.points / elapsed / 1e6:.2f} M points/s"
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
