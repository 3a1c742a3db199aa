"""``dustdata labelcloud import``: an annotated project into the build's manual-label layer.

Everything is checked before anything is written: the class file still means nondust and
dust, no file in the project's folders is foreign, every cloud and sidecar is the one
exported (an edited cloud no longer matches its labels), every segmentation file has one
known class id per exported point, and the build still holds the exported points (same
identities and coordinates). Then every exported point gets the class the annotator left
(a project is reviewed whole), written as one label set with its provenance; points that
already carry exactly these manual labels make the import a no-op. The report counts, per
frame and in total, the points changed against what was exported and the pre-label
precision and recall those changes imply (on the points the pre-labeler had labeled), and,
where the build has ``prelabel_cue``, the changes per cue that had decided the point: which
cue the annotator found wrong.
"""

from __future__ import annotations

import getpass
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from dustdata.dataset.label_keys import load_manual_labels
from dustdata.dataset.label_log import LabelSet, write_label_set
from dustdata.dataset.labels import point_keys
from dustdata.dataset.manifest import TruthCounts
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_PRELABEL
from dustdata.steps.extract import source_frame
from dustdata.views.cue_names import cue_name
from dustdata.views.labelcloud.clouds import read_segmentation
from dustdata.views.labelcloud.frames import BuildView
from dustdata.views.labelcloud.project import (
    CLOUDS_DIR,
    IMPORT_KIND,
    MANIFEST_FILE,
    SEGMENTATION_DIR,
    SIDECARS_DIR,
    ProjectError,
    ProjectFrame,
    check_classes,
    frames_by_recording,
    read_manifest,
    sha256_file,
)
from dustdata.views.labelcloud.sidecars import Sidecar, points_digest

if TYPE_CHECKING:
    from collections.abc import Sequence
    from pathlib import Path

    import numpy.typing as npt


@dataclass(frozen=True, slots=True)
class FrameChanges:
    """What the annotator changed in one frame, against what was exported."""

    stem: str
    points: int
    to_nondust: int
    to_dust: int
    were_unlabeled: int
    prelabels: TruthCounts
    #: Changed points per code of the cue that had decided them (empty without ``prelabel_cue``).
    by_cue: dict[int, int] = field(default_factory=dict)

    def describe(self) -> str:
        """One line."""
        unlabeled = f" ({self.were_unlabeled} of them unlabeled before)" if self.were_unlabeled else ""
        return (
            f"{self.stem}: {self.points} points, {self.to_nondust} dust -> nondust, "
            f"{self.to_dust} nondust -> dust{unlabeled}"
        )


@dataclass(slots=True)
class ImportReport:
    """What an import found and did."""

    project: Path
    frames: list[FrameChanges] = field(default_factory=list)
    label_set: LabelSet | None = None
    written: bool = False
    dry_run: bool = False

    @property
    def by_cue(self) -> dict[int, int]:
        """Changed points per deciding cue code, all frames."""
        total: dict[int, int] = {}
        for frame in self.frames:
            for code, count in frame.by_cue.items():
                total[code] = total.get(code, 0) + count
        return dict(sorted(total.items()))

    @property
    def prelabels(self) -> TruthCounts:
        """The pre-labels' confusion counts against the imported labels, all frames."""
        total = TruthCounts()
        for frame in self.frames:
            total = total.merged(frame.prelabels)
        return total

    def describe(self) -> str:
        """Per-frame lines, the totals, and what was written."""
        counts = self.prelabels
        precision, recall = ("n/a" if value is None else f"{value:.4f}" for value in (counts.precision, counts.recall))
        judged = counts.true_positive + counts.false_positive + counts.false_negative + counts.true_negative
        lines = [frame.describe() for frame in self.frames]
        lines.append(
            f"total: {len(self.frames)} frames, {sum(f.points for f in self.frames)} points, "
            f"{sum(f.to_nondust for f in self.frames)} dust -> nondust, {sum(f.to_dust for f in self.frames)} "
            f"nondust -> dust; pre-label precision {precision}, recall {recall} (on {judged} pre-labeled points)"
        )
        if self.by_cue:
            lines.append(
                "changes by the cue that had decided the point: "
                + ", ".join(f"{cue_name(code)} {count}" for code, count in self.by_cue.items())
            )
        if self.dry_run:
            lines.append("dry run: nothing written")
        elif self.written and self.label_set is not None:
            lines.append(
                f"wrote manual label set {self.label_set.id} ({self.label_set.rows} points, "
                f"{', '.join(self.label_set.recordings)}); run dustdata build to apply it"
            )
        else:
            lines.append("these labels are already in the manual-label layer: nothing written")
        return "\n".join(lines)


