"""The real consumer: labelCloud's own handlers open an exported project, an annotator's edit goes back in.

In labelCloud's interpreter (its own venv, $LABELCLOUD_PYTHON), started in the project
folder as labelCloud is: its config must hold every key of labelCloud's shipped default,
its class file must put it in semantic segmentation, its point cloud handler must read our
clouds point for point (four columns, nothing dropped), its model must load the
segmentation files, and its segmentation handler changes some labels and saves them. Then
``dustdata labelcloud import`` must find exactly those changes, a rebuild must apply them
and a second export must show them.
"""

from __future__ import annotations

import json
import os
import subprocess
from typing import TYPE_CHECKING

import numpy as np
import pyarrow.parquet as pq
import pytest
from test_build import build, make_dataset

from dustdata.frame import SOURCE_MANUAL

from labelcloud_util import copy_build, manifest, ok, point_labels, segmentation

if TYPE_CHECKING:
    from pathlib import Path

LABELCLOUD_EDIT = r"""
import configparser, json, os, sys
from pathlib import Path

project, out, every = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
os.chdir(project)  # labelCloud reads config.ini from the folder it starts in, when first imported
import labelCloud.io.labels.config  # first: avoids labelCloud's circular import
import numpy as np
import pkg_resources
from labelCloud.control.config_manager import config
from labelCloud.io.labels.config import LabelConfig
from labelCloud.io.pointclouds import BasePointCloudHandler
from labelCloud.io.segmentations import BaseSegmentationHandler
from labelCloud.model.point_cloud import PointCloud

default = configparser.ConfigParser()
default.read(pkg_resources.resource_filename("labelCloud.resources", "default_config.ini"))
missing = [f"{s}.{k}" for s in default.sections() for k in default[s] if not config.has_option(s, k)]
label_config = LabelConfig()
report = {
    "missing": missing,
    "mode": label_config.type.value,
    "format": label_config.format,
    "classes": {c.name: c.id for c in label_config.classes},
    "default": label_config.default,
    "frames": {},
}
folder = config.getpath("FILE", "pointcloud_folder")
segmentation = config.getpath("FILE", "segmentation_folder")
arrays = {}
for path in sorted(folder.rglob("*")):
    if path.suffix not in BasePointCloudHandler.get_supported_extensions():
        continue
    points, colors = BasePointCloudHandler.get_handler(path.suffix).read_point_cloud(path)
    handler = BaseSegmentationHandler.get_handler(".bin")()
    label_path = segmentation / f"{path.stem}.bin"
    labels = handler.read_or_create_labels(label_path=label_path, num_points=points.shape[0])
    model = PointCloud.from_file(path, write_buffer=False)  # how the GUI loads a frame
    same = bool((model.labels == labels).all())
    changed = np.arange(sum(path.stem.encode()) % 7, len(labels), every)
    labels[changed] = 1 - labels[changed]
    handler.overwrite_labels(label_path, labels)
    reloaded = PointCloud.from_file(path, write_buffer=False)
    arrays[f"{path.stem}.xyz"] = points
    arrays[f"{path.stem}.changed"] = changed
    report["frames"][path.stem] = {
        "model_labels_match": same,
        "saved_labels_reload": bool((reloaded.labels == labels).all()),
        "colors": None if colors is None or len(colors) == 0 else colors[:, 0].tolist()[:5],
    }
np.savez(out / "labelcloud.npz", **arrays)
(out / "labelcloud.json").write_text(json.dumps(report))
"""


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("data")
    config = make_dataset(root)
    out = root / "out"
    build(config, out, jobs=1)
    return config, out


def edit_in_labelcloud(python: Path, project: Path, out: Path, every: int) -> tuple[dict, dict]:
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    subprocess.run(
        [str(python), "-c", LABELCLOUD_EDIT, str(project), str(out), str(every)],
        check=True,
        capture_output=True,
        timeout=600,
        env=env,
        cwd=out,
    )
    report = json.loads((out / "labelcloud.json").read_text())
    arrays = dict(np.load(out / "labelcloud.npz"))
    return report, arrays


