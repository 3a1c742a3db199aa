"""CPU of the static-sensor pre-label, function by function, warm and in-process: run as a script.

Builds CONFIG once (``--jobs 1``, into a temporary folder) and keeps what the
worker hands to each static recording's reference and labeler: the reference
frames, parameters and frames. Then, ``--repeats`` times, builds each
reference again and labels the frames (a fresh ``StaticLabeler`` per
recording, frames in order), timing each function below
in thread CPU (a function's time includes the functions it calls). With
``--against CHECKOUT`` the other checkout's ``static.py``, ``static_cues.py``,
``static_sweeps.py``, ``static_attached.py`` and ``pixel_images.py`` (the rest
of dustdata is this one's, the references too) run as well, alternating with
this checkout's repeat by repeat, so both meet the same load. ``--cues-off``
also labels with every static cue off, each checkout (the range test alone):
the floor the cues add to. Prints per function the best and median over the
repeats and a SHA-256 of every reference's images and every labeled frame's
label, score and cue columns: equal digests, the same bytes. Warm and without the build around it; the
whole command's figures are ``step_profile.py``'s.

Usage: python benchmarks/static_cues.py CONFIG [--repeats N] [--against CHECKOUT] [--cues-off]
"""

from __future__ import annotations

import hashlib
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from replay_timing import alternate, arguments, foreign, install, print_table, recorded

if TYPE_CHECKING:
    from types import ModuleType

#: The functions timed: (module, attribute path or paths, the first found timed, label).
TIMED = (
    ("static", "StaticReference.build", "StaticReference.build"),
    ("static", "_order_statistic", "  _order_statistic"),
    ("static", "_range_image", "  _range_image"),
    ("static", "StaticLabeler.__call__", "StaticLabeler (all of it)"),
    ("static", "_labeled", "  _labeled"),
    ("static", "_range_test", "    _range_test (also cues off)"),
    ("static", "_unexplained", "      _unexplained"),
    ("static_cues", "veiling_at|veiling_returns", "    veiling_at"),
    ("static_cues", "components_at|coherent_components", "    coherent_components"),
    ("static_cues", "_NeighbourPairs.__init__", "      _NeighbourPairs"),
    ("static_cues", "_ridge_members", "      _ridge_members"),
    ("static_sweeps", "persisting_at|persisting_solid", "    persisting_solid"),
    ("static_sweeps", "SolidImage._of_columns", "    SolidImage (built)"),
    ("static_sweeps", "SolidImage.at|SolidImage.of", "      SolidImage.at"),
    ("static_sweeps", "SolidImage.of_returns", "      SolidImage.of_returns"),
    ("static_sweeps", "steady_foreground", "    steady_foreground"),
    ("static_sweeps", "_steady_counts", "      _steady_counts"),
    ("static", "_attach", "    _attach"),
    ("static_attached", "attached_returns", "      attached_returns"),
    ("static_attached", "Window.anchors", "      Window.anchors"),
    ("static", "with_labels", "    with_labels"),
)

#: The modules run from the other checkout, in import order (each imports only earlier ones); a module
#: it does not have is skipped, and its functions are looked up in the others (static_cues held those
#: of static_sweeps before).
MODULES = ("pixel_images", "static_cues", "static_sweeps", "static_attached", "static")

#: The reference's images, in the digest.
REFERENCE_IMAGES = ("surface_m", "pixel_surface_m", "return_fraction", "hiding", "own_front_below_mm")

#: Every static cue, off for ``--cues-off``.
CUES = ("surface_match", "second_return", "coherence", "persistence", "persistent_components")
CUES_REST = ("steady_foreground", "attached")


@dataclass
class Recorded:
    """One static recording as the worker labeled it."""

    reference_frames: list[Any]
    params: Any
    frames: list[Any] = field(default_factory=list)


def record(config: Path) -> list[Recorded]:
    """Build ``config`` and keep the static labelers' inputs, per recording."""
    from dustdata.build.pipeline import build_dataset  # noqa: PLC0415
    from dustdata.steps.prelabel import static  # noqa: PLC0415 - where the worker takes its labeler from

    recordings: list[Recorded] = []
    labeler_class, reference_class = static.StaticLabeler, static.StaticReference
    reference_frames: list[Any] = []  # of the reference built last: the worker labels with it next

    class KeepingReference(reference_class):  # type: ignore[misc, valid-type]
        @classmethod
        def build(cls, frames: Any, params: Any) -> Any:
            reference_frames[:] = list(frames)
            return reference_class.build(iter(reference_frames), params)

    class Keeping(labeler_class):  # type: ignore[misc, valid-type]
        def __init__(self, reference: Any, params: Any) -> None:
            super().__init__(reference, params)
            self.recorded = Recorded(list(reference_frames), params)
            recordings.append(self.recorded)

        def __call__(self, frame: Any) -> Any:
            self.recorded.frames.append(frame)
            return super().__call__(frame)

    static.StaticLabeler, static.StaticReference = Keeping, KeepingReference
    try:
        with tempfile.TemporaryDirectory() as out:
            build_dataset(config, Path(out) / "build", jobs=1, force=True)
    finally:
        static.StaticLabeler, static.StaticReference = labeler_class, reference_class
    return [recording for recording in recordings if recording.frames]


def replay(static: ModuleType, recordings: list[Recorded], cues_off: bool = False) -> str:
    """Build every reference and label every recorded frame again, in order, with ``static``'s; the digest of both."""
    digest = hashlib.sha256()
    for recording in recordings:
        params = recording.params
        reference = static.StaticReference.build(iter(recording.reference_frames), params)
        for image in REFERENCE_IMAGES:
            digest.update(np.ascontiguousarray(getattr(reference, image)).tobytes())
        if cues_off:
            params = replace(params, **dict.fromkeys(CUES + CUES_REST, False))
        labeler = static.StaticLabeler(reference, params)
        for frame in recording.frames:
            labeled = labeler(frame)
            for column in ("label", "prelabel_score", "prelabel_cue"):
                digest.update(np.ascontiguousarray(labeled.points[column]).tobytes())
    return digest.hexdigest()


def main() -> None:
    args = arguments(__doc__.splitlines()[0], "static.py", cues_off=True)
    recordings = recorded(record, args.config, "no static recording was pre-labeled")
    from dustdata.steps.prelabel import (  # noqa: PLC0415
        pixel_images,
        static,
        static_attached,
        static_cues,
        static_sweeps,
    )

    this = {"pixel_images": pixel_images, "static_cues": static_cues, "static_sweeps": static_sweeps}
    checkouts = {"this": this | {"static_attached": static_attached, "static": static}}
    if args.against is not None:
        checkouts["against"] = foreign(args.against, MODULES)
    seconds = {name: dict[str, float]() for name in checkouts}
    for name, modules in checkouts.items():
        install(modules, seconds[name], TIMED)
    runs = dict(checkouts)
    if args.cues_off:  # the same wrapped functions: their seconds go to whichever run is on
        for name, modules in checkouts.items():
            runs[f"{name} off"] = modules
            seconds[f"{name} off"] = seconds[name]
    timings, digests = alternate(
        list(runs),
        lambda name: replay(runs[name]["static"], recordings, cues_off=name.endswith(" off")),
        seconds,
        TIMED,
        args.repeats,
    )
    frames = sum(len(recording.frames) for recording in recordings)
    print_table(f"{len(recordings)} static recording(s), {frames} frames", timings, digests, TIMED, args.repeats)


if __name__ == "__main__":
    main()
