"""``dustdata evaluate``: run a dust filter over a build's frames and score it per subset.

Scored against the build's labels (manual where present, pre-labels elsewhere; unlabeled points
left out), or with ``against="truth"`` against the ground truth the dataset config names. The
``prelabel`` method scores the build's pre-labels, so against labels it is scored only where a
person labeled the point. With ``grid`` every candidate of the method's grid runs on the
validation split and on the reported split in one pass over the store; each subset reports the
candidate that scored best on its validation frames.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dustdata.dataset.config import load_config
from dustdata.dataset.store import iter_frames
from dustdata.dataset.truth import TruthLookup
from dustdata.errors import ConfigError, StoreError
from dustdata.evaluate.filters import PointCloud, Prelabel, reserve_for
from dustdata.evaluate.frames import FrameSelection, read_build
from dustdata.evaluate.grid import best_index, candidates, make_filter
from dustdata.evaluate.metrics import Confusion
from dustdata.evaluate.report import Against, Report, SubsetResult
from dustdata.frame import LABEL_DUST, LABEL_UNLABELED, SOURCE_MANUAL, SOURCE_PRELABEL, SOURCE_SIMULATION
from dustdata.steps.extract import source_frame

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    import numpy.typing as npt

    from dustdata.evaluate.filters import DustFilter
    from dustdata.evaluate.frames import BuildContents
    from dustdata.frame import Frame

    #: (dust in the reference, scored) per point of a frame.
    Reference = tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]


@dataclass(frozen=True, slots=True)
class EvaluateOptions:
    """What to evaluate, on which frames, against what."""

    method: str
    params: Mapping[str, Any] = field(default_factory=dict)
    grid: bool = False
    split: str | None = None
    against: Literal["labels", "truth"] = "labels"
    config: Path | None = None
    select: str = "f1"


class _Labels:
    """The build's own labels as the reference; counts where the scored labels came from."""

    def __init__(self, contents: BuildContents, manual_only: bool) -> None:
        if manual_only and contents.manual == 0:
            raise StoreError(
                f"{contents.path}: the build has no manual labels to score the pre-labels against "
                "(label some frames, or score against the simulation's truth: --against truth --config CONFIG)"
            )
        self.manual_only = manual_only
        self.sources = np.zeros(4, dtype=np.int64)
        self.left_out = 0

    def without(self) -> list[str]:
        return []

    def start(self, recording: str) -> None:
        del recording

    def labels(self, frame: Frame, count: bool) -> Reference:
        label, source = frame.points["label"], frame.points["label_source"]
        scored = source == SOURCE_MANUAL if self.manual_only else label != LABEL_UNLABELED
        if count:
            self.sources += np.bincount(source[scored], minlength=4)[:4]
            self.left_out += int(len(label) - np.count_nonzero(scored))
        return label == LABEL_DUST, scored

    def against(self) -> Against:
        manual, prelabel, simulation = (
            int(self.sources[index]) for index in (SOURCE_MANUAL, SOURCE_PRELABEL, SOURCE_SIMULATION)
        )
        kind = "manual labels" if self.manual_only else "labels"
        return Against(kind, manual=manual, prelabel=prelabel, simulation=simulation, left_out=self.left_out)


class _Truth:
    """The ground truth the dataset config names for each recording."""

    def __init__(self, contents: BuildContents, config: Path | None) -> None:
        if config is None:
            raise ConfigError("--against truth needs the dataset config that names the truth (--config CONFIG)")
        loaded = load_config(config)
        if loaded.sha256 != contents.config_sha256:
            warnings.warn(
                f"{config}: not the config {contents.path} was built from ({contents.config_file}, changed since?)",
                stacklevel=2,
            )
        self.config = loaded.path.name
        self.paths = {recording.name: recording.truth for recording in loaded.recordings if recording.truth is not None}
        names = [recording.name for recording in contents.recordings]
        self.missing = [name for name in names if name not in self.paths]
        if len(self.missing) == len(names):
            raise ConfigError(f"{config}: names no truth for any recording of {contents.path}")
        self.lookup: TruthLookup | None = None

    def without(self) -> list[str]:
        return self.missing

    def start(self, recording: str) -> None:
        path = self.paths[recording]
        if not path.is_file():
            raise ConfigError(f"{path}: no such truth file (recording {recording})")
        self.lookup = TruthLookup.load(path, recording)

    def labels(self, frame: Frame, count: bool) -> Reference:
        del count
        assert self.lookup is not None
        return self.lookup.dust(frame), np.ones(frame.n_points, dtype=bool)

    def against(self) -> Against:
        return Against("truth", config=self.config, without_truth=tuple(self.missing))


