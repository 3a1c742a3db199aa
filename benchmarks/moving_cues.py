"""CPU of the moving-sensor pre-label cues, function by function, warm and in-process: run as a script.

Builds CONFIG once (``--jobs 1``, into a temporary folder) and keeps what the
worker hands to ``prelabel_moving`` (each moving recording's frames, its
reference map and parameters); then labels those frames again ``--repeats``
times, each recording with a fresh ``SolidObjects`` (frames in order), and
times each cue function in thread CPU (a function's time includes the
functions it calls). Prints per function the best and median over the repeats,
and a SHA-256 of every relabeled frame's label, score and cue columns plus the
local surface model: two checkouts whose digests agree labeled the recorded
frames byte-identically. Warm (numba, scipy and the data loaded) and without
the build around it: the whole command's figures are ``step_profile.py``'s.

Usage: python benchmarks/moving_cues.py CONFIG [--repeats N]
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: The functions timed: (module attribute path, label).
TIMED = (
    ("moving.prelabel_moving", "prelabel_moving (all of it)"),
    ("moving.MovingReference.support_distance", "support_distance (also cues off)"),
    ("moving._near_surface_dust", "_near_surface_dust"),
    ("moving_cues.LocalSurfaces.distance", "  LocalSurfaces.distance"),
    ("moving_cues.LocalSurfaces.build", "LocalSurfaces.build (per reference)"),
    ("moving_cues.SolidObjects.__call__", "SolidObjects.__call__"),
    ("moving_cues.SolidObjects._persistent", "  _persistent"),
    ("moving_cues.local_thickness", "    local_thickness"),
    ("moving_cues._components", "  _components"),
    ("moving_cues._neighbourhood_share", "  _neighbourhood_share"),
    ("moving_cues.vertical_surfaces", "  vertical_surfaces"),
    ("moving_cues.solid_foreground", "  solid_foreground (static_cues)"),
    ("moving_cues.behind_veil", "  behind_veil"),
    ("moving_cues.second_return_gap", "second_return_gap (both callers)"),
)


@dataclass
class Recorded:
    """One moving recording as the worker labeled it."""

    reference: Any
    params: Any
    frames: list[Any] = field(default_factory=list)


def record(config: Path) -> list[Recorded]:
    """Build ``config`` and keep what ``prelabel_moving`` was called with, per recording."""
    from dustdata.build import worker  # noqa: PLC0415
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415

    recordings: dict[int, Recorded] = {}
    labeler = worker.prelabel_moving

    def keep(frame: Any, reference: Any, params: Any, solid: Any = None) -> Any:
        recordings.setdefault(id(solid), Recorded(reference, params)).frames.append(frame)
        return labeler(frame, reference, params, solid)

    worker.prelabel_moving = keep
    try:
        with tempfile.TemporaryDirectory() as out:
            build_dataset(config, Path(out) / "build", jobs=1, force=True)
    finally:
        worker.prelabel_moving = labeler
    return list(recordings.values())


def install(seconds: dict[str, float]) -> None:
    """Wrap the timed functions where their callers look them up."""
    from dustdata.steps.prelabel import moving, moving_cues  # noqa: PLC0415

    modules = {"moving": moving, "moving_cues": moving_cues}
    for path, label in TIMED:
        module_name, *owner_path, name = path.split(".")
        owner: Any = modules[module_name]
        for part in owner_path:
            owner = getattr(owner, part)
        original = getattr(owner, name)

        def timed(*args: Any, _original: Any = original, _label: str = label, **kwargs: Any) -> Any:
            started = time.thread_time()
            try:
                return _original(*args, **kwargs)
            finally:
                seconds[_label] = seconds.get(_label, 0.0) + time.thread_time() - started

        setattr(owner, name, functools.wraps(original)(timed))
        if not owner_path:  # a module function: the other module may hold it under the same name
            for other in modules.values():
                if getattr(other, name, None) is original:
                    setattr(other, name, getattr(owner, name))


def replay(recordings: list[Recorded]) -> str:
    """Label every recorded frame again, in order; the digest of the labels and the surface model."""
    from dustdata.steps.prelabel import moving, moving_cues  # noqa: PLC0415

    digest = hashlib.sha256()
    modeled: set[int] = set()
    for recording in recordings:
        reference = recording.reference
        if reference.surfaces is not None and id(reference) not in modeled:  # the reference is built once
            modeled.add(id(reference))
            surfaces = moving_cues.LocalSurfaces.build(reference.map_points, recording.params.surface_cell_m)
            for array in (surfaces.keys, surfaces.normals, surfaces.offsets, surfaces.thickness_m):
                digest.update(np.ascontiguousarray(array).tobytes())
        solid = moving_cues.SolidObjects(recording.params)
        for frame in recording.frames:
            labeled = moving.prelabel_moving(frame, recording.reference, recording.params, solid)
            for column in ("label", "prelabel_score", "prelabel_cue"):
                digest.update(np.ascontiguousarray(labeled.points[column]).tobytes())
    return digest.hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    recordings = record(args.config)
    frames = sum(len(recording.frames) for recording in recordings)
    seconds: dict[str, float] = {}
    install(seconds)
    runs: dict[str, list[float]] = {label: [] for _, label in TIMED}
    digests = set()
    for _ in range(args.repeats):
        seconds.clear()
        digests.add(replay(recordings))
        for label, values in runs.items():
            values.append(seconds.get(label, 0.0))
    print(f"{len(recordings)} moving recording(s), {frames} frames; thread CPU s over {args.repeats} repeats")
    print(f"{'function':36s} {'best':>7s} {'median':>7s}")
    for label, values in runs.items():
        print(f"{label:36s} {min(values):7.3f} {statistics.median(values):7.3f}")
    print("labels sha256:", " / ".join(sorted(digests)), "(differs between repeats!)" if len(digests) > 1 else "")


if __name__ == "__main__":
    main()
