"""CPU of the moving-sensor pre-label, function by function, warm and in-process: run as a script.

Builds CONFIG once (``--jobs 1``, into a temporary folder) and keeps what the
worker hands to the moving pre-labeler: each moving recording's reference
frames, data frames and parameters. Then, ``--repeats`` times, builds each
reference map again and labels the frames again (a fresh ``SolidObjects`` per
recording, frames in order), timing each function below in thread CPU (a
function's time includes the functions it calls). With ``--against CHECKOUT``
the other checkout's ``moving.py``, ``moving_cues.py``, ``moving_components.py``,
``moving_continuity.py`` and ``voxels.py`` (the rest of dustdata is this one's)
are run too, alternating with this checkout's repeat by repeat, so both meet
the same load. Prints per function the best and median over the repeats and a
SHA-256 of every labeled frame's label, score and cue columns and of the
reference maps' local surfaces: equal digests, the same bytes. Warm and
without the build around it; the whole command's figures are
``step_profile.py``'s.

Usage: python benchmarks/moving_cues.py CONFIG [--repeats N] [--against CHECKOUT]
"""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from replay_timing import alternate, arguments, foreign, install, print_table, recorded

if TYPE_CHECKING:
    from types import ModuleType

#: The functions timed: (module, attribute path, label).
TIMED = (
    ("moving", "prelabel_moving", "prelabel_moving (all of it)"),
    ("moving", "MovingReference.support_distance", "support_distance (also cues off)"),
    ("moving", "_near_surface_dust", "_near_surface_dust"),
    ("moving_cues", "LocalSurfaces.distance", "  LocalSurfaces.distance"),
    ("moving", "MovingReference.build", "MovingReference.build"),
    ("moving_cues", "LocalSurfaces.build", "  LocalSurfaces.build"),
    ("moving_cues", "SolidObjects.__call__", "SolidObjects.__call__"),
    ("moving_cues", "SolidObjects._persistent", "  _persistent"),
    ("moving_cues", "local_thickness", "    local_thickness"),
    ("moving_cues", "_thick_nearest", "    _thick_nearest"),
    ("moving_components", "pairs_within", "  pairs_within (both pair searches)"),
    ("moving_components", "components|_components", "  components (older: + its pair search)"),
    ("moving_components", "neighbourhood_share|_neighbourhood_share", "  neighbourhood_share (older: + search)"),
    ("moving_cues", "vertical_surfaces", "  vertical_surfaces"),
    ("moving_cues", "solid_foreground", "  solid_foreground (static_cues)"),
    ("moving_cues", "behind_veil", "  behind_veil"),
)


@dataclass
class Recorded:
    """One moving recording as the worker labeled it."""

    reference_frames: list[Any]
    params: Any
    frames: list[Any] = field(default_factory=list)


def record(config: Path) -> list[Recorded]:
    """Build ``config`` and keep the moving pre-labeler's inputs, per recording."""
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415
    from dustdata.steps.prelabel import moving  # noqa: PLC0415 - where the worker takes its labeler from

    recordings: dict[int, Recorded] = {}
    reference_frames: dict[int, list[Any]] = {}
    build, labeler = moving.MovingReference.build, moving.prelabel_moving

    def keep_reference(frames: Any, params: Any) -> Any:
        kept = list(frames)
        reference = build(kept, params)
        reference_frames[id(reference)] = kept
        return reference

    def keep(frame: Any, reference: Any, params: Any, solid: Any = None) -> Any:
        recorded = recordings.setdefault(id(solid), Recorded(reference_frames[id(reference)], params))
        recorded.frames.append(frame)
        return labeler(frame, reference, params, solid)

    moving.MovingReference.build = keep_reference  # type: ignore[method-assign]
    moving.prelabel_moving = keep
    try:
        with tempfile.TemporaryDirectory() as out:
            build_dataset(config, Path(out) / "build", jobs=1, force=True)
    finally:
        moving.MovingReference.build = build  # type: ignore[method-assign]
        moving.prelabel_moving = labeler
    return list(recordings.values())


def replay(modules: dict[str, ModuleType], recordings: list[Recorded]) -> str:
    """Build the references and label every recorded frame again, in order; the digest of the results."""
    moving, moving_cues = modules["moving"], modules["moving_cues"]
    digest = hashlib.sha256()
    references: dict[int, Any] = {}
    for recording in recordings:
        key = id(recording.reference_frames)  # the worker builds a shared reference once
        if key not in references:
            references[key] = moving.MovingReference.build(recording.reference_frames, recording.params)
            surfaces = references[key].surfaces
            if surfaces is not None:
                for array in (surfaces.keys, surfaces.normals, surfaces.offsets, surfaces.thickness_m):
                    digest.update(np.ascontiguousarray(array).tobytes())
        solid = moving_cues.SolidObjects(recording.params)
        for frame in recording.frames:
            labeled = moving.prelabel_moving(frame, references[key], recording.params, solid)
            for column in ("label", "prelabel_score", "prelabel_cue"):
                digest.update(np.ascontiguousarray(labeled.points[column]).tobytes())
    return digest.hexdigest()


def main() -> None:
    args = arguments(__doc__.splitlines()[0], "moving.py")
    recordings = recorded(record, args.config, "no moving recording was pre-labeled against a map")
    from dustdata.steps.prelabel import moving, moving_components, moving_cues  # noqa: PLC0415

    checkouts = {"this": {"moving": moving, "moving_cues": moving_cues, "moving_components": moving_components}}
    if args.against is not None:
        names = ("voxels", "moving_continuity", "moving_components", "moving_cues", "moving")
        checkouts["against"] = foreign(args.against, names)  # an older checkout has no moving_components
    seconds = {name: dict[str, float]() for name in checkouts}
    for name, modules in checkouts.items():
        install(modules, seconds[name], TIMED)
    timings, digests = alternate(
        list(checkouts), lambda name: replay(checkouts[name], recordings), seconds, TIMED, args.repeats
    )
    frames = sum(len(recording.frames) for recording in recordings)
    print_table(f"{len(recordings)} moving recording(s), {frames} frames", timings, digests, TIMED, args.repeats)


if __name__ == "__main__":
    main()
