"""``dustdata evaluate`` on built datasets: what it scores against, splits, grids, its output forms."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from dustdata.build.pipeline import build_dataset
from dustdata.cli import main
from dustdata.dataset.labels import write_manual_labels
from dustdata.dataset.store import iter_frames
from dustdata.evaluate.run import EvaluateOptions, evaluate_build
from dustdata.frame import LABEL_DUST, LABEL_NONDUST
from dustdata.steps.extract import source_frame

import build_scene

CONFIG = """
[dataset]
name = "evaluate"
version = "1.0.0"

[[subsets]]
name = "hall"
kind = "static"

[[subsets]]
name = "yard"
kind = "moving"

[[recordings]]
subset = "hall"
name = "s1"
path = "raw/s1.scene"
reference = { frames = "0:3" }
frames = "3:"
truth = "truth.parquet"

[[recordings]]
subset = "hall"
name = "s2"
path = "raw/s2.scene"
reference = { path = "raw/s2_clean.scene" }
truth = "truth.parquet"

[[recordings]]
subset = "yard"
name = "m1"
path = "raw/m1.scene"
reference = { path = "raw/m1_clean.scene" }
"""


def make_build(root: Path) -> tuple[Path, Path]:
    raw = root / "raw"
    raw.mkdir(parents=True)
    small = {"rings": 12, "columns": 192}
    build_scene.write_scene(raw / "s1.scene", frames=9, dust_from=3, seed=1, **small)
    build_scene.write_scene(raw / "s2.scene", frames=6, seed=2, **small)
    build_scene.write_scene(raw / "s2_clean.scene", frames=3, seed=3, dust_probability=0.0, **small)
    build_scene.write_scene(raw / "m1.scene", frames=6, seed=4, speed_m_s=0.5, **small)
    build_scene.write_scene(raw / "m1_clean.scene", frames=6, seed=5, speed_m_s=0.5, dust_probability=0.0, **small)
    build_scene.write_truth(root / "truth.parquet", {name: raw / f"{name}.scene" for name in ("s1", "s2")})
    config = root / "dataset.toml"
    config.write_text(CONFIG, encoding="utf-8")
    out = root / "out"
    result = build_dataset(config, out, jobs=1, opener=build_scene.open_scene)
    assert result.ok, result.describe()
    return config, out


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return make_build(tmp_path_factory.mktemp("evaluate"))


def run_cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exit_info:
        main(["evaluate", *(str(arg) for arg in args)])
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


def source_frames(out: Path, recording: str) -> list[int]:
    return [source_frame(frame) for frame in iter_frames(out, recording)]


def write_splits(out: Path, lists: dict[str, dict[str, list[str]]]) -> None:
    for subset, splits in lists.items():
        for split in ("train", "val", "test"):
            path = out / "splits" / subset / f"{split}.txt"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("".join(f"{line}\n" for line in splits.get(split, [])), encoding="utf-8")


def test_without_manual_labels_it_says_it_scores_against_the_prelabels(
    built: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    _, out = built
    code, text, err = run_cli(capsys, out, "--method", "LIDROR")
    assert code == 0, err
    assert "scored against the pre-labels (the build has no manual labels)" in text
    rows = {line.split()[0]: line.split() for line in text.splitlines() if line.split()}
    assert {"hall", "yard", "overall"} <= set(rows)
    assert rows["hall"][1] == str(len(source_frames(out, "s1")) + len(source_frames(out, "s2")))
    code, text, _ = run_cli(capsys, out, "--method", "ror", "--format", "json")
    document = json.loads(text)
    assert document["against"]["kind"] == "labels"
    assert document["against"]["manual"] == 0
    assert document["against"]["prelabel"] == document["overall"]["points"] > 0
    assert "the build has no manual labels" in document["against"]["description"]


def test_the_prelabel_method_needs_manual_labels_or_truth(
    built: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    config, out = built
    code, _, err = run_cli(capsys, out, "--method", "prelabel")
    assert code == 2
    assert err.count("\n") == 1
    assert "no manual labels to score the pre-labels against" in err
    code, text, err = run_cli(
        capsys, out, "--method", "prelabel", "--against", "truth", "--config", config, "--format", "json"
    )
    assert code == 0, err
    document = json.loads(text)
    assert document["against"]["kind"] == "truth"
    assert document["against"]["without_truth"] == ["m1"]
    assert "ground truth" in document["against"]["description"]
    # the same counts the build's manifest recorded for the pre-labels against the truth
    manifest = json.loads((out / "manifest.json").read_text())
    hall = next(entry for entry in manifest["subsets"] if entry["name"] == "hall")["truth"]
    row = next(row for row in document["subsets"] if row["name"] == "hall")
    for key in ("true_positive", "false_positive", "false_negative", "true_negative"):
        assert row[key] == hall[key], key
    assert next(row for row in document["subsets"] if row["name"] == "yard")["points"] == 0
    code, _, err = run_cli(capsys, out, "--method", "prelabel", "--against", "truth")
    assert code == 2
    assert "--config" in err


def test_manual_labels_are_counted_and_score_the_prelabels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config, out = make_build(tmp_path)
    first = next(iter_frames(out, "s2"))
    pick = np.arange(40)
    labels = pa.table(
        {
            "frame": np.zeros(len(pick), dtype=np.uint32),
            "ring": first.points["ring"][pick],
            "column": first.points["column"][pick],
            "echo": first.points["echo"][pick],
            "label": np.where(first.points["label"][pick] == LABEL_DUST, LABEL_NONDUST, LABEL_DUST).astype(np.uint8),
        }
    )
    write_manual_labels(out, "s2", labels)
    assert build_dataset(config, out, jobs=1, opener=build_scene.open_scene).ok
    code, text, err = run_cli(capsys, out, "--method", "lior", "--format", "json")
    assert code == 0, err
    against = json.loads(text)["against"]
    assert against["manual"] == 40
    assert "40 manual" in against["description"]
    assert "pre-label (" in against["description"]
    code, text, err = run_cli(capsys, out, "--method", "prelabel", "--format", "json")
    assert code == 0, err
    document = json.loads(text)
    assert document["against"]["kind"] == "manual labels"
    assert document["overall"]["points"] == 40
    # every hand label contradicts the pre-label: the pre-labels got all 40 wrong
    assert document["overall"]["true_positive"] + document["overall"]["true_negative"] == 0


def test_splits_and_grid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, source = make_build(tmp_path / "data")
    out = tmp_path / "copy"
    shutil.copytree(source, out)
    code, _, err = run_cli(capsys, out, "--method", "lidror", "--grid")
    assert code == 2
    assert "run dustdata split" in err
    s1, s2, m1 = (source_frames(out, name) for name in ("s1", "s2", "m1"))
    write_splits(
        out,
        {
            "hall": {
                "train": [f"s1/{index}" for index in s1[:3]],
                "val": [f"s1/{index}" for index in s1[3:]] + [f"s2/{s2[0]}"],
                "test": [f"s2/{index}" for index in s2[1:]],
            },
            "yard": {"val": [f"m1/{index}" for index in m1[:3]], "test": [f"m1/{index}" for index in m1[3:]]},
        },
    )
    code, text, err = run_cli(capsys, out, "--method", "lidror", "--split", "test", "--format", "json")
    assert code == 0, err
    frames = {row["name"]: row["frames"] for row in json.loads(text)["subsets"]}
    assert frames == {"hall": len(s2) - 1, "yard": len(m1) - 3}
    code, text, err = run_cli(capsys, out, "--method", "lidror", "--grid", "--param", "mu=150", "--format", "json")
    assert code == 0, err
    document = json.loads(text)
    assert document["grid"] == {"search": "val", "select": "f1", "candidates": 18}
    assert document["frames"] == "test split"
    for row in document["subsets"]:
        assert row["params"]["mu"] == 150.0
        assert row["search"]["frames"] == {"hall": len(s1) - 3 + 1, "yard": 3}[row["name"]]
    # the chosen candidate is the best on the validation frames
    report = evaluate_build(out, EvaluateOptions("lidror", {"mu": 150.0}, grid=True))
    for row in report.subsets:
        searched = [
            evaluate_build(out, EvaluateOptions("lidror", {**row.params, "n": n}, split="val")) for n in (4, 6, 8)
        ]
        f1 = [next(r for r in result.subsets if r.name == row.name).confusion.f1 or 0.0 for result in searched]
        assert row.search is not None
        assert (row.search.f1 or 0.0) == pytest.approx(max(f1))
    code, text, err = run_cli(capsys, out, "--method", "lidror", "--grid", "--format", "markdown")
    assert code == 0, err
    assert "| Subset | mu | R_min | phi | N | Accuracy (avg) | Precision | Recall | F1 | IoU |" in text
    assert "parameters: alpha=0.006134" in text
    code, _, err = run_cli(capsys, out, "--method", "lidror", "--grid", "--split", "val")
    assert code == 2
    assert "val" in err


def test_stale_split_lists_and_bad_lines_are_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, source = make_build(tmp_path / "data")
    out = tmp_path / "copy"
    shutil.copytree(source, out)
    write_splits(out, {"hall": {"test": ["s1/5", "s1/999"]}, "yard": {}})
    code, _, err = run_cli(capsys, out, "--method", "ror", "--split", "test")
    assert code == 0, err
    assert "dustdata: warning:" in err
    assert "hall/test.txt: 1 listed frames are not in the build" in err
    (out / "splits" / "hall" / "test.txt").write_text("s1/5\ns1-5\n", encoding="utf-8")
    code, _, err = run_cli(capsys, out, "--method", "ror", "--split", "test")
    assert code == 2
    assert "test.txt: line 2: 's1-5' is not <recording>/<source frame>" in err


def test_not_a_build(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(capsys, tmp_path, "--method", "ror")
    assert code == 2
    assert err == f"dustdata: error: {tmp_path}: not a dustdata build (no manifest.json; dustdata build writes one)\n"
    code, _, err = run_cli(capsys, tmp_path, "--method", "ror", "--param", "k=2")
    assert code == 2
    assert "ror has no parameter 'k'" in err