@pytest.mark.labelcloud
def test_round_trip_through_labelclouds_own_handlers(
    labelcloud_python: Path, built: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config, source = built
    out = copy_build(source, tmp_path / "build")
    project = tmp_path / "project"
    ok(["labelcloud", "export", str(out), "--out", str(project), "--recording", "s1", "--frames", "0:2"], capsys)
    before = point_labels(out, "s1")
    exported = {entry["stem"]: entry for entry in manifest(project)["frames"]}
    shown = {stem: segmentation(project, stem) for stem in exported}

    report, arrays = edit_in_labelcloud(labelcloud_python, project, tmp_path, every=41)
    assert report["missing"] == []
    assert (report["mode"], report["format"], report["default"]) == ("semantic_segmentation", "binary", 0)
    assert report["classes"] == {"nondust": 0, "dust": 1}
    assert sorted(report["frames"]) == sorted(exported)
    for stem, entry in exported.items():
        assert report["frames"][stem]["model_labels_match"]
        assert report["frames"][stem]["saved_labels_reload"]
        ours = np.fromfile(project / entry["files"]["cloud"]["path"], dtype=np.float32).reshape(-1, 4)
        np.testing.assert_array_equal(arrays[f"{stem}.xyz"], ours[:, :3])  # every point, in order

    stdout = ok(["labelcloud", "import", str(out), str(project), "--annotator", "labelcloud-test"], capsys)
    total_to_nondust = total_to_dust = 0
    for stem in exported:
        changed = arrays[f"{stem}.changed"]
        was = shown[stem][changed]
        edited = segmentation(project, stem)
        assert np.flatnonzero(edited != shown[stem]).tolist() == changed.tolist()
        to_nondust, to_dust = int((was == 1).sum()), int((was == 0).sum())
        total_to_nondust += to_nondust
        total_to_dust += to_dust
        assert f"{stem}: {len(edited)} points, {to_nondust} dust -> nondust, {to_dust} nondust -> dust" in stdout
    assert f"{total_to_nondust} dust -> nondust, {total_to_dust} nondust -> dust" in stdout
    assert "wrote manual label set" in stdout

    build(config, out, jobs=1)
    after = point_labels(out, "s1")
    flipped = set()
    for stem, entry in exported.items():
        sidecar = pq.read_table(project / entry["files"]["sidecar"]["path"]).to_pydict()
        for index in arrays[f"{stem}.changed"].tolist():
            flipped.add(
                (entry["source_frame"], sidecar["ring"][index], sidecar["column"][index], sidecar["echo"][index])
            )
    sources = {entry["source_frame"] for entry in exported.values()}
    for key, (label, origin) in after.items():
        if key in flipped:
            assert (label, origin) == (1 - before[key][0], SOURCE_MANUAL)
        elif key[0] in sources:
            assert (label, origin) == (before[key][0], SOURCE_MANUAL)
        else:
            assert (label, origin) == before[key]

    second = tmp_path / "second"
    ok(["labelcloud", "export", str(out), "--out", str(second), "--recording", "s1", "--frames", "0:2"], capsys)
    for stem in exported:
        np.testing.assert_array_equal(segmentation(second, stem), segmentation(project, stem))


@pytest.mark.labelcloud
def test_labelcloud_reads_pcd_clouds_with_intensity_as_grey(
    labelcloud_python: Path, built: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, out = built
    project = tmp_path / "project"
    ok(
        [
            "labelcloud",
            "export",
            str(out),
            "--out",
            str(project),
            "--recording",
            "s2",
            "--frames",
            "0",
            "--format",
            "pcd",
        ],
        capsys,
    )
    report, arrays = edit_in_labelcloud(labelcloud_python, project, tmp_path, every=1000)
    entry = manifest(project)["frames"][0]
    sidecar_points = entry["points"]
    xyz = arrays[f"{entry['stem']}.xyz"]
    assert xyz.shape == (sidecar_points, 3)
    grey = report["frames"][entry["stem"]]["colors"]
    assert grey is not None
    assert all(0.0 < value <= 1.0 for value in grey)  # intensity shown, not height colours
    assert report["frames"][entry["stem"]]["saved_labels_reload"]
