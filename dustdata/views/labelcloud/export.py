"""``dustdata labelcloud export``: a build's frames as a labelCloud project that opens ready to label.

Per frame: the cloud, the pre-labels as its initial segmentation (unlabeled points get the
class their score leans to), and a sidecar naming every exported point. The project
manifest records what the project was made from (the build's dataset and per-recording
fingerprints, the digest of every frame's points), when, and the hash of every file. With
``--review N`` only the N frames where a correction is most likely are exported, ranked by
their expected corrections (:mod:`~dustdata.views.labelcloud.review`: the pre-labels' scores
and deciding cues, calibrated by the labels already known), and the ranking and its
calibration go into the manifest.

The project folder is written beside its target and swapped in whole
(:func:`dustdata.files.replace_folder`). An earlier project there is replaced only when
none of its segmentation files holds edits that were not imported into this build;
labelCloud's box labels (``boxes/``) are carried over.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from dustdata import __version__
from dustdata.dataset.label_log import label_log, utc_now
from dustdata.files import replace_folder
from dustdata.steps.extract import source_frame
from dustdata.views.labelcloud.clouds import CLOUD_FORMATS, cloud_array, write_cloud, write_segmentation
from dustdata.views.labelcloud.frames import BuildView, initial_classes
from dustdata.views.labelcloud.project import (
    BOXES_DIR,
    CLASSES,
    CLASSES_FILE,
    CLOUDS_DIR,
    CONFIG_FILE,
    IMPORT_KIND,
    MANIFEST_FILE,
    PROJECT_ENTRIES,
    PROJECT_FORMAT,
    PROJECT_KIND,
    SEGMENTATION_DIR,
    SIDECARS_DIR,
    ProjectError,
    ProjectFrame,
    classes_document,
    config_ini,
    frame_stem,
    read_manifest,
    sha256_file,
    write_manifest,
)
from dustdata.views.labelcloud.review import rank_frames
from dustdata.views.labelcloud.sidecars import Sidecar, check_unique, points_digest

if TYPE_CHECKING:
    from collections.abc import Iterator, Sequence
    from pathlib import Path

    from dustdata.frame import Frame

#: Ranked frames named on the terminal (the manifest has them all).
REVIEW_SHOWN = 10


@dataclass(frozen=True, slots=True)
class ExportRequest:
    """What to export: recordings (all when empty), a dataset frame slice, a review budget, the cloud format."""

    recordings: Sequence[str] = ()
    frames: str | None = None
    review: int | None = None
    cloud_format: str = "bin"


@dataclass(slots=True)
class ExportSummary:
    """What an export wrote."""

    project: Path
    frames: list[ProjectFrame] = field(default_factory=list)
    review: list[dict[str, Any]] = field(default_factory=list)
    calibration: dict[str, Any] | None = None

    def describe(self) -> str:
        """A few lines for the terminal."""
        points = sum(frame.points for frame in self.frames)
        recordings = sorted({frame.recording for frame in self.frames})
        lines = [
            f"{self.project}: {len(self.frames)} frames, {points} points of {', '.join(recordings) or 'no recording'}"
        ]
        if self.review:
            ranked = ", ".join(f"{entry['stem']} {entry['expected_wrong']:.1f}" for entry in self.review[:REVIEW_SHOWN])
            more = " ..." if len(self.review) > REVIEW_SHOWN else ""
            lines.append(f"review, most expected corrections first: {ranked}{more}")
        lines.append(f"start labelCloud in {self.project} (cd there, then run labelCloud)")
        return "\n".join(lines)


def export_project(build: Path, out: Path, request: ExportRequest) -> ExportSummary:
    """Write the labelCloud project of ``request`` from ``build`` into ``out``.

    Raises:
        StoreError: ``build`` is not a build.
        ProjectError: a bad request, frames labelCloud cannot address, or unimported edits in ``out``.
        OutputError: ``out`` is not ours to replace.
    """
    if request.cloud_format not in CLOUD_FORMATS:
        raise ProjectError(f"--format {request.cloud_format}: not one of {', '.join(CLOUD_FORMATS)}")
    if request.review is not None and request.review < 1:
        raise ProjectError(f"--review {request.review}: give a number of frames, at least 1")
    view = BuildView.open(build)
    recordings = view.recordings(request.recordings)
    for recording in recordings:
        view.check_labels_built(recording)
    chosen = {recording: view.frame_indices(recording, request.frames) for recording in recordings}
    review: list[dict[str, Any]] = []
    calibration = None
    if request.review is not None:
        ranked, used = rank_frames(_review_entries(view, chosen))
        review, calibration = ranked[: request.review], used.to_json()
        picked = {(entry["recording"], entry["frame"]) for entry in review}
        chosen = {name: [index for index in indices if (name, index) in picked] for name, indices in chosen.items()}
    if not any(chosen.values()):
        raise ProjectError(f"{build}: the selection picks no frames (recordings {', '.join(recordings)})")
    _check_no_pending_edits(build, out)
    summary = ExportSummary(out, review=review, calibration=calibration)
    with replace_folder(out, PROJECT_KIND, PROJECT_ENTRIES) as tmp:
        for folder in (CLOUDS_DIR, SEGMENTATION_DIR, SIDECARS_DIR):
            (tmp / folder).mkdir()
        _carry_boxes(out, tmp)
        for recording, indices in chosen.items():
            frames = view.frames(recording, indices) if indices else iter(())
            summary.frames.extend(_write_frame(tmp, frame, request.cloud_format) for frame in frames)
        (tmp / CONFIG_FILE).write_text(config_ini(), encoding="utf-8")
        (tmp / CLASSES_FILE).write_text(json.dumps(classes_document(), indent=4) + "\n", encoding="utf-8")
        write_manifest(tmp, _manifest(view, request, summary, tmp))
    return summary


def _review_entries(view: BuildView, chosen: dict[str, list[int]]) -> Iterator[tuple[dict[str, Any], Frame]]:
    """Every chosen frame with its manifest keys, recordings in name order, frames in order."""
    for recording, indices in chosen.items():
        for frame in view.frames(recording, indices):
            keys = {
                "stem": frame_stem(recording, source_frame(frame)),
                "recording": recording,
                "frame": frame.frame,
                "source_frame": source_frame(frame),
            }
            yield keys, frame


def _write_frame(project: Path, frame: Frame, cloud_format: str) -> ProjectFrame:
    """Write one frame's cloud, initial segmentation and sidecar; return its manifest entry."""
    check_unique(frame)
    stem = frame_stem(frame.recording, source_frame(frame))
    classes = initial_classes(frame)
    paths = {
        "cloud": project / CLOUDS_DIR / f"{stem}.{cloud_format}",
        "segmentation": project / SEGMENTATION_DIR / f"{stem}.bin",
        "sidecar": project / SIDECARS_DIR / f"{stem}.parquet",
    }
    write_cloud(paths["cloud"], cloud_array(frame))
    write_segmentation(paths["segmentation"], classes)
    Sidecar.of(frame, classes).write(paths["sidecar"])
    files = {
        role: {"path": path.relative_to(project).as_posix(), "sha256": sha256_file(path)}
        for role, path in paths.items()
    }
    return ProjectFrame(
        stem, frame.recording, frame.frame, source_frame(frame), frame.n_points, points_digest(frame), files
    )


