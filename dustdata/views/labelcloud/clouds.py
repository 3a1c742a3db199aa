"""Point clouds and segmentation files as labelCloud reads and writes them.

A ``.bin`` cloud is float32 x, y, z, intensity, always four columns: labelCloud takes a
``.bin`` as four columns when its value count divides by four and as three otherwise, so
three columns could be misread. A ``.pcd`` cloud is written by open3d with the intensity
as grey, which labelCloud shows (it colours a colourless cloud by height instead).
labelCloud drops points with a NaN coordinate and shifts every index after them, so only
points with finite coordinates are exported. A segmentation file is int8, one class id
per point, in the cloud's point order.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from dustdata.files import atomic_path
from dustdata.views.labelcloud.project import CLASSES, ProjectError

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt

    from dustdata.frame import Frame

CLOUD_FORMATS = ("bin", "pcd")
#: Intensity mapped to full white in a ``.pcd`` (this quantile of the frame's intensities).
GREY_QUANTILE = 0.99


def exported_mask(frame: Frame) -> npt.NDArray[np.bool_]:
    """The points labelCloud keeps: every coordinate finite."""
    points = frame.points
    mask: npt.NDArray[np.bool_] = np.isfinite(points["x"]) & np.isfinite(points["y"]) & np.isfinite(points["z"])
    return mask


def cloud_array(frame: Frame) -> npt.NDArray[np.float32]:
    """The frame's points as an (n, 4) float32 array of x, y, z, intensity."""
    points = frame.points
    return np.stack([points["x"], points["y"], points["z"], points["intensity"]], axis=1).astype(np.float32)


def write_cloud(path: Path, cloud: npt.NDArray[np.float32]) -> None:
    """Write an (n, 4) cloud as ``.bin`` or ``.pcd`` (by ``path``'s suffix), atomically."""
    with atomic_path(path) as tmp:
        if path.suffix == ".bin":
            np.ascontiguousarray(cloud, dtype=np.float32).tofile(tmp)
        else:
            _write_pcd(tmp, cloud)


def _write_pcd(tmp: Path, cloud: npt.NDArray[np.float32]) -> None:
    import open3d as o3d  # noqa: PLC0415 - slow to import, only for --format pcd

    intensity = cloud[:, 3].astype(np.float64)
    top = float(np.quantile(intensity, GREY_QUANTILE)) if len(intensity) else 1.0
    grey = np.clip(np.log1p(np.maximum(intensity, 0.0)) / np.log1p(max(top, 1e-6)), 0.0, 1.0)
    geometry: Any = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud[:, :3].astype(np.float64)))
    geometry.colors = o3d.utility.Vector3dVector(np.repeat(grey[:, None], 3, axis=1))
    staging = tmp.with_name(f"{tmp.name}.pcd")  # open3d picks the format by the file's suffix
    try:
        if not o3d.io.write_point_cloud(staging, geometry, write_ascii=False, compressed=False):
            raise ProjectError(f"{tmp}: open3d could not write the point cloud")
        staging.replace(tmp)
    finally:
        staging.unlink(missing_ok=True)


def write_segmentation(path: Path, classes: npt.NDArray[np.int8]) -> None:
    """Write a segmentation file (int8 per point), atomically."""
    with atomic_path(path) as tmp:
        np.ascontiguousarray(classes, dtype=np.int8).tofile(tmp)


def read_segmentation(path: Path, points: int) -> npt.NDArray[np.int8]:
    """A segmentation file's classes, checked against the exported point count and the class ids.

    Raises:
        ProjectError: the file is missing, has another length or holds an unknown class id.
    """
    try:
        size = path.stat().st_size
    except OSError as error:
        raise ProjectError(f"{path}: cannot read the segmentation file: {error.strerror or error}") from error
    if size != points:
        raise ProjectError(
            f"{path}: holds {size} labels but {points} points were exported (not the file of this point cloud)"
        )
    classes = np.fromfile(path, dtype=np.int8)
    unknown = ~np.isin(classes, list(CLASSES))
    if unknown.any():
        index = int(np.argmax(unknown))
        raise ProjectError(
            f"{path}: point {index} has class id {int(classes[index])}, not one of "
            + ", ".join(f"{class_id} ({name})" for class_id, (name, _) in CLASSES.items())
            + (f" ({int(np.count_nonzero(unknown))} such points)" if np.count_nonzero(unknown) > 1 else "")
        )
    return classes