def import_project(build: Path, project: Path, *, dry_run: bool = False, annotator: str | None = None) -> ImportReport:
    """Check ``project`` against its manifest and ``build``, then write its labels (unless ``dry_run``).

    Raises:
        ProjectError: any file of the project or the build does not match what was exported.
        StoreError: ``build`` is not a build, or its label layer is invalid.
    """
    document, frames = read_manifest(project)
    check_classes(project)
    _check_foreign(project, frames)
    read = [_read_frame(project, frame) for frame in frames]
    view = BuildView.open(build)
    cues = _check_points(view, frames)
    report = ImportReport(project, dry_run=dry_run)
    tables: dict[str, list[pa.Table]] = {}
    for frame, (sidecar, classes) in zip(frames, read, strict=True):
        report.frames.append(_changes(frame.stem, sidecar, classes, cues.get(frame.stem)))
        tables.setdefault(frame.recording, []).append(sidecar.label_table(classes.astype(np.uint8)))
    merged = {recording: pa.concat_tables(parts) for recording, parts in tables.items()}
    pending = {name: table for name, table in merged.items() if not _already_labeled(build, name, table)}
    if dry_run or not pending:
        return report
    provenance: dict[str, Any] = {
        "annotator": annotator or _user(),
        "project": project.name,
        "project_manifest_sha256": sha256_file(project / MANIFEST_FILE),
        "exported_at": document.get("exported_at"),
        "changes_by_cue": {cue_name(code): count for code, count in report.by_cue.items()},
        "segmentation_sha256": {
            frame.stem: sha256_file(project / frame.files["segmentation"]["path"]) for frame in frames
        },
    }
    report.label_set, report.written = write_label_set(build, IMPORT_KIND, merged, provenance)
    return report


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def _check_foreign(project: Path, frames: Sequence[ProjectFrame]) -> None:
    """Refuse files in the project's folders that the export did not write (another project's, a copy)."""
    known = {entry["path"] for frame in frames for entry in frame.files.values()}
    for folder in (CLOUDS_DIR, SEGMENTATION_DIR, SIDECARS_DIR):
        for path in sorted((project / folder).rglob("*")):
            if path.is_file() and path.relative_to(project).as_posix() not in known:
                raise ProjectError(f"{path}: not a file this project exported; move it out (nothing was imported)")


def _read_frame(project: Path, frame: ProjectFrame) -> tuple[Sidecar, npt.NDArray[np.int8]]:
    """The frame's sidecar and edited classes, its cloud and sidecar checked unchanged."""
    for role, what in (("cloud", "point cloud"), ("sidecar", "sidecar")):
        path = project / frame.files[role]["path"]
        if not path.is_file():
            raise ProjectError(f"{path}: the {what} of {frame.stem} is missing; re-export the project")
        if sha256_file(path) != frame.files[role]["sha256"]:
            raise ProjectError(
                f"{path}: the {what} was changed since export, so its points no longer match the labels; re-export"
            )
    sidecar = Sidecar.read(project / frame.files["sidecar"]["path"])
    if len(sidecar) != frame.points:
        raise ProjectError(
            f"{project / frame.files['sidecar']['path']}: lists {len(sidecar)} points, not {frame.points}"
        )
    classes = read_segmentation(project / frame.files["segmentation"]["path"], frame.points)
    return sidecar, classes


def _check_points(view: BuildView, frames: Sequence[ProjectFrame]) -> dict[str, npt.NDArray[np.uint8]]:
    """Refuse a build that no longer holds the exported points (rebuilt with other settings, or another build).

    Returns the deciding cue of every exported point per frame stem, where the build has them.
    """
    cues: dict[str, npt.NDArray[np.uint8]] = {}
    for recording, entries in frames_by_recording(frames).items():
        if recording not in view.kinds:
            raise ProjectError(
                f"{view.path}: has no recording {recording!r}: the project was exported from another build"
            )
        wanted = {entry.source_frame: entry for entry in entries}
        for frame in view.frames(recording):
            entry = wanted.pop(source_frame(frame), None)
            if entry is not None and points_digest(frame) != entry.points_sha256:
                raise ProjectError(
                    f"{view.path}: recording {recording} source frame {entry.source_frame} holds other points than "
                    f"were exported to {entry.stem} (rebuilt with other settings, or another build); re-export"
                )
            if entry is not None and "prelabel_cue" in frame.points:
                cues[entry.stem] = frame.points["prelabel_cue"]
        if wanted:
            missing = min(wanted.values(), key=lambda item: item.source_frame)
            raise ProjectError(
                f"{view.path}: recording {recording} has no source frame {missing.source_frame} (exported as "
                f"{missing.stem}): rebuilt with another frames slice, or another build; re-export"
            )
    return cues


def _changes(
    stem: str, sidecar: Sidecar, classes: npt.NDArray[np.int8], cue: npt.NDArray[np.uint8] | None
) -> FrameChanges:
    exported = sidecar.classes
    to_nondust = (exported == LABEL_DUST) & (classes == LABEL_NONDUST)
    to_dust = (exported == LABEL_NONDUST) & (classes == LABEL_DUST)
    changed = to_nondust | to_dust
    prelabeled = sidecar.label_source == SOURCE_PRELABEL
    counts = TruthCounts()
    counts.add(sidecar.label[prelabeled] == LABEL_DUST, classes[prelabeled] == LABEL_DUST)
    return FrameChanges(
        stem=stem,
        points=len(sidecar),
        to_nondust=int(np.count_nonzero(to_nondust)),
        to_dust=int(np.count_nonzero(to_dust)),
        were_unlabeled=int(np.count_nonzero(changed & (sidecar.label == LABEL_UNLABELED))),
        prelabels=counts,
        by_cue={} if cue is None else _count_codes(cue[changed]),
    )


def _count_codes(codes: npt.NDArray[np.uint8]) -> dict[int, int]:
    counts = np.bincount(codes, minlength=1)
    return {int(code): int(counts[code]) for code in np.flatnonzero(counts)}


def _already_labeled(build: Path, recording: str, table: pa.Table) -> bool:
    """True when every row already has exactly this manual label in the layer."""
    manual = load_manual_labels(build, recording)
    columns = {name: table.column(name).to_numpy() for name in ("source_frame", "ring", "column", "echo", "label")}
    keys = point_keys(columns["source_frame"], columns["ring"], columns["column"], columns["echo"])
    hit, labels = manual.lookup(keys)
    return bool(hit.all() and (labels == columns["label"]).all())
