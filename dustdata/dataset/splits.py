"""Split manifests: every point cloud of a subset to train, val or test, checked for leakage.

Layout inside a build directory::

    splits/<subset>/{train,val,test}.txt   one "<recording>/<source frame>" per line
    splits/splits.json                     settings, and per subset and split what it holds

A subset's point clouds go to the splits in units (whole recordings, or blocks of
``segment_s`` seconds at ``granularity = "segment"``) chosen by
:mod:`dustdata.dataset.split_search` so that each split's share of point clouds is as close
as possible to the subset's ``split`` target. A subset without a target is not split: it
has no lists and is named under ``"unsplit"``. Frames are keyed in the lists by their source
frame (``attrs.source_frame`` in ``frames.parquet``, the index in the raw recording), so a
list stays meaningful when a ``frames`` slice renumbers the store.

Before anything is written the assignment is checked (:func:`check_leakage`): no frame in
two splits, no recording in two splits at recording granularity, and at segment granularity
no two frames of one recording in different splits closer than ``guard_s``. A violation
raises :class:`~dustdata.errors.SplitError`. Files are rewritten only when their bytes change.

The lists are read back by ``read_split_lists`` (the S3DIS and SemanticKITTI views' reader,
kept in this module); :func:`read_assignment` is what the Parquet export uses.
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.dataset.config import SPLIT_NAMES, SplitsConfig
from dustdata.dataset.split_frames import FrameIndex, frame_index
from dustdata.dataset.split_search import Units, search
from dustdata.errors import SplitError, StoreError
from dustdata.files import NAME_PATTERN, atomic_path

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from dustdata.dataset.config import DatasetConfig
    from dustdata.dataset.split_frames import CountedDust

    IntArray = npt.NDArray[np.int64]

SPLITS_DIR = "splits"
SPLITS_FILE = "splits.json"
SPLITS_FORMAT = "dustdata-splits/1"
#: Per-frame dust counts of each recording, kept to spare re-reading unchanged point files.
DUST_CACHE = ".dust-per-frame.json"
#: What a frame's split is when it is in none: dropped by a guard, or its subset has no target.
DROPPED = -1
UNSPLIT = -2

Target = tuple[float, float, float]


def _target(values: Sequence[float]) -> Target:
    first, second, third = values
    return (first, second, third)


@dataclass(frozen=True, slots=True)
class SplitPlan:
    """What a split needs from a config: each subset's target (None: not split), in config order."""

    targets: tuple[tuple[str, Target | None], ...]
    settings: SplitsConfig = field(default_factory=SplitsConfig)

    @classmethod
    def from_config(cls, config: DatasetConfig) -> SplitPlan:
        """The plan of a dataset config."""
        return cls(tuple((subset.name, subset.split) for subset in config.subsets), config.splits)

    @classmethod
    def from_splits_file(cls, build: Path) -> SplitPlan:
        """The plan a build's ``splits/splits.json`` was made with (for re-splitting without the config).

        Raises:
            SplitError: the file is missing or not a splits file.
        """
        path = Path(build) / SPLITS_DIR / SPLITS_FILE
        try:
            document = json.loads(path.read_text(encoding="utf-8"))
            settings = document["settings"]
            targets: list[tuple[str, Target | None]] = [
                (entry["name"], _target(entry["target_percent"])) for entry in document["subsets"]
            ]
            unsplit: list[tuple[str, Target | None]] = [(name, None) for name in document["unsplit"]]
            plan = SplitsConfig(
                granularity=settings["granularity"],
                segment_s=float(settings["segment_s"]),
                guard_s=float(settings["guard_s"]),
                pins=tuple(sorted(settings["pin"].items())),
            )
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise SplitError(f"{path}: cannot read the split settings ({error}); give the config (--config)") from error
        return cls((*targets, *unsplit), plan)

    def overridden(
        self, *, granularity: str | None = None, segment_s: float | None = None, guard_s: float | None = None
    ) -> SplitPlan:
        """The plan with some settings replaced (``dustdata split`` options); None keeps a setting.

        Raises:
            SplitError: the guard would not be shorter than a segment.
        """
        settings = SplitsConfig(
            granularity=granularity or self.settings.granularity,  # type: ignore[arg-type]
            segment_s=self.settings.segment_s if segment_s is None else segment_s,
            guard_s=self.settings.guard_s if guard_s is None else guard_s,
            pins=self.settings.pins,
        )
        if settings.guard_s >= settings.segment_s:
            raise SplitError(f"guard_s {settings.guard_s:g} s is not below segment_s {settings.segment_s:g} s")
        return SplitPlan(self.targets, settings)


