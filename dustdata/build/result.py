"""What a build produced: per-recording outcomes and the per-subset table the CLI prints."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from dustdata.dataset.manifest import RecordingSummary, TruthCounts, subset_summaries

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.dataset.config import DatasetConfig


@dataclass(frozen=True, slots=True)
class Staged:
    """What a worker wrote for a recording, to be published by the build (which holds the lock).

    ``state`` is the recording's state file less its summary and rows (the outcome's);
    ``part`` the finished point file under its temporary name, or None to keep the
    partition in place (same content, only the recorded file times changed).
    """

    state: dict[str, Any]
    part: Path | None = None


@dataclass(frozen=True, slots=True)
class RecordingOutcome:
    """A recording's result: its summary and frame rows, the error that stopped it, or both.

    Both when a rebuild failed and the last good build was kept (:attr:`stale`). ``dust``:
    the dust points of each row's frame, for a recording this build wrote (the split's
    counts, so it need not read the point file back); empty otherwise.
    """

    name: str
    summary: RecordingSummary | None
    rows: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None
    cached: bool = False
    seconds: float = 0.0
    staged: Staged | None = None
    dust: tuple[int, ...] = ()

    @property
    def failed(self) -> bool:
        """True when this build of the recording failed."""
        return self.error is not None

    @property
    def stale(self) -> bool:
        """True when the build failed and the dataset keeps the recording's last good build."""
        return self.failed and self.summary is not None

    @property
    def included(self) -> bool:
        """True when the recording is in the dataset (built, up to date or stale)."""
        return self.summary is not None


@dataclass(frozen=True, slots=True)
class BuildResult:
    """What a build produced; :meth:`describe` is the table the CLI prints."""

    out: Path
    config: DatasetConfig
    outcomes: tuple[RecordingOutcome, ...]
    seconds: float
    notes: tuple[str, ...] = ()  # what was written after the store: splits, exports

    @property
    def ok(self) -> bool:
        """True when every recording was built."""
        return not self.failed

    @property
    def failed(self) -> list[RecordingOutcome]:
        """Recordings whose build failed (left out of the dataset, or kept stale)."""
        return [outcome for outcome in self.outcomes if outcome.failed]

    @property
    def summaries(self) -> list[RecordingSummary]:
        """Summaries of the recordings in the dataset (stale ones too), by name."""
        return sorted(
            (outcome.summary for outcome in self.outcomes if outcome.summary is not None),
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
        stale = sum(1 for outcome in self.outcomes if outcome.stale)
        kept = f" ({stale} kept from the previous build, stale)" if stale else ""
        text.append(f"{self.out}: {built} recordings built, {cached} up to date, {len(self.failed)} failed{kept}")
        text.extend(
            f"failed: {outcome.name}: {outcome.error}" + (" (kept the previous build, stale)" if outcome.stale else "")
            for outcome in self.failed
        )
        text.extend(self.notes)
        return "\n".join(text)


def _scores(truth: TruthCounts | None) -> tuple[str, str, str]:
    if truth is None:
        return ("", "", "")
    return tuple("n/a" if value is None else f"{value:.3f}" for value in (truth.precision, truth.recall, truth.f1))  # type: ignore[return-value]