def _manifest(view: BuildView, request: ExportRequest, summary: ExportSummary, project: Path) -> dict[str, Any]:
    recordings = sorted({frame.recording for frame in summary.frames})
    by_name = {entry["name"]: entry for entry in view.manifest.get("recordings", [])}
    return {
        "format": PROJECT_FORMAT,
        "dustdata_version": __version__,
        "exported_at": utc_now(),
        "build": {
            "dataset": view.manifest.get("dataset"),
            "config_sha256": view.manifest.get("config", {}).get("sha256"),
            "recordings": {name: by_name[name].get("fingerprint") for name in recordings},
        },
        "selection": {
            "recordings": list(request.recordings),
            "frames": request.frames,
            "review": request.review,
            "cloud_format": request.cloud_format,
        },
        "classes": {str(class_id): name for class_id, (name, _) in CLASSES.items()},
        "review": summary.review,
        "review_calibration": summary.calibration,
        "files": {name: sha256_file(project / name) for name in (CONFIG_FILE, CLASSES_FILE)},
        "frames": [frame.to_json() for frame in summary.frames],
    }


def _carry_boxes(old: Path, new: Path) -> None:
    """Keep labelCloud's box labels of an earlier project (the annotator's, not ours to drop)."""
    boxes = old / BOXES_DIR
    if boxes.is_dir() and (old / MANIFEST_FILE).is_file():
        shutil.copytree(boxes, new / BOXES_DIR)


def _check_no_pending_edits(build: Path, out: Path) -> None:
    """Refuse to replace a project holding segmentation edits that no import into ``build`` read.

    Raises:
        ProjectError: an edited segmentation file was never imported.
    """
    if not (out / MANIFEST_FILE).is_file():
        return
    try:
        _, frames = read_manifest(out)
    except ProjectError:
        return  # not ours: replace_folder refuses it
    imported = imported_segmentations(build)
    for frame in frames:
        entry = frame.files["segmentation"]
        path = out / entry["path"]
        if not path.is_file():
            continue
        digest = sha256_file(path)
        if digest != entry["sha256"] and digest not in imported.get(frame.stem, set()):
            raise ProjectError(
                f"{path}: holds edits not imported into {build}; run dustdata labelcloud import {build} {out} "
                "first, or export to another folder (nothing was changed)"
            )


def imported_segmentations(build: Path) -> dict[str, set[str]]:
    """Per frame stem, the hashes of the segmentation files imports into ``build`` read."""
    seen: dict[str, set[str]] = {}
    for entry in label_log(build):
        if entry.kind != IMPORT_KIND:
            continue
        for stem, digest in dict(entry.provenance.get("segmentation_sha256", {})).items():
            seen.setdefault(str(stem), set()).add(str(digest))
    return seen