@dataclass(frozen=True, slots=True)
class SubsetSplit:
    """How one subset was split: target, search, warnings."""

    name: str
    target: Target
    recordings: tuple[str, ...]
    exact: bool
    units: int
    warnings: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Splits:
    """A build's split: per frame a split index (0 train, 1 val, 2 test) or DROPPED / UNSPLIT."""

    index: FrameIndex
    split: IntArray
    subset_of: dict[str, str]
    subsets: tuple[SubsetSplit, ...]
    unsplit: tuple[str, ...]
    settings: SplitsConfig

    @property
    def warnings(self) -> list[str]:
        """Every subset's warnings, in config order."""
        return [warning for subset in self.subsets for warning in subset.warnings]

    def members(self, subset: SubsetSplit, split: int) -> IntArray:
        """Positions (in :attr:`index`) of the subset's frames in ``split``, by (recording, frame)."""
        return np.flatnonzero(np.isin(self.index.recording, subset.recordings) & (self.split == split))


def compute_splits(build: Path, plan: SplitPlan, counted: CountedDust | None = None) -> Splits:
    """Assign every frame of ``build`` to a split per ``plan``; checked for leakage, nothing written.

    ``counted``: dust per frame of the recordings the build has just written (their point
    files are then not read back; :func:`dustdata.dataset.split_frames.frame_index`).

    Raises:
        SplitError: a recording's subset is not in the plan, or the result leaks.
        StoreError: the build cannot be read.
    """
    index, subset_of = frame_index(build, dust_cache=Path(build) / SPLITS_DIR / DUST_CACHE, counted=counted)
    targets = dict(plan.targets)
    missing = sorted({subset for subset in subset_of.values() if subset not in targets})
    if missing:
        raise SplitError(f"{build}: subset {missing[0]!r} of the build is not in the config's [[subsets]]")
    split = np.full(len(index.frame), UNSPLIT, dtype=np.int64)
    subsets = []
    pins = dict(plan.settings.pins)
    for name, target in plan.targets:
        if target is None:
            continue
        recordings = tuple(sorted(recording for recording, subset in subset_of.items() if subset == name))
        units, owners = _units(index, recordings, pins, plan.settings)
        assignment = search(units, target)
        _apply(index, split, units, owners, assignment.splits, round(plan.settings.guard_s * 1e9))
        subsets.append(
            SubsetSplit(
                name=name,
                target=target,
                recordings=recordings,
                exact=assignment.exact,
                units=len(units),
                warnings=_warnings(name, target, recordings, split, index, plan.settings),
            )
        )
    splits = Splits(
        index=index,
        split=split,
        subset_of=subset_of,
        subsets=tuple(subsets),
        unsplit=tuple(name for name, target in plan.targets if target is None),
        settings=plan.settings,
    )
    check_leakage(splits)
    return splits


def _units(
    index: FrameIndex, recordings: Sequence[str], pins: dict[str, str], settings: SplitsConfig
) -> tuple[Units, list[IntArray]]:
    """The subset's units (and the frame positions of each) at the configured granularity.

    At segment granularity a recording's frames are cut into blocks of ``segment_s`` seconds
    from its first frame; a pinned recording is one unit whole.
    """
    frames: list[int] = []
    loss: list[int] = []
    follows: list[bool] = []
    pinned: list[int] = []
    owners: list[IntArray] = []
    segment_ns = round(settings.segment_s * 1e9)
    guard_ns = round(settings.guard_s * 1e9)
    for recording in recordings:
        rows = index.rows(recording)
        if not len(rows):
            continue
        pin = SPLIT_NAMES.index(pins[recording]) if recording in pins else -1
        if settings.granularity == "recording" or pin >= 0:
            blocks = [rows]
        else:
            times = index.t_start_ns[rows]
            block = (times - times[0]) // segment_ns
            blocks = np.split(rows, np.flatnonzero(np.diff(block)) + 1)
        for position, members in enumerate(blocks):
            frames.append(len(members))
            follows.append(position > 0)
            loss.append(_guard_loss(index, blocks[position - 1], members, guard_ns) if position > 0 else 0)
            pinned.append(pin)
            owners.append(members)
    units = Units(
        frames=np.asarray(frames, dtype=np.int64),
        loss=np.asarray(loss, dtype=np.int64),
        follows=np.asarray(follows, dtype=np.bool_),
        pinned=np.asarray(pinned, dtype=np.int64),
    )
    return units, owners


