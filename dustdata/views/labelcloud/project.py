"""A labelCloud project folder: its layout, ``config.ini``, ``_classes.json`` and manifest.

labelCloud reads ``config.ini`` from the folder it is started in, and a file lacking a
key of its shipped default stops it at start, so :func:`config_ini` writes every section
and key of that default, with every ``[FILE]`` path set to this layout. The segmentation
folder lies outside the point cloud folder: labelCloud scans the point cloud folder
recursively, and both hold ``.bin`` files. Layout of a project::

    config.ini  _classes.json  manifest.json  .dustdata
    pointclouds/<stem>.bin|.pcd     one per frame, labelCloud's input
    segmentation/<stem>.bin         int8 class per point, what the annotator edits
    sidecars/<stem>.parquet         identity of every exported point
    boxes/                          labelCloud's box labels (its label_folder), kept across exports
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from dustdata.errors import DustdataError
from dustdata.files import atomic_path
from dustdata.frame import LABEL_DUST, LABEL_NONDUST

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from pathlib import Path

#: The marker kind of project folders (see :func:`dustdata.files.replace_folder`).
PROJECT_KIND = "labelcloud-export"
PROJECT_FORMAT = "dustdata-labelcloud/1"
#: Label-set kinds in the manual-label layer (an import's provenance lists the segmentation files it read).
IMPORT_KIND = "labelcloud-import"
PROPAGATE_KIND = "propagate"

CONFIG_FILE = "config.ini"
CLASSES_FILE = "_classes.json"
MANIFEST_FILE = "manifest.json"
CLOUDS_DIR = "pointclouds"
SEGMENTATION_DIR = "segmentation"
SIDECARS_DIR = "sidecars"
BOXES_DIR = "boxes"
#: labelCloud's log, written into the folder it is started in.
LOG_FILE = ".labelCloud.log"
#: Everything an export writes or labelCloud adds; replacing a project never touches anything else.
PROJECT_ENTRIES = (
    CONFIG_FILE,
    CLASSES_FILE,
    MANIFEST_FILE,
    CLOUDS_DIR,
    SEGMENTATION_DIR,
    SIDECARS_DIR,
    BOXES_DIR,
    LOG_FILE,
)

#: labelCloud class ids: the dataset's labels themselves, so a segmentation value is a label.
CLASSES = {LABEL_NONDUST: ("nondust", "#9da2ab"), LABEL_DUST: ("dust", "#ff8c1a")}
DEFAULT_CLASS = LABEL_NONDUST


class ProjectError(DustdataError):
    """A labelCloud project cannot be written, read or imported."""


def config_ini() -> str:
    """The complete ``config.ini``: every key of labelCloud's default, paths of this layout."""
    sections: dict[str, dict[str, str]] = {
        "FILE": {
            "pointcloud_folder": f"{CLOUDS_DIR}/",
            "label_folder": f"{BOXES_DIR}/",
            "class_definitions": CLASSES_FILE,
            "calib_folder": "calib/",
            "segmentation_folder": f"{SEGMENTATION_DIR}/",
            "image_folder": "images/",
        },
        "POINTCLOUD": {
            "point_size": "3.0",
            "colorless_color": "0.9, 0.9, 0.9",
            "colorless_colorize": "True",
            "std_translation": "0.03",
            "std_zoom": "0.0025",
            "color_with_label": "True",
            "label_color_mix_ratio": "0.6",
        },
        "LABEL": {
            "export_precision": "8",
            "std_boundingbox_length": "0.75",
            "std_boundingbox_width": "0.55",
            "std_boundingbox_height": "0.15",
            "std_translation": "0.03",
            "std_rotation": "0.5",
            "std_scaling": "0.03",
            "min_boundingbox_dimension": "0.01",
            "propagate_labels": "False",
        },
        "USER_INTERFACE": {
            "z_rotation_only": "True",
            "show_floor": "True",
            "show_orientation": "True",
            "background_color": "30, 30, 30",
            "viewing_precision": "2",
            "near_plane": "0.1",
            "far_plane": "300",
            "keep_perspective": "True",
            "show_2d_image": "False",
            "delete_box_after_assign": "True",
        },
    }
    # no comments: labelCloud's parser takes only "/" as a comment prefix and stops at a ";" line
    lines: list[str] = []
    for section, keys in sections.items():
        lines.extend([f"[{section}]", *(f"{key} = {value}" for key, value in keys.items()), ""])
    return "\n".join(lines)


