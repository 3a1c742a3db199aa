"""``dustdata qa``: the .rrd read back with Rerun's own reader and checked with the ``rerun`` CLI."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from dustdata.build.pipeline import build_dataset
from dustdata.cli import main
from dustdata.dataset.labels import write_manual_labels
from dustdata.dataset.store import FRAMES_FILE, PART_NAME, POINTS_DIR, iter_frames, read_frames
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, LABEL_UNLABELED, SOURCE_MANUAL, UNKNOWN_INDEX
from dustdata.steps.prelabel import Cue
from dustdata.views.cue_names import cue_key, cue_name
from dustdata.views.rerun.classes import CLASSES
from dustdata.views.rerun.cues import CUE_CLASSES, cue_colour
from dustdata.views.rerun.reading import read_ahead

import build_scene

RERUN = Path(sys.executable).parent / "rerun"

CONFIG = """
[dataset]
name = "qa-test"
version = "1.0.0"

[[subsets]]
name = "interior"
kind = "static"

[[subsets]]
name = "yard"
kind = "moving"

[[recordings]]
subset = "interior"
name = "s1"
path = "raw/s1.scene"
reference = { frames = "0:4" }
frames = "4:"

[[recordings]]
subset = "yard"
name = "m1"
path = "raw/m1.scene"
reference = { path = "raw/m1_clean.scene" }
"""


def _build(config: Path, out: Path) -> None:
    result = build_dataset(config, out, jobs=1, opener=build_scene.open_scene)  # type: ignore[arg-type]
    assert result.ok


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A static and a moving recording; s1 with manual labels that flip some pre-labels."""
    root = tmp_path_factory.mktemp("qa")
    raw = root / "raw"
    raw.mkdir()
    build_scene.write_scene(raw / "s1.scene", frames=10, dust_from=4, seed=1)
    build_scene.write_scene(raw / "m1.scene", frames=8, seed=4, speed_m_s=0.5)
    build_scene.write_scene(raw / "m1_clean.scene", frames=8, seed=5, speed_m_s=0.5, dust_probability=0.0)
    config = root / "dataset.toml"
    config.write_text(CONFIG, encoding="utf-8")
    out = root / "build"
    _build(config, out)
    frame = next(iter_frames(out, "s1"))
    dust = np.flatnonzero(frame.points["label"] == LABEL_DUST)[:5]
    nondust = np.flatnonzero(frame.points["label"] == LABEL_NONDUST)[:8]
    assert len(dust) == 5
    # 5 dust -> nondust and 7 nondust -> dust override the pre-label; the 8th agrees with it
    keys = np.concatenate([dust, nondust])
    label = np.concatenate([np.full(5, LABEL_NONDUST), np.full(7, LABEL_DUST), [LABEL_NONDUST]]).astype(np.uint8)
    labels = pa.table(
        {
            "frame": np.zeros(len(keys), dtype=np.uint32),
            "ring": frame.points["ring"][keys],
            "column": frame.points["column"][keys],
            "echo": frame.points["echo"][keys],
            "label": label,
        }
    )
    write_manual_labels(out, "s1", labels)
    _build(config, out)
    return out


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    code = exit_info.value.code
    return (code if isinstance(code, int) else 0), captured.out, captured.err