def _guard_loss(index: FrameIndex, previous: IntArray, members: IntArray, guard_ns: int) -> int:
    """Frames of a block within ``guard_ns`` of the previous block's last frame."""
    return int(np.count_nonzero(index.t_start_ns[members] < index.t_start_ns[previous[-1]] + guard_ns))


def _apply(
    index: FrameIndex, split: IntArray, units: Units, owners: list[IntArray], chosen: IntArray, guard_ns: int
) -> None:
    """Write the units' splits into the per-frame array, dropping the guard's frames at each cut."""
    for position, members in enumerate(owners):
        split[members] = chosen[position]
        if units.follows[position] and chosen[position] != chosen[position - 1]:
            last = index.t_start_ns[owners[position - 1][-1]]
            split[members[index.t_start_ns[members] < last + guard_ns]] = DROPPED


def _warnings(
    name: str, target: Target, recordings: Sequence[str], split: IntArray, index: FrameIndex, settings: SplitsConfig
) -> tuple[str, ...]:
    """A split with a target above 0 that got nothing: too few recordings (or point clouds)."""
    if not recordings:
        return ()
    in_subset = np.isin(index.recording, recordings)
    empty = [
        SPLIT_NAMES[position]
        for position, share in enumerate(target)
        if share > 0 and not np.any(in_subset & (split == position))
    ]
    if not empty:
        return ()
    hint = (
        'set [splits] granularity = "segment", or add recordings'
        if settings.granularity == "recording"
        else "use a shorter segment_s, or add recordings"
    )
    units = f"{len(recordings)} recording(s)" if settings.granularity == "recording" else "its point clouds"
    verb = "gets" if len(empty) == 1 else "get"
    message = f"subset {name}: {units} cannot fill every split with a target above 0: {', '.join(empty)} {verb} none"
    return (f"{message} ({hint})",)


def check_leakage(splits: Splits) -> None:
    """Raise when the split leaks: a frame in two splits, or frames of one recording in two.

    At recording granularity (and for pinned recordings) a recording must be in one split;
    at segment granularity two of its frames in different splits must be ``guard_s`` apart.

    Raises:
        SplitError: naming the recording and frames.
    """
    index = splits.index
    keys = set()
    for position in np.flatnonzero(splits.split >= 0).tolist():
        key = (str(index.recording[position]), int(index.source_frame[position]))
        if key in keys:
            raise SplitError(f"split leak: frame {key[0]}/{key[1]} is listed twice")
        keys.add(key)
    guard_ns = round(splits.settings.guard_s * 1e9)
    for recording in sorted(set(index.recording.tolist())):
        rows = index.rows(recording)
        rows = rows[splits.split[rows] >= 0]
        chosen = splits.split[rows]
        if not len(chosen) or bool((chosen == chosen[0]).all()):  # np.unique would import numpy.ma (20 ms)
            continue
        if splits.settings.granularity == "recording" or recording in dict(splits.settings.pins):
            names = ", ".join(SPLIT_NAMES[value] for value in np.unique(chosen).tolist())
            raise SplitError(f"split leak: recording {recording} is in {names}")
        order = rows[np.argsort(index.t_start_ns[rows], kind="stable")]
        gaps = np.diff(index.t_start_ns[order])
        close = np.flatnonzero((splits.split[order][1:] != splits.split[order][:-1]) & (gaps < guard_ns))
        if len(close):
            first, second = order[close[0]], order[close[0] + 1]
            raise SplitError(
                f"split leak: {recording}/{index.source_frame[first]} ({SPLIT_NAMES[splits.split[first]]}) and "
                f"{recording}/{index.source_frame[second]} ({SPLIT_NAMES[splits.split[second]]}) are "
                f"{gaps[close[0]] / 1e9:.3f} s apart, less than guard_s = {splits.settings.guard_s:g} s"
            )


def split_lines(splits: Splits, subset: SubsetSplit, split: int) -> str:
    """The text of ``splits/<subset>/<split>.txt``: one ``<recording>/<source frame>`` per line."""
    members = splits.members(subset, split)
    index = splits.index
    return "".join(f"{index.recording[row]}/{index.source_frame[row]}\n" for row in members.tolist())


