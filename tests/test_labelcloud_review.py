"""``labelcloud export --review``: frames ranked by expected corrections, from the pre-labels' scores and cues.

The rule on hand-made frames (a confounder, a low-confidence cue, a calibration by manual
labels, older stores without the columns), then the whole loop on a build whose pre-labeler
misses a solid panel standing in front of the wall in two frames: the review picks a panel
frame, labelCloud's own handlers load it and relabel the panel (a box, as an annotator
would), the import keeps it, and the next review ranks the other panel frame first, more
expected corrections than before now that the calibration has seen the panel's cue wrong.
"""

from __future__ import annotations

import json
import os
import subprocess
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from dustdata.build.pipeline import build_dataset
from dustdata.dataset.label_log import label_log
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, SOURCE_MANUAL, SOURCE_PRELABEL, Frame, make_points
from dustdata.steps.prelabel import Cue
from dustdata.views.labelcloud.review import PRIOR_POINTS, rank_frames

import build_scene
from labelcloud_util import manifest, ok, segmentation, store_frames

if TYPE_CHECKING:
    from pathlib import Path

    import numpy.typing as npt


def frame_of(index: int, *groups: tuple[int, float, int, Cue], manual: int = 0) -> Frame:
    """A frame of (points, score, label, cue) groups; ``manual`` first points have their label set by hand."""
    count = sum(group[0] for group in groups)
    columns: dict[str, npt.NDArray[Any]] = {
        "prelabel_score": np.concatenate([np.full(n, score) for n, score, _, _ in groups]).astype(np.float32),
        "label": np.concatenate([np.full(n, label) for n, _, label, _ in groups]).astype(np.uint8),
        "prelabel_cue": np.concatenate([np.full(n, cue) for n, _, _, cue in groups]).astype(np.uint8),
    }
    source = np.full(count, SOURCE_PRELABEL, dtype=np.uint8)
    source[:manual] = SOURCE_MANUAL
    points = make_points(count, label=columns["label"], label_source=source)
    return Frame("r", index, index, 0, 1, {**points, **columns})


def ranked(frames: list[Frame]) -> tuple[list[int], list[dict[str, Any]], dict[str, Any]]:
    entries, calibration = rank_frames(({"frame": frame.frame}, frame) for frame in frames)
    return [entry["frame"] for entry in entries], entries, calibration.to_json()


WALLS = (2000, 0.0, LABEL_NONDUST, Cue.SURFACE)
DUST = (300, 1.0, LABEL_DUST, Cue.SURFACE)


def test_a_confounder_labeled_dust_at_low_confidence_ranks_above_a_clean_frame() -> None:
    clean = frame_of(0, WALLS, DUST)
    cart = frame_of(1, WALLS, DUST, (150, 0.65, LABEL_DUST, Cue.SURFACE))
    order, entries, _ = ranked([clean, cart])
    assert order == [1, 0]
    assert entries[0]["expected_wrong"] == pytest.approx(150 * 0.35, abs=1e-3)
    assert entries[0]["by_cue"] == {"surface": pytest.approx(52.5, abs=1e-3)}
    assert entries[1]["expected_wrong"] == 0.0
    assert [entry["rank"] for entry in entries] == [1, 2]


def test_a_low_confidence_cue_counts_one_half_whatever_its_score() -> None:
    # 60 points the reference never saw, dust at the configured unseen score 0.9, against
    # 200 surface points just short of the margin: by score alone (6 vs 20) the second leads
    unseen = frame_of(0, WALLS, (60, 0.9, LABEL_DUST, Cue.UNSEEN))
    borderline = frame_of(1, WALLS, (200, 0.1, LABEL_NONDUST, Cue.SURFACE))
    order, entries, calibration = ranked([borderline, unseen])
    assert order == [0, 1]
    assert entries[0]["by_cue"] == {"unseen": 30.0}
    assert entries[1]["expected_wrong"] == pytest.approx(20.0, abs=1e-3)
    assert calibration["low_confidence_cues"] == ["unobserved", "unseen"]


def test_known_labels_calibrate_the_cue_they_show_wrong() -> None:
    # reviewed: 100 points the coherence cue called solid (score 0.2) were dust, all of them
    reviewed = frame_of(0, (100, 0.2, LABEL_DUST, Cue.COHERENCE), manual=100)
    solid = frame_of(1, WALLS, (50, 0.2, LABEL_NONDUST, Cue.COHERENCE))
    surface = frame_of(2, WALLS, (150, 0.15, LABEL_NONDUST, Cue.SURFACE))
    order, entries, calibration = ranked([reviewed, solid, surface])
    assert order == [1, 2, 0]  # uncalibrated, 50 x 0.2 = 10 would rank below 150 x 0.15 = 22.5
    assert entries[0]["expected_wrong"] == pytest.approx(
        50 * (100 + PRIOR_POINTS * 0.2) / (100 + PRIOR_POINTS), abs=1e-3
    )
    assert entries[1]["expected_wrong"] == pytest.approx(22.5, abs=1e-3)
    assert entries[2]["expected_wrong"] == 0.0  # every label known
    assert calibration["bands"] == [{"cue": "coherence", "chance": [0.1, 0.3], "known": 100, "wrong": 100}]