def classes_document() -> dict[str, Any]:
    """``_classes.json``: nondust 0 and dust 1, semantic segmentation in labelCloud's binary format."""
    return {
        "classes": [{"name": name, "id": class_id, "color": color} for class_id, (name, color) in CLASSES.items()],
        "default": DEFAULT_CLASS,
        "type": "semantic_segmentation",
        "format": "binary",
        "created_with": {"name": "dustdata", "version": "labelcloud-export"},
    }


def check_classes(project: Path) -> None:
    """Refuse a ``_classes.json`` whose ids no longer mean nondust and dust (labelCloud lets users edit it).

    Raises:
        ProjectError: the file is unreadable or maps 0 or 1 to another class.
    """
    path = project / CLASSES_FILE
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        names = {int(item["id"]): str(item["name"]) for item in document["classes"]}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ProjectError(f"{path}: not a labelCloud class file: {error}") from error
    for class_id, (name, _) in CLASSES.items():
        if names.get(class_id) != name:
            raise ProjectError(f"{path}: class id {class_id} is {names.get(class_id)!r}, not {name!r}")


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while chunk := handle.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()


@dataclass(frozen=True, slots=True)
class ProjectFrame:
    """One exported frame: its identity, point count, digest of its points and its files."""

    stem: str
    recording: str
    frame: int
    source_frame: int
    points: int
    points_sha256: str
    files: Mapping[str, Mapping[str, str]]

    def to_json(self) -> dict[str, Any]:
        """The frame's manifest entry."""
        return {
            "stem": self.stem,
            "recording": self.recording,
            "frame": self.frame,
            "source_frame": self.source_frame,
            "points": self.points,
            "points_sha256": self.points_sha256,
            "files": {role: dict(entry) for role, entry in self.files.items()},
        }

    @classmethod
    def from_json(cls, entry: Mapping[str, Any]) -> ProjectFrame:
        """Inverse of :meth:`to_json`."""
        return cls(
            stem=str(entry["stem"]),
            recording=str(entry["recording"]),
            frame=int(entry["frame"]),
            source_frame=int(entry["source_frame"]),
            points=int(entry["points"]),
            points_sha256=str(entry["points_sha256"]),
            files={str(role): {str(k): str(v) for k, v in item.items()} for role, item in entry["files"].items()},
        )


def frame_stem(recording: str, source_frame: int) -> str:
    """The file stem of a frame: unique over recordings (labelCloud names label files by stem only)."""
    return f"{recording}-{source_frame:07d}"


def write_manifest(project: Path, document: Mapping[str, Any]) -> None:
    """Write the project manifest atomically."""
    with atomic_path(project / MANIFEST_FILE) as tmp:
        tmp.write_text(json.dumps(document, indent=1, sort_keys=True) + "\n", encoding="utf-8")


def read_manifest(project: Path) -> tuple[dict[str, Any], list[ProjectFrame]]:
    """The project manifest and its frames.

    Raises:
        ProjectError: the folder is not a project this tool exported.
    """
    path = project / MANIFEST_FILE
    if not path.is_file():
        raise ProjectError(f"{project}: not a dustdata labelCloud project (no {MANIFEST_FILE})")
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
        if document.get("format") != PROJECT_FORMAT:
            raise ProjectError(f"{path}: format {document.get('format')!r} is not {PROJECT_FORMAT!r}")
        frames = [ProjectFrame.from_json(entry) for entry in document["frames"]]
    except (ValueError, KeyError, TypeError, AttributeError) as error:
        raise ProjectError(f"{path}: not a dustdata labelCloud project manifest: {error}") from error
    return document, frames


def frames_by_recording(frames: Sequence[ProjectFrame]) -> dict[str, list[ProjectFrame]]:
    """The frames grouped per recording, in source frame order."""
    grouped: dict[str, list[ProjectFrame]] = {}
    for frame in sorted(frames, key=lambda item: (item.recording, item.source_frame)):
        grouped.setdefault(frame.recording, []).append(frame)
    return grouped