def write_splits(build: Path, splits: Splits) -> list[Path]:
    """Write the lists and ``splits.json`` (only files whose bytes change); return what was written.

    Lists of subsets no longer split are removed (only the three files this module writes).
    """
    root = Path(build) / SPLITS_DIR
    root.mkdir(exist_ok=True)
    for leftover in sorted([*root.glob(".*.tmp-*"), *root.glob("*/.*.tmp-*")]):
        leftover.unlink(missing_ok=True)  # what a killed write left
    written = []
    for subset in splits.subsets:
        folder = root / subset.name
        folder.mkdir(exist_ok=True)
        for position, name in enumerate(SPLIT_NAMES):
            text = split_lines(splits, subset, position)
            written.extend(_write_if_changed(folder / f"{name}.txt", text))
    written.extend(_write_if_changed(root / DUST_CACHE, json.dumps(splits.index.dust_cache, sort_keys=True) + "\n"))
    document = splits_document(splits)
    written.extend(_write_if_changed(root / SPLITS_FILE, json.dumps(document, indent=2, sort_keys=True) + "\n"))
    current = {subset.name for subset in splits.subsets}
    for folder in sorted(path for path in root.iterdir() if path.is_dir() and path.name not in current):
        for name in SPLIT_NAMES:
            (folder / f"{name}.txt").unlink(missing_ok=True)
        if not any(folder.iterdir()):
            folder.rmdir()
    return written


def _write_if_changed(path: Path, text: str) -> list[Path]:
    data = text.encode("utf-8")
    if path.is_file() and path.read_bytes() == data:
        return []
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return [path]


def splits_document(splits: Splits) -> dict[str, Any]:
    """The ``splits.json`` document (schema: ``schemas/splits.schema.json``)."""
    return {
        "format": SPLITS_FORMAT,
        "settings": splits.settings.to_json(),
        "subsets": [_subset_document(splits, subset) for subset in splits.subsets],
        "unsplit": list(splits.unsplit),
    }


def _subset_document(splits: Splits, subset: SubsetSplit) -> dict[str, Any]:
    index = splits.index
    in_subset = np.isin(index.recording, subset.recordings)
    kept = in_subset & (splits.split >= 0)
    total = int(np.count_nonzero(kept))
    entries = {}
    for position, name in enumerate(SPLIT_NAMES):
        members = in_subset & (splits.split == position)
        clouds = int(np.count_nonzero(members))
        points = int(index.points[members].sum())
        dust = int(index.dust[members].sum())
        entries[name] = {
            "list": f"{subset.name}/{name}.txt",
            "recordings": sorted(set(index.recording[members].tolist())),
            "point_clouds": clouds,
            "points": points,
            "dust_points": dust,
            "dust_percent": round(100 * dust / points, 4) if points else 0.0,
            "target_percent": subset.target[position],
            "achieved_percent": round(100 * clouds / total, 4) if total else 0.0,
        }
    document: dict[str, Any] = {
        "name": subset.name,
        "target_percent": list(subset.target),
        "granularity": splits.settings.granularity,
        "search": "exact" if subset.exact else "local",
        "units": subset.units,
        "point_clouds": int(np.count_nonzero(in_subset)),
        "dropped_point_clouds": int(np.count_nonzero(in_subset & (splits.split == DROPPED))),
        "splits": entries,
        "warnings": list(subset.warnings),
    }
    if splits.settings.granularity == "segment":
        document["segments"] = _segments(splits, subset)
    return document


def _segments(splits: Splits, subset: SubsetSplit) -> list[dict[str, Any]]:
    """Runs of consecutive frames of one recording in one split (segment granularity)."""
    index = splits.index
    runs: list[dict[str, Any]] = []
    for recording in subset.recordings:
        rows = index.rows(recording)
        rows = rows[splits.split[rows] >= 0]
        if not len(rows):
            continue
        chosen = splits.split[rows]
        breaks = np.flatnonzero((np.diff(chosen) != 0) | (np.diff(index.frame[rows]) != 1)) + 1
        runs.extend(
            {
                "recording": recording,
                "split": SPLIT_NAMES[int(splits.split[members[0]])],
                "first_source_frame": int(index.source_frame[members[0]]),
                "last_source_frame": int(index.source_frame[members[-1]]),
                "point_clouds": len(members),
            }
            for members in np.split(rows, breaks)
        )
    return runs