def test_known_labels_that_agree_lower_the_expected_corrections() -> None:
    reviewed = frame_of(0, (400, 0.35, LABEL_NONDUST, Cue.SURFACE), manual=400)  # right, all of them
    other = frame_of(1, (100, 0.35, LABEL_NONDUST, Cue.SURFACE))
    _, entries, _ = ranked([reviewed, other])
    assert entries[0]["expected_wrong"] == pytest.approx(100 * PRIOR_POINTS * 0.35 / (400 + PRIOR_POINTS), abs=1e-3)


def test_older_stores_without_cues_or_scores() -> None:
    frames = [frame_of(0, WALLS, DUST), frame_of(1, WALLS, (150, 0.65, LABEL_DUST, Cue.SURFACE))]
    for frame in frames:
        del frame.points["prelabel_cue"]
    order, entries, _ = ranked(frames)
    assert order == [1, 0]
    assert entries[0]["by_cue"] == {"none": pytest.approx(52.5, abs=1e-3)}
    for frame in frames:
        del frame.points["prelabel_score"]
        frame.points["label"][:10] = 255
    _, entries, _ = ranked(frames)
    assert [entry["expected_wrong"] for entry in entries] == [5.0, 5.0]  # unlabeled points, one half each


def test_a_cue_this_version_does_not_know_is_ranked_by_its_score() -> None:
    newer = frame_of(0, WALLS, (40, 0.7, LABEL_DUST, Cue.SURFACE))
    newer.points["prelabel_cue"][-40:] = 200  # a code a newer pre-labeler wrote
    _, entries, _ = ranked([newer])
    assert entries[0]["by_cue"] == {"cue_200": pytest.approx(12.0, abs=1e-3)}


# --------------------------------------------------------------------------- the whole loop

#: The panel: first returns of these pixels hit a solid board 0.27 m in front of the x = -6 m wall.
PANEL_RINGS, PANEL_COLUMNS, PANEL_DEFICIT_M = range(5, 11), range(124, 141), 0.27
PANEL_FRAMES = (6, 8)
#: One static recording; its pre-labeler has no coherence cue, so a smooth solid panel is foreground.
PANEL_CONFIG = """
[dataset]
name = "panel"
version = "1.0.0"

[[subsets]]
name = "interior"
kind = "static"
prelabel = { coherence = false }

[[recordings]]
subset = "interior"
name = "s1"
path = "raw/s1.scene"
reference = { frames = "0:4" }
frames = "4:"
"""


def with_panel(frame: Frame) -> Frame:
    points = frame.points
    panel = (points["echo"] == 0) & np.isin(points["ring"], PANEL_RINGS) & np.isin(points["column"], PANEL_COLUMNS)
    range_m = points["range_mm"].astype(np.float64) / 1000.0
    shrink = np.where(panel, (range_m - PANEL_DEFICIT_M) / range_m, 1.0)
    return frame.with_points(
        **{axis: (points[axis] * shrink).astype(np.float32) for axis in "xyz"},
        range_mm=np.rint(points["range_mm"] * shrink).astype(np.uint32),
    )


class PanelScene(build_scene.SceneSource):
    def frames(self, recording: str, *, keep_partial: bool = False) -> Any:
        for frame in super().frames(recording, keep_partial=keep_partial):
            yield with_panel(frame) if frame.frame in self.spec.get("panel_frames", ()) else frame


def open_panel_scene(path: Path, **options: Any) -> PanelScene:
    return PanelScene(path, **options)


def build_panel(root: Path) -> Path:
    out = root / "out"
    result = build_dataset(root / "dataset.toml", out, jobs=1, opener=open_panel_scene)  # type: ignore[arg-type]
    assert result.ok
    return out


LABELCLOUD_BOX = r"""
import json, os, sys
from pathlib import Path

project, box = Path(sys.argv[1]), json.loads(sys.argv[2])
os.chdir(project)  # labelCloud reads config.ini from the folder it starts in
import labelCloud.io.labels.config  # first: avoids labelCloud's circular import
from labelCloud.control.config_manager import config
from labelCloud.io.labels.config import LabelConfig
from labelCloud.io.pointclouds import BasePointCloudHandler
from labelCloud.io.segmentations import BaseSegmentationHandler
from labelCloud.model.bbox import BBox

report = {}
for path in sorted(config.getpath("FILE", "pointcloud_folder").rglob("*.bin")):
    points, _ = BasePointCloudHandler.get_handler(path.suffix).read_point_cloud(path)
    handler = BaseSegmentationHandler.get_handler(".bin")()
    label_path = config.getpath("FILE", "segmentation_folder") / f"{path.stem}.bin"
    labels = handler.read_or_create_labels(label_path=label_path, num_points=points.shape[0])
    bbox = BBox(*box["center"], *box["size"])
    inside = bbox.is_inside(points)  # what PointCloudManager.assign_point_label_in_box relabels
    report[path.stem] = {"inside": int(inside.sum()), "dust_inside": int((labels[inside] == 1).sum())}
    labels[inside] = LabelConfig().get_class("nondust").id
    handler.overwrite_labels(label_path, labels)
print(json.dumps(report))
"""


