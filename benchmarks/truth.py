"""CPU of comparing pre-labels with ground truth, function by function, warm and in-process: run as a script.

Builds CONFIG once (``--jobs 1``, into a temporary folder) and keeps what the
worker hands to the truth path: each recording's truth file and the frames it
classifies (their key and label columns). Then, ``--repeats`` times, loads each
truth file again, classifies every frame and counts it as the build does
(``TruthCounts.add`` and ``RecordingSummary.add``), timing each function below
in thread CPU (a function's time includes the functions it calls). With
``--against CHECKOUT`` the other checkout's ``dataset/truth.py`` and
``dataset/manifest.py`` (the rest of dustdata is this one's) run as well,
alternating with this checkout's repeat by repeat, so both meet the same load.
Prints per function the best and median over the repeats, the same of their sum, and a SHA-256 of
every frame's dust and confounder booleans and of the counts: equal digests,
the same results. Warm and without the build around it; the whole command's
figures are ``step_profile.py``'s.

Usage: python benchmarks/truth.py CONFIG [--repeats N] [--against CHECKOUT]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from replay_timing import alternate, foreign, install, print_table, recorded

if TYPE_CHECKING:
    from types import ModuleType

#: The functions timed: (module, attribute path or paths, the first found timed, label).
TIMED = (
    ("truth", "TruthLookup.load", "TruthLookup.load"),
    ("truth", "_read_keys", "  _read_keys"),
    ("truth", "TruthLookup.classify", "TruthLookup.classify"),
    ("truth", "_FrameKeys.member", "  _FrameKeys.member (a search each)"),
    ("truth", "_FrameKeys.members", "  _FrameKeys.members (both at once)"),
    ("truth", "_FrameKeys._tabled", "    _FrameKeys._tabled"),
    ("truth", "_searched", "    _searched (the fallback)"),
    ("manifest", "TruthCounts.add", "TruthCounts.add"),
    ("manifest", "RecordingSummary.add", "RecordingSummary.add"),
)

#: The point columns the truth path reads (the rest are dropped from the kept frames).
KEPT_COLUMNS = ("ring", "column", "echo", "label", "label_source")


@dataclass
class Recorded:
    """One recording's truth file and the frames the worker classified."""

    truth: Path
    name: str
    frames: list[Any] = field(default_factory=list)


def record(config: Path) -> list[Recorded]:
    """Build ``config`` and keep the truth path's inputs, per recording."""
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415
    from dustdata.dataset.truth import TruthLookup  # noqa: PLC0415

    recordings: list[Recorded] = []
    load, classify = TruthLookup.__dict__["load"], TruthLookup.classify

    def keeping_load(cls: type[TruthLookup], path: Path, recording: str) -> TruthLookup:
        recordings.append(Recorded(path, recording))
        return load.__func__(cls, path, recording)  # type: ignore[no-any-return]

    def keeping_classify(self: TruthLookup, frame: Any) -> Any:
        points = {name: frame.points[name] for name in KEPT_COLUMNS if name in frame.points}
        recordings[-1].frames.append(replace(frame, points=points))
        return classify(self, frame)

    TruthLookup.load = classmethod(keeping_load)  # type: ignore[method-assign, assignment]
    TruthLookup.classify = keeping_classify  # type: ignore[method-assign]
    try:
        with tempfile.TemporaryDirectory() as out:
            build_dataset(config, Path(out) / "build", jobs=1, force=True)
    finally:
        TruthLookup.load, TruthLookup.classify = load, classify  # type: ignore[method-assign]
    return [recording for recording in recordings if recording.frames]


def replay(modules: dict[str, ModuleType], recordings: list[Recorded]) -> str:
    """Load, classify and count every recorded frame again with ``modules``; the digest of the results."""
    truth, manifest = modules["truth"], modules["manifest"]
    digest = hashlib.sha256()
    for recording in recordings:
        lookup = truth.TruthLookup.load(recording.truth, recording.name)
        counts = manifest.TruthCounts()
        summary = manifest.RecordingSummary(recording.name, "", "", "", "", [])
        for frame in recording.frames:
            dust, confounder = lookup.classify(frame)
            counts.add(frame.points["label"] == 1, dust, confounder)
            summary.add(frame)
            digest.update(np.packbits(dust).tobytes())
            digest.update(b"-" if confounder is None else np.packbits(confounder).tobytes())
        summary.truth = counts
        digest.update(json.dumps(summary.to_json(), sort_keys=True).encode())
    return digest.hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--against", type=Path, help="another checkout, alternated with this one")
    args = parser.parse_args()
    if args.against is not None and not (args.against / "dustdata" / "dataset" / "truth.py").is_file():
        parser.error(f"{args.against}: not a dustdata checkout (no dustdata/dataset/truth.py)")
    recordings = recorded(record, args.config, "no recording has ground truth")
    from dustdata.dataset import manifest, truth  # noqa: PLC0415

    checkouts = {"this": {"truth": truth, "manifest": manifest}}
    if args.against is not None:
        checkouts["against"] = foreign(args.against, ("truth", "manifest"), package="dustdata.dataset")
    seconds = {name: dict[str, float]() for name in checkouts}
    for name, modules in checkouts.items():
        install(modules, seconds[name], TIMED)
    timings, digests = alternate(
        list(checkouts), lambda name: replay(checkouts[name], recordings), seconds, TIMED, args.repeats
    )
    frames = sum(len(recording.frames) for recording in recordings)
    points = sum(frame.n_points for recording in recordings for frame in recording.frames)
    heading = f"{len(recordings)} recording(s) with ground truth, {frames} frames, {points} points"
    print_table(heading, timings, digests, TIMED, args.repeats)
    top = [label for _, _, label in TIMED if not label.startswith(" ")]
    for name, found in timings.items():  # each repeat's sum of the outermost functions: the whole truth path
        totals = [sum(found[label][repeat] for label in top) for repeat in range(args.repeats)]
        best, median = min(totals), statistics.median(totals)
        print(f"{name}: the truth path (the unindented rows summed) {best:.3f} s best, {median:.3f} median")


if __name__ == "__main__":
    main()