def read_assignment(build: Path) -> dict[str, dict[str, IntArray]]:
    """The split lists on disk as split name -> recording -> store frame indices (sorted), checked.

    Every line must name a frame of the build, of a recording of the list's subset, and no
    frame may be listed twice (in one list or two).

    Raises:
        SplitError: the build has no split lists, or a line is wrong (file and line named).
    """
    build = Path(build)
    root = build / SPLITS_DIR
    if not (root / SPLITS_FILE).is_file():
        raise SplitError(f"{build}: has no split lists ({SPLITS_DIR}/{SPLITS_FILE}); run dustdata split first")
    plan = SplitPlan.from_splits_file(build)
    index, subset_of = frame_index(build)
    frames = {
        (str(name), int(source)): int(frame)
        for name, source, frame in zip(index.recording, index.source_frame, index.frame, strict=True)
    }
    chosen: dict[str, dict[str, list[int]]] = {name: {} for name in SPLIT_NAMES}
    seen: dict[tuple[str, int], str] = {}
    for subset, target in plan.targets:
        if target is None:
            continue
        for split in SPLIT_NAMES:
            path = root / subset / f"{split}.txt"
            for number, key in _list_entries(path):
                where = f"{path}:{number}"
                if key not in frames or subset_of.get(key[0]) != subset:
                    raise SplitError(f"{where}: {key[0]}/{key[1]} is not a frame of subset {subset} in {build}")
                if key in seen:
                    raise SplitError(f"split leak: {where}: {key[0]}/{key[1]} is also listed in {seen[key]}")
                seen[key] = where
                chosen[split].setdefault(key[0], []).append(frames[key])
    return {
        split: {name: np.asarray(sorted(values), dtype=np.int64) for name, values in sorted(by_name.items())}
        for split, by_name in chosen.items()
    }


def _list_entries(path: Path) -> list[tuple[int, tuple[str, int]]]:
    """``(line number, (recording, source frame))`` of every line of a split list."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise SplitError(f"{path}: cannot read the split list ({error})") from error
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        recording, slash, frame = line.rpartition("/")
        if not slash or not recording or not frame.isdigit():
            raise SplitError(f"{path}:{number}: {line!r} is not <recording>/<source frame>")
        entries.append((number, (recording, int(frame))))
    return entries


def split_build(build: Path, plan: SplitPlan, counted: CountedDust | None = None) -> Splits:
    """Compute, check and write a build's split lists; warn about splits left empty (``counted``: compute_splits)."""
    splits = compute_splits(build, plan, counted)
    write_splits(build, splits)
    for warning in splits.warnings:
        warnings.warn(warning, stacklevel=2)
    return splits


_LINE = re.compile(rf"(?P<recording>{NAME_PATTERN[1:-1]})/(?P<frame>0|[1-9][0-9]*)")

#: subset -> split -> (recording, source frame), in file order.
SplitLists = dict[str, dict[str, list[tuple[str, int]]]]


def read_split_lists(build: Path) -> SplitLists:
    """Every subset's split lists in ``build`` (subsets by name); empty when it has none.

    Raises:
        StoreError: a list is missing beside its siblings, unreadable, or has a malformed line.
    """
    root = build / SPLITS_DIR
    if not root.is_dir():
        return {}
    lists: SplitLists = {}
    for folder in sorted(entry for entry in root.iterdir() if entry.is_dir()):
        if not re.fullmatch(NAME_PATTERN, folder.name):
            continue  # not a subset's folder (hidden, or a leftover of an interrupted write)
        lists[folder.name] = {split: _read_list(folder / f"{split}.txt") for split in SPLIT_NAMES}
    return lists


def _read_list(path: Path) -> list[tuple[str, int]]:
    """The (recording, source frame) entries of one list file, in file order."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as error:
        raise StoreError(f"{path}: missing split list (run dustdata split again)") from error
    except (OSError, UnicodeDecodeError) as error:
        raise StoreError(f"{path}: cannot read the split list: {error}") from error
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()  # the final newline ends the last line
    entries = []
    for number, line in enumerate(lines, start=1):
        match = _LINE.fullmatch(line)
        if match is None:
            shown = line if len(line) <= 60 else line[:57] + "..."
            raise StoreError(f"{path}: line {number}: {shown!r} is not <recording>/<source frame>")
        entries.append((match["recording"], int(match["frame"])))
    return entries