@pytest.fixture(scope="module")
def rrd(built: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "qa.rrd"
    with pytest.raises(SystemExit) as exit_info:
        main(["qa", str(built), "--out", str(path)])
    assert exit_info.value.code == 0
    return path


def chunks_by_entity(path: Path) -> dict[str, list[pa.RecordBatch]]:
    found: dict[str, list[pa.RecordBatch]] = defaultdict(list)
    for chunk in RrdReader(path).store().stream():
        found[chunk.entity_path].append(chunk.to_record_batch())
    return found


def column_by_frame(batches: list[pa.RecordBatch], component: str) -> dict[int, list[object]]:
    return {
        frame: values
        for batch in batches
        if component in batch.schema.names and "frame" in batch.schema.names
        for frame, values in zip(batch.column("frame").to_pylist(), batch.column(component).to_pylist(), strict=True)
        if values is not None
    }


def expected_classes(points: dict[str, np.ndarray]) -> Counter[str]:
    """The class names per point, from the store's columns (independent of the view's code)."""
    score = points["prelabel_score"]
    pre = np.where(score > 0.5, LABEL_DUST, np.where(score < 0.5, LABEL_NONDUST, LABEL_UNLABELED))
    override = (points["label_source"] == SOURCE_MANUAL) & (points["label"] != pre)
    names = np.where(
        points["label"] == LABEL_DUST, "dust", np.where(points["label"] == LABEL_NONDUST, "nondust", "unlabeled")
    )
    names = np.where(override, np.char.add(names, " (manual, overrides pre-label)"), names)
    return Counter(names.tolist())


def test_rrd_entities_frames_and_annotation_context(built: Path, rrd: Path) -> None:
    chunks = chunks_by_entity(rrd)
    for name in ("s1", "m1"):
        for entity in (
            "world/sensor",
            "world/sensor/points",
            "range_image/label",
            "range_image/range",
            "series/points",
        ):
            assert f"/{name}/{entity}" in chunks, entity
    for entity in ("/s1/world/sensor/reference", "/s1/range_image/reference", "/m1/world/reference_map"):
        assert entity in chunks, entity
    assert "/m1/world/trajectory" in chunks
    assert "/m1/world/sensor/reference" not in chunks
    assert "/s1/world/trajectory" not in chunks
    frames = read_frames(built).to_pylist()
    for name in ("s1", "m1"):
        logged = column_by_frame(chunks[f"/{name}/world/sensor/points"], "Points3D:class_ids")
        assert sorted(logged) == [row["frame"] for row in frames if row["recording"] == name]
        poses = column_by_frame(chunks[f"/{name}/world/sensor"], "Transform3D:translation")
        assert sorted(poses) == sorted(logged)
    (entries,) = chunks["/"][0].column("AnnotationContext:context").to_pylist()[0]
    mapping = {entry["class_id"]: entry["class_description"]["info"]["label"] for entry in entries}
    colours = {entry["class_id"]: entry["class_description"]["info"]["color"] >> 8 for entry in entries}
    assert colours[2] == (240 << 16) | (150 << 8) | 20  # dust: orange
    cues = {16 + cue.value: "cue: " + cue.name.lower().replace("_", " ") for cue in Cue}  # names from the enum
    assert mapping == {class_id: name for class_id, name, _ in CLASSES} | cues
    assert len(set(colours.values())) == len(colours)


def test_class_counts_per_frame_equal_the_store(built: Path, rrd: Path) -> None:
    chunks = chunks_by_entity(rrd)
    names = {class_id: name for class_id, name, _ in CLASSES}
    overrides_seen = 0
    for recording in ("s1", "m1"):
        logged = column_by_frame(chunks[f"/{recording}/world/sensor/points"], "Points3D:class_ids")
        positions = column_by_frame(chunks[f"/{recording}/world/sensor/points"], "Points3D:positions")
        echoes = column_by_frame(chunks[f"/{recording}/world/sensor/points"], "DustdataPoint:echo")
        for frame in iter_frames(built, recording):
            counts = Counter(names[class_id] for class_id in logged[frame.frame])
            assert counts == expected_classes(dict(frame.points)), (recording, frame.frame)
            overrides_seen += sum(count for name, count in counts.items() if "manual" in name)
            assert echoes[frame.frame] == frame.points["echo"].tolist()
            xyz = np.column_stack([frame.points[axis] for axis in "xyz"])
            np.testing.assert_array_equal(np.asarray(positions[frame.frame], dtype=np.float32), xyz)
    assert overrides_seen == 12  # the agreeing manual label is no override


def test_series_are_columns_per_frame(built: Path, rrd: Path) -> None:
    chunks = chunks_by_entity(rrd)
    for recording in ("s1", "m1"):
        frames = list(iter_frames(built, recording))
        points = column_by_frame(chunks[f"/{recording}/series/points"], "Scalars:scalars")
        dust = column_by_frame(chunks[f"/{recording}/series/dust_share"], "Scalars:scalars")
        disagreement = column_by_frame(chunks[f"/{recording}/series/disagreement"], "Scalars:scalars")
        score = column_by_frame(chunks[f"/{recording}/series/prelabel_score_mean"], "Scalars:scalars")
        for frame in frames:
            assert points[frame.frame] == [frame.n_points]
            share = np.count_nonzero(frame.points["label"] == LABEL_DUST) / frame.n_points
            assert dust[frame.frame] == pytest.approx([share])
            assert score[frame.frame] == pytest.approx([frame.points["prelabel_score"].mean(dtype=np.float64)])
            manual = sum(count for name, count in expected_classes(dict(frame.points)).items() if "manual" in name)
            assert disagreement[frame.frame] == [manual]
    assert column_by_frame(chunks["/s1/series/disagreement"], "Scalars:scalars")[0] == [12]


def test_range_images_hold_the_first_return(built: Path, rrd: Path) -> None:
    chunks = chunks_by_entity(rrd)
    frame = next(iter_frames(built, "s1"))
    formats = column_by_frame(chunks["/s1/range_image/range"], "DepthImage:format")
    buffers = column_by_frame(chunks["/s1/range_image/range"], "DepthImage:buffer")
    width, height = formats[0][0]["width"], formats[0][0]["height"]
    assert (height, width) == (16, 256)  # build_scene: 16 rings x 256 columns
    image = np.frombuffer(bytes(buffers[0][0]), dtype=np.uint16).reshape(height, width)
    first = frame.points["echo"] == 0
    ring, column = frame.points["ring"][first], frame.points["column"][first]
    expected = np.clip((frame.points["range_mm"][first] + 5) // 10, 1, 65535)
    np.testing.assert_array_equal(image[ring, column], expected)


def blueprint_mappings(path: Path) -> set[tuple[str, str]]:
    """(target, source) of every component mapping of the .rrd's blueprint."""
    reader = RrdReader(path)
    (blueprint,) = reader.blueprints()
    mappings = []
    for chunk in reader.stream(store=blueprint):
        batch = chunk.to_record_batch()
        if "VisualizerInstruction:component_map" in batch.schema.names:
            mappings.extend(batch.column("VisualizerInstruction:component_map").to_pylist())
    return {
        (mapping["target"], source["source"]) for row in mappings for mapping in row for source in mapping["sources"]
    }


def test_blueprint_maps_intensity_and_reflectivity_colours(rrd: Path) -> None:
    mapped = blueprint_mappings(rrd)
    assert mapped == {
        ("Points3D:colors", "IntensityColouring:colors"),
        ("Points3D:colors", "ReflectivityColouring:colors"),
        ("Points3D:class_ids", "PrelabelCue:class_ids"),
    }


def test_each_points_deciding_cue_is_its_own_channel(built: Path, rrd: Path) -> None:
    chunks = chunks_by_entity(rrd)
    decided: Counter[int] = Counter()
    for recording in ("s1", "m1"):
        by_cue = column_by_frame(chunks[f"/{recording}/world/sensor/points"], "PrelabelCue:class_ids")
        formats = column_by_frame(chunks[f"/{recording}/range_image/cue"], "SegmentationImage:format")
        buffers = column_by_frame(chunks[f"/{recording}/range_image/cue"], "SegmentationImage:buffer")
        series = {
            entity.rsplit("/", 1)[1]: column_by_frame(batches, "Scalars:scalars")
            for entity, batches in chunks.items()
            if entity.startswith(f"/{recording}/series/cue/")
        }
        seen: set[int] = set()
        for frame in iter_frames(built, recording):
            cue = frame.points["prelabel_cue"]
            assert by_cue[frame.frame] == (cue.astype(np.int64) + 16).tolist()
            width, height = formats[frame.frame][0]["width"], formats[frame.frame][0]["height"]
            stored = np.frombuffer(bytes(buffers[frame.frame][0]), dtype=np.uint8)
            assert len(stored) == height * width  # cue class ids fit a byte: one per pixel
            image = stored.reshape(height, width)
            first = (frame.points["echo"] == 0) & (frame.points["ring"] != UNKNOWN_INDEX)
            np.testing.assert_array_equal(
                image[frame.points["ring"][first], frame.points["column"][first]], cue[first].astype(np.uint16) + 16
            )
            counts = Counter(cue.tolist())
            seen |= set(counts)
            decided.update(counts)
            for code in seen | {Cue(code).value for code in counts}:
                assert series[Cue(code).name.lower()][frame.frame] == [counts.get(code, 0)]
        assert sorted(series) == sorted(Cue(code).name.lower() for code in seen)  # only cues that decided
    assert {Cue.SURFACE, Cue.MAP_SUPPORT} <= set(decided)  # a static and a moving recording


def test_a_store_without_the_cue_column_still_shows(
    built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    older = tmp_path / "older"
    shutil.copytree(built, older)
    parts = sorted((older / POINTS_DIR).glob(f"recording=*/{PART_NAME}"))
    assert len(parts) == 2
    for part in parts:
        pq.write_table(pq.read_table(part).drop_columns(["prelabel_cue"]), part)
    path = tmp_path / "older.rrd"
    code, _, stderr = run(["qa", str(older), "--out", str(path)], capsys)
    assert code == 0, stderr
    chunks = chunks_by_entity(path)
    assert "/s1/world/sensor/points" in chunks
    assert not any("/cue" in entity for entity in chunks)
    batches = chunks["/s1/world/sensor/points"]
    assert not any("PrelabelCue:class_ids" in batch.schema.names for batch in batches)
    (entries,) = chunks["/"][0].column("AnnotationContext:context").to_pylist()[0]
    assert sorted(entry["class_id"] for entry in entries) == [class_id for class_id, _, _ in CLASSES]
    assert ("Points3D:class_ids", "PrelabelCue:class_ids") not in blueprint_mappings(path)
    assert len(blueprint_mappings(path)) == 2


def test_a_cue_code_this_version_does_not_know_is_shown_by_number(
    built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    newer = tmp_path / "newer"
    shutil.copytree(built, newer)
    part = newer / POINTS_DIR / f"recording=s1/{PART_NAME}"
    table = pq.read_table(part)
    cue = table.column("prelabel_cue").to_numpy().copy()
    cue[:10] = 250  # a cue a newer pre-labeler added
    index = table.schema.get_field_index("prelabel_cue")
    pq.write_table(table.set_column(index, table.schema.field(index), pa.array(cue)), part)
    path = tmp_path / "newer.rrd"
    code, _, stderr = run(["qa", str(newer), "--recording", "s1", "--out", str(path)], capsys)
    assert code == 0, stderr
    chunks = chunks_by_entity(path)
    counts = column_by_frame(chunks["/s1/series/cue/cue_250"], "Scalars:scalars")
    assert sum(value[0] for value in counts.values()) == 10
    by_cue = column_by_frame(chunks["/s1/world/sensor/points"], "PrelabelCue:class_ids")
    assert sum(ids.count(16 + 250) for ids in by_cue.values()) == 10


def test_rerun_verifies_the_file_and_reruns_compare_equal(built: Path, rrd: Path, tmp_path: Path) -> None:
    verified = subprocess.run([RERUN, "rrd", "verify", rrd], capture_output=True, text=True, check=False)
    assert verified.returncode == 0, verified.stderr
    again = tmp_path / "again.rrd"
    with pytest.raises(SystemExit):
        main(["qa", str(built), "--out", str(again)])
    same = subprocess.run([RERUN, "rrd", "compare", rrd, again], capture_output=True, text=True, check=False)
    assert same.returncode == 0, same.stderr[-2000:]
    fewer = tmp_path / "fewer.rrd"
    with pytest.raises(SystemExit):
        main(["qa", str(built), "--out", str(fewer), "--frames", "1:"])
    differs = subprocess.run([RERUN, "rrd", "compare", rrd, fewer], capture_output=True, text=True, check=False)
    assert differs.returncode != 0


def test_recording_and_frame_selection(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "part.rrd"
    code, stdout, _ = run(["qa", str(built), "--recording", "m1", "--frames", "2:6:2", "--out", str(path)], capsys)
    assert code == 0
    assert "1 recording(s), 2 frame(s)" in stdout
    chunks = chunks_by_entity(path)
    assert not any(entity.startswith("/s1/") for entity in chunks)
    assert sorted(column_by_frame(chunks["/m1/world/sensor/points"], "Points3D:class_ids")) == [2, 4]
    assert sorted(column_by_frame(chunks["/m1/series/points"], "Scalars:scalars")) == [2, 4]


def test_existing_rrd_is_overwritten(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "old.rrd"
    assert run(["qa", str(built), "--recording", "m1", "--out", str(path)], capsys)[0] == 0
    whole = path.stat().st_size
    assert run(["qa", str(built), "--recording", "m1", "--frames", ":1", "--out", str(path)], capsys)[0] == 0
    assert path.stat().st_size < whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.rrd"]  # no temporary file left


def _assert_bad(argv: list[str], capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    code, stdout, stderr = run(argv, capsys)
    assert code == 2
    assert stdout == ""
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("dustdata: error: ")
    for needle in needles:
        assert needle in lines[0]
    return lines[0]


def test_foreign_file_at_out_is_refused(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mine = tmp_path / "notes.rrd"
    mine.write_text("my notes, not a Rerun file\n", encoding="utf-8")
    _assert_bad(["qa", str(built), "--out", str(mine)], capsys, str(mine), "not a Rerun .rrd file")
    assert mine.read_text(encoding="utf-8") == "my notes, not a Rerun file\n"
    folder = tmp_path / "folder.rrd"
    folder.mkdir()
    _assert_bad(["qa", str(built), "--out", str(folder)], capsys, "is a folder")
    _assert_bad(["qa", str(built), "--out", str(tmp_path / "qa.txt")], capsys, "must end in .rrd")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.rrd", "notes.rrd"]


def test_unknown_recording_and_empty_selection(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x.rrd")
    _assert_bad(["qa", str(built), "--recording", "nope", "--out", out], capsys, "no recording 'nope'", "m1, s1")
    _assert_bad(["qa", str(built), "--frames", "100:", "--out", out], capsys, "selects no frames", "s1 has 6")
    assert not (tmp_path / "x.rrd").exists()


def test_empty_or_missing_build(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x.rrd")
    _assert_bad(["qa", str(tmp_path / "nothing"), "--out", out], capsys, "not a dustdata store")
    empty = tmp_path / "empty"
    empty.mkdir()
    pq.write_table(read_frames(built).slice(0, 0), empty / FRAMES_FILE)
    _assert_bad(["qa", str(empty), "--out", out], capsys, "holds no frames")
    assert not (tmp_path / "x.rrd").exists()


def test_missing_point_file_is_one_line(built: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken = tmp_path / "broken"
    (broken / "points").mkdir(parents=True)
    pq.write_table(read_frames(built), broken / FRAMES_FILE)  # no point files: the reading thread fails
    _assert_bad(["qa", str(broken), "--out", str(tmp_path / "x.rrd")], capsys, "missing point file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken"]


def test_exactly_one_sink(built: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, stderr = run(["qa", str(built)], capsys)
    assert code == 2
    assert "exactly one of --out FILE.rrd, --spawn, --serve" in stderr
    code, _, stderr = run(["qa", str(built), "--frames", "a:b", "--spawn"], capsys)
    assert code == 2
    assert "not python slice syntax" in stderr


def test_read_ahead_keeps_order_and_stops_early() -> None:
    produced: list[int] = []

    def numbers() -> object:
        for number in range(100):
            produced.append(number)
            yield number

    ahead = read_ahead(numbers(), depth=4)  # type: ignore[arg-type]
    assert [next(ahead) for _ in range(10)] == list(range(10))
    ahead.close()  # the reader stops: it is at most a queue ahead, not at the end
    assert len(produced) <= 10 + 4 + 2
    assert list(read_ahead(iter(range(50)), depth=3)) == list(range(50))  # type: ignore[arg-type]


def test_cue_names_and_colours_follow_the_enum() -> None:
    assert [name for _, name, _ in CUE_CLASSES] == ["cue: " + cue.name.lower().replace("_", " ") for cue in Cue]
    assert [class_id for class_id, _, _ in CUE_CLASSES] == [16 + cue.value for cue in Cue]
    assert cue_name(250) == "cue 250"  # a code a newer pre-labeler wrote
    assert cue_key(Cue.SECOND_RETURN) == "second_return"
    colours = [cue_colour(code) for code in range(32)]
    assert len(set(colours)) == len(colours)  # room for the cues to come
    assert {class_id for class_id, _, _ in CLASSES}.isdisjoint(class_id for class_id, _, _ in CUE_CLASSES)
