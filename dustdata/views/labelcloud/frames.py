"""What a labelCloud project reads from a build: its recordings and their frames, labels current.

Frames come from the store with the manual-label layer applied on top, so a project shows
labels imported since the last build. A reverted label set is the one change the overlay
cannot show (the store keeps only the labels the build applied), so a build whose label
files went away since it was built must be rebuilt first.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.build.state import read_state
from dustdata.dataset.label_keys import load_manual_labels
from dustdata.dataset.labels import label_files
from dustdata.dataset.manifest import MANIFEST_FILE
from dustdata.dataset.store import iter_frames, read_frames
from dustdata.errors import StoreError
from dustdata.files import check_name
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED
from dustdata.steps.extract import parse_frame_slice
from dustdata.views.labelcloud.clouds import exported_mask
from dustdata.views.labelcloud.project import ProjectError

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame


@dataclass(frozen=True, slots=True)
class BuildView:
    """A built dataset as the project commands see it."""

    path: Path
    manifest: dict[str, Any]
    kinds: dict[str, str]
    frame_counts: dict[str, int]

    @classmethod
    def open(cls, build: Path) -> BuildView:
        """Read a build's manifest and frame table.

        Raises:
            StoreError: ``build`` is not a build.
        """
        path = build / MANIFEST_FILE
        try:
            manifest = json.loads(path.read_text(encoding="utf-8"))
            kinds = {str(entry["name"]): str(entry["kind"]) for entry in manifest["recordings"]}
        except FileNotFoundError as error:
            raise StoreError(f"{build}: not a dustdata build (no {MANIFEST_FILE})") from error
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise StoreError(f"{path}: not a dustdata build manifest: {error}") from error
        names = read_frames(build).column("recording").to_pylist()
        counts = {name: names.count(name) for name in kinds}
        return cls(build, manifest, kinds, counts)

    def recordings(self, wanted: Sequence[str]) -> list[str]:
        """The recordings asked for (all when none), checked to be in the build.

        Raises:
            ProjectError: a recording is not in the build.
        """
        for name in wanted:
            check_name(name, "recording")
            if name not in self.kinds:
                known = ", ".join(sorted(self.kinds)) or "none"
                raise ProjectError(f"{self.path}: has no recording {name!r} (it has: {known})")
        return sorted(set(wanted)) if wanted else sorted(self.kinds)

    def frame_indices(self, recording: str, frames: str | None) -> list[int]:
        """The dataset frame indices of ``recording`` that a ``--frames`` slice picks.

        Raises:
            ProjectError: the slice is not python slice syntax.
        """
        count = self.frame_counts.get(recording, 0)
        if frames is None:
            return list(range(count))
        try:
            selection = parse_frame_slice(frames)
        except ValueError as error:
            raise ProjectError(f"--frames {frames}: {error}") from error
        return list(range(*selection.indices(count)))

    def check_labels_built(self, recording: str) -> None:
        """Refuse a recording whose build applied label files that are gone (a revert not rebuilt).

        Raises:
            ProjectError: a label file the build read no longer exists.
        """
        state = read_state(self.path, recording) or {}
        built = {key.split(":", 1)[1] for key in state.get("stats", {}) if key.startswith("out:")}
        present = {path.relative_to(self.path).as_posix() for path in label_files(self.path, recording)}
        gone = sorted(built - present)
        if gone:
            raise ProjectError(
                f"{self.path}: recording {recording} was built with {gone[0]}, which is gone (reverted?); "
                f"run dustdata build to apply the labels as they are now"
            )

    def frames(self, recording: str, indices: Sequence[int] | None = None) -> Iterator[Frame]:
        """The recording's frames (those of ``indices``), current manual labels applied, exported points only."""
        wanted = None if indices is None else set(indices)
        manual = load_manual_labels(self.path, recording)
        for frame in iter_frames(self.path, recording):
            if wanted is not None and frame.frame not in wanted:
                continue
            yield manual.apply(frame).select(exported_mask(frame))


def initial_classes(frame: Frame) -> npt.NDArray[np.int8]:
    """The class each point starts with: its label, or for unlabeled points the side its score leans to."""
    label = frame.points["label"]
    score = frame.points.get("prelabel_score")
    leans_dust = score > 0.5 if score is not None else np.zeros(frame.n_points, dtype=bool)
    dust = (label == LABEL_DUST) | ((label == LABEL_UNLABELED) & leans_dust)
    return np.where(dust, LABEL_DUST, LABEL_NONDUST).astype(np.int8)