@pytest.mark.labelcloud
def test_review_picks_the_missed_panel_and_a_correction_in_labelcloud_recalibrates(
    labelcloud_python: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "raw").mkdir()
    build_scene.write_scene(tmp_path / "raw" / "s1.scene", frames=10, dust_from=4, seed=1, panel_frames=PANEL_FRAMES)
    (tmp_path / "dataset.toml").write_text(PANEL_CONFIG, encoding="utf-8")
    out = build_panel(tmp_path)
    stored = store_frames(out, "s1")
    panel_points = {}
    for source in PANEL_FRAMES:
        points = stored[source].points
        panel = (points["echo"] == 0) & np.isin(points["ring"], PANEL_RINGS) & np.isin(points["column"], PANEL_COLUMNS)
        missed = panel & (points["label"] == LABEL_DUST)
        assert missed.sum() > 0.9 * panel.sum()  # the pre-labeler missed the panel ...
        assert (points["prelabel_cue"][missed] == Cue.SURFACE).mean() > 0.9
        assert np.median(points["prelabel_score"][missed]) < 0.7  # ... at low confidence
        panel_points[source] = panel

    project = tmp_path / "project"
    stdout = ok(["labelcloud", "export", str(out), "--out", str(project), "--review", "1"], capsys)
    first = manifest(project)
    (top,) = first["review"]
    assert top["source_frame"] in PANEL_FRAMES
    assert [frame["source_frame"] for frame in first["frames"]] == [top["source_frame"]]
    assert top["stem"] in stdout
    assert "most expected corrections first" in stdout
    assert top["by_cue"]["surface"] > 0.25 * int(panel_points[top["source_frame"]].sum())
    assert first["review_calibration"]["bands"] == []  # no label known yet
    ok(["labelcloud", "export", str(out), "--out", str(tmp_path / "all"), "--review", "6"], capsys)
    before = {entry["source_frame"]: entry["expected_wrong"] for entry in manifest(tmp_path / "all")["review"]}
    assert min(before[source] for source in PANEL_FRAMES) > 2 * max(
        value for source, value in before.items() if source not in PANEL_FRAMES
    )

    # the annotator draws a box around the panel in labelCloud and assigns it nondust
    xyz = np.column_stack([stored[top["source_frame"]].points[axis] for axis in "xyz"])
    board = xyz[panel_points[top["source_frame"]]]
    box = {"center": ((board.min(0) + board.max(0)) / 2).tolist(), "size": (np.ptp(board, 0) + 0.04).tolist()}
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    done = subprocess.run(
        [str(labelcloud_python), "-c", LABELCLOUD_BOX, str(project), json.dumps(box)],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        cwd=tmp_path,
    )
    report = json.loads(done.stdout.strip().splitlines()[-1])
    top_points = stored[top["source_frame"]].points
    assert report[top["stem"]]["inside"] == int(board.shape[0])  # the panel, nothing else
    assert report[top["stem"]]["dust_inside"] == int(
        (top_points["label"][panel_points[top["source_frame"]]] == 1).sum()
    )
    assert (segmentation(project, top["stem"])[panel_points[top["source_frame"]]] == LABEL_NONDUST).all()
    imported = ok(["labelcloud", "import", str(out), str(project), "--annotator", "review-test"], capsys)
    top_cues = top_points["prelabel_cue"][panel_points[top["source_frame"]] & (top_points["label"] == LABEL_DUST)]
    by_cue = ", ".join(
        f"{Cue(code).name.lower().replace('_', ' ')} {int((top_cues == code).sum())}" for code in sorted(set(top_cues))
    )
    assert f"changes by the cue that had decided the point: {by_cue}" in imported  # why the panel was missed
    (label_set,) = (entry for entry in label_log(out) if entry.kind == "labelcloud-import")
    assert sum(label_set.provenance["changes_by_cue"].values()) == len(top_cues)

    again = tmp_path / "again"
    ok(["labelcloud", "export", str(out), "--out", str(again), "--review", "6"], capsys)
    second = manifest(again)
    ranking = [entry["source_frame"] for entry in second["review"]]
    other = next(source for source in PANEL_FRAMES if source != top["source_frame"])
    assert ranking[0] == other  # the panel left to correct comes first ...
    assert ranking[-1] == top["source_frame"]  # ... the reviewed frame last: nothing left to expect
    assert second["review"][-1]["expected_wrong"] == 0.0
    assert second["review"][0]["expected_wrong"] > before[other]  # the cue was seen wrong
    bands = second["review_calibration"]["bands"]
    assert sum(band["known"] for band in bands) == len(top_points["label"])  # the whole frame was reviewed
    # the only pre-labels found wrong are the panel's, nearly all decided by the surface
    assert sum(band["wrong"] for band in bands) == report[top["stem"]]["dust_inside"]
    assert sum(band["wrong"] for band in bands if band["cue"] == "surface") > 0.9 * report[top["stem"]]["dust_inside"]