@dataclass(slots=True)
class _Tally:
    """One subset's counts per candidate, on the searched and on the reported frames."""

    search: list[Confusion]
    report: list[Confusion]
    search_frames: int = 0
    report_frames: int = 0

    @classmethod
    def empty(cls, size: int) -> _Tally:
        return cls([Confusion()] * size, [Confusion()] * size)


def _score_frame(
    frame: Frame, filters: Sequence[DustFilter], actual: npt.NDArray[np.bool_], scored: npt.NDArray[np.bool_]
) -> list[Confusion]:
    """Each filter's counts on one frame."""
    cloud = PointCloud(frame)
    reserve_for(cloud, filters)
    return [Confusion.of(candidate.dust(cloud)[scored], actual[scored]) for candidate in filters]


def _run(
    contents: BuildContents, selection: FrameSelection, filters: Sequence[DustFilter], reference: _Labels | _Truth
) -> dict[str, _Tally]:
    """One pass over the build's frames: every candidate on every searched and reported frame."""
    tallies = {subset: _Tally.empty(len(filters)) for subset in contents.subsets}
    seen: dict[tuple[str, bool], int] = {}
    skipped = set(reference.without())
    for recording in contents.recordings:
        if recording.name in skipped:
            continue
        reference.start(recording.name)
        tally = tallies[recording.subset]
        for frame in iter_frames(contents.path, recording.name):
            searched, reported = selection.roles(recording.subset, recording.name, source_frame(frame))
            if not (searched or reported):
                continue
            actual, scored = reference.labels(frame, count=reported)
            try:
                counts = _score_frame(frame, filters, actual, scored)
            except ValueError as error:  # the prelabel method on a store without pre-label scores
                raise StoreError(f"{contents.path}: recording {recording.name}: {error}") from error
            if searched:
                tally.search = [total + part for total, part in zip(tally.search, counts, strict=True)]
                tally.search_frames += 1
            if reported:
                tally.report = [total + part for total, part in zip(tally.report, counts, strict=True)]
                tally.report_frames += 1
            for role, flag in ((False, searched), (True, reported)):
                seen[recording.subset, role] = seen.get((recording.subset, role), 0) + flag
    _warn_unlisted(contents, selection, seen, skipped)
    return tallies


def _warn_unlisted(
    contents: BuildContents, selection: FrameSelection, seen: dict[tuple[str, bool], int], skipped: set[str]
) -> None:
    """Split lists naming frames the build does not have are stale: say so once per list."""
    if selection.lists is None or skipped:
        return
    for subset in contents.subsets:
        for split, role in ((selection.search, False), (selection.report, True)):
            if split is None:
                continue
            missing = selection.listed(subset, split) - seen.get((subset, role), 0)
            if missing > 0:
                warnings.warn(
                    f"{contents.path}/splits/{subset}/{split}.txt: {missing} listed frames are not in the build "
                    "(a split list older than the build?)",
                    stacklevel=3,
                )


def evaluate_build(build: Path, options: EvaluateOptions) -> Report:
    """Score ``options.method`` on the build at ``build``.

    Raises:
        StoreError: not a build, no split lists where a split is needed, no manual labels for ``prelabel``.
        ConfigError: ``against="truth"`` without a config, or with one that names no truth.
    """
    contents = read_build(Path(build))
    report_split = options.split or ("test" if options.grid else None)
    if options.grid and report_split == "val":
        raise StoreError("--grid searches on the val split; report on test (the default) or train")
    selection = FrameSelection.read(contents, report_split, "val" if options.grid else None)
    manual_only = options.method == Prelabel.name
    reference: _Labels | _Truth = (
        _Truth(contents, options.config) if options.against == "truth" else _Labels(contents, manual_only)
    )
    filters = (
        candidates(options.method, options.params) if options.grid else [make_filter(options.method, options.params)]
    )
    tallies = _run(contents, selection, filters, reference)
    rows = []
    for subset in contents.subsets:
        tally = tallies[subset]
        chosen = best_index(tally.search, options.select) if options.grid else 0
        rows.append(
            SubsetResult(
                name=subset,
                params=filters[chosen].params(),
                frames=tally.report_frames,
                confusion=tally.report[chosen],
                search=tally.search[chosen] if options.grid else None,
                search_frames=tally.search_frames,
            )
        )
    notes = [
        f"{row.name}: no validation frames; grid's first candidate used"
        for row in rows
        if options.grid and row.search_frames == 0
    ]
    grid = {"search": "val", "select": options.select, "candidates": len(filters)} if options.grid else None
    return Report(str(build), options.method, selection.describe(), reference.against(), rows, grid, notes)
