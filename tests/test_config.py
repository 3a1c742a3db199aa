from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import pytest

from dustdata.dataset.config import config_schema, key_path, load_config
from dustdata.errors import ConfigError
from dustdata.steps.prelabel import PrelabelParams

ROOT = Path(__file__).resolve().parents[1]

ISSUE_EXAMPLE = """
[dataset]
name = "UCHILE-Dust"
version = "1.0.0"
license = "CC-BY-4.0"

[defaults]
min_range_m = 0.3
max_range_m = 50.0
echoes = "merge"

[[subsets]]
name = "interior-1"
kind = "static"
split = [82, 9, 9]

[[subsets]]
name = "caren"
kind = "moving"
max_range_m = 30.0
prelabel = { zeta_m = 0.3, delta = 2 }

[[recordings]]
subset = "interior-1"
name = "int1-r01"
path = "raw/int1_r01.pcap"
meta = "raw/int1_r01.json"
reference = { frames = "0:20" }
frames = "20:"

[[recordings]]
subset = "caren"
name = "caren-r01"
path = "raw/caren_r01"
points_topic = "/ouster/points"
second_return_topic = "/ouster/points2"
odometry_topic = "/odom"
reference = { path = "raw/caren_clean" }
truth = "truth/caren_r01.parquet"
echoes = "first"
prelabel = { delta = 3 }
crop_box = { min = [-1.0, -0.5, -0.5], max = [0.2, 0.5, 0.5] }
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "dataset.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_issue_example_resolves_overrides(tmp_path: Path) -> None:
    config = load_config(write(tmp_path, ISSUE_EXAMPLE))
    assert config.name == "UCHILE-Dust"
    assert [subset.name for subset in config.subsets] == ["interior-1", "caren"]
    static, moving = config.recordings
    assert static.kind == "static"
    assert static.source.path == tmp_path.resolve() / "raw/int1_r01.pcap"
    assert static.reference.path == static.source.path
    assert static.reference.frames == "0:20"
    assert static.source.selection() == slice(20, None, 1)
    assert static.params.max_range_m == 50.0
    assert static.params.echoes == "merge"
    assert static.params.prelabel.resolved_method("static") == "range_image"
    assert moving.params.max_range_m == 30.0  # subset override
    assert moving.params.echoes == "first"  # recording override
    assert moving.params.prelabel.zeta_m == 0.3  # subset prelabel key kept...
    assert moving.params.prelabel.delta == 3  # ...recording prelabel key wins
    assert moving.params.crop_box is not None
    assert moving.params.crop_box.min_xyz == (-1.0, -0.5, -0.5)
    assert dict(moving.reference.topics)["odometry_topic"] == "/odom"
    assert moving.truth == tmp_path.resolve() / "truth/caren_r01.parquet"


def test_effective_config_is_relative_and_hash_tracks_parameters(tmp_path: Path) -> None:
    first = load_config(write(tmp_path, ISSUE_EXAMPLE)).recordings[0]
    effective = json.dumps(first.effective())
    assert str(tmp_path) not in effective
    assert first.effective()["source"]["path"] == "raw/int1_r01.pcap"
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    assert load_config(write(moved, ISSUE_EXAMPLE)).recordings[0].effective_sha256() == first.effective_sha256()
    changed = load_config(write(tmp_path, ISSUE_EXAMPLE.replace("max_range_m = 50.0", "max_range_m = 40.0")))
    assert changed.recordings[0].effective_sha256() != first.effective_sha256()


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ('echoes = "merge"', 'echoes = "both"', "defaults.echoes"),
        ('frames = "20:"', 'frames = "twenty"', "recordings[0].frames"),
        ('frames = "20:"', 'frames = "::0"', "recordings[0].frames"),
        ('reference = { frames = "0:20" }', 'reference = { frams = "0:20" }', "recordings[0].reference"),
        ('subset = "interior-1"\nname', 'subset = "interior-2"\nname', "recordings[0].subset"),
        ("split = [82, 9, 9]", "split = [82, 9, 8]", "subsets[0].split"),
        ("split = [82, 9, 9]", "split = [82, 9]", "subsets[0].split"),
        ('name = "caren-r01"', 'name = "int1-r01"', "recordings[1].name"),
        ('name = "caren-r01"', 'name = "bad/name"', "recordings[1].name"),
        ("min_range_m = 0.3", "min_range_m = 60.0", "max_range_m"),
        ("prelabel = { delta = 3 }", "prelabel = { delta = 0 }", "recordings[1].prelabel.delta"),
        ("min = [-1.0, -0.5, -0.5]", "min = [1.0, -0.5, -0.5]", "recordings[1].crop_box"),
        ('kind = "static"', 'kind = "tripod"', "subsets[0].kind"),
        ('version = "1.0.0"', 'version = "one"', "dataset.version"),
    ],
)
def test_errors_name_file_and_key_path(tmp_path: Path, old: str, new: str, expected: str) -> None:
    assert old in ISSUE_EXAMPLE
    path = write(tmp_path, ISSUE_EXAMPLE.replace(old, new, 1))
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: ")
    assert expected in message
    assert "\n" not in message


def test_missing_sections_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"dataset.toml: <top level>: 'recordings' is a required property"):
        load_config(write(tmp_path, ISSUE_EXAMPLE.split("[[recordings]]", maxsplit=1)[0]))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[dataset\nname = 1"))
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")


def test_key_path_formatting() -> None:
    assert key_path(["recordings", 2, "reference", "frames"]) == "recordings[2].reference.frames"
    assert key_path([]) == "<top level>"


def test_schema_copy_matches_the_packaged_schema() -> None:
    # the packaged schema is the source; schemas/ holds a copy generated from it (see test_store)
    shipped = (ROOT / "dustdata" / "schemas" / "config.schema.json").read_bytes()
    assert json.loads((ROOT / "schemas" / "config.schema.json").read_bytes()) == json.loads(shipped)
    assert config_schema() == json.loads(shipped)


@pytest.mark.parametrize(
    ("old", "new", "expected"),
    [
        ("max_range_m = 50.0", "max_range_m = nan", "defaults.max_range_m: nan is not a finite number"),
        ("min_range_m = 0.3", "min_range_m = -inf", "defaults.min_range_m: -inf is not a finite number"),
        ("zeta_m = 0.3", "zeta_m = inf", "subsets[1].prelabel.zeta_m: inf is not a finite number"),
        ("max_range_m = 30.0", "max_range_m = +nan", "subsets[1].max_range_m: nan is not a finite number"),
        ("split = [82, 9, 9]", "split = [82, nan, 9]", "subsets[0].split[1]: nan is not a finite number"),
        ("min = [-1.0, -0.5, -0.5]", "min = [-1.0, -inf, -0.5]", "recordings[1].crop_box.min[1]: -inf is not"),
        ("prelabel = { delta = 3 }", "prelabel = { delta = 3, zeta_m = nan }", "recordings[1].prelabel.zeta_m: nan"),
    ],
)
def test_nan_and_inf_are_rejected_with_the_key_path(tmp_path: Path, old: str, new: str, expected: str) -> None:
    assert old in ISSUE_EXAMPLE
    path = write(tmp_path, ISSUE_EXAMPLE.replace(old, new, 1))
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert str(caught.value).startswith(f"{path}: {expected}")


def test_subset_without_recordings_is_an_error(tmp_path: Path) -> None:
    extra = '[[subsets]]\nname = "spare"\nkind = "static"\n\n[[recordings]]'
    path = write(tmp_path, ISSUE_EXAMPLE.replace("[[recordings]]", extra, 1))
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert str(caught.value).startswith(f'{path}: subsets[2] "spare" has no recordings')


@pytest.mark.parametrize("frames", ["5:5", "9:3", ":0", "-2:-5", "-4:0", "0:0:2"])
def test_frames_that_select_nothing_for_any_length_are_rejected(tmp_path: Path, frames: str) -> None:
    path = write(tmp_path, ISSUE_EXAMPLE.replace('frames = "20:"', f'frames = "{frames}"', 1))
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert (
        str(caught.value)
        == f"{path}: recordings[0].frames: {frames!r} selects no frames whatever the recording's length"
    )


def test_selection_beyond_the_recording_names_file_and_key(tmp_path: Path) -> None:
    from dustdata.frame import Frame, make_points
    from dustdata.steps.extract import EmptySelectionError

    path = write(tmp_path, ISSUE_EXAMPLE)
    static = load_config(path).recordings[0]

    def frames(count: int) -> list[Frame]:
        points = make_points(1, range_mm=[1000])
        return [Frame("r", index, index, 0, 1, points, complete=True) for index in range(count)]

    assert len(list(static.source.select(frames(21)))) == 1
    with pytest.raises(EmptySelectionError) as caught:
        list(static.source.select(frames(20)))
    assert str(caught.value) == (
        f"{path}: recordings[0].frames = '20:' selects no frames: the recording has 20 complete frames"
    )
    assert len(list(static.reference.select(frames(3)))) == 3
    with pytest.raises(EmptySelectionError, match=r"recordings\[0\].reference.frames = '0:20' selects no frames"):
        list(static.reference.select(frames(0)))


def test_missing_inputs_name_their_key(tmp_path: Path) -> None:
    path = write(tmp_path, ISSUE_EXAMPLE)
    static, moving = load_config(path).recordings
    root = tmp_path.resolve()

    def problem(recording: object) -> str:
        with pytest.raises(ConfigError) as caught:
            recording.check_inputs()  # type: ignore[attr-defined]
        return str(caught.value)

    assert problem(static) == f"{path}: recordings[0].path: {root / 'raw/int1_r01.pcap'}: no such file or directory"
    (root / "raw").mkdir()
    (root / "raw/int1_r01.pcap").write_bytes(b"")
    assert problem(static) == f"{path}: recordings[0].meta: {root / 'raw/int1_r01.json'}: no such file or directory"
    (root / "raw/int1_r01.json").write_bytes(b"")
    static.check_inputs()  # the reference is the recording itself: nothing else to find
    (root / "raw/caren_r01").mkdir()
    assert (
        problem(moving)
        == f"{path}: recordings[1].reference.path: {root / 'raw/caren_clean'}: no such file or directory"
    )
    (root / "raw/caren_clean").mkdir()
    assert (
        problem(moving) == f"{path}: recordings[1].truth: {root / 'truth/caren_r01.parquet'}: no such file or directory"
    )


def test_message_fields_stay_out_of_the_effective_config(tmp_path: Path) -> None:
    static = load_config(write(tmp_path, ISSUE_EXAMPLE)).recordings[0]
    assert set(static.effective()) == {"name", "subset", "kind", "source", "reference", "truth", "params"}
    assert set(static.effective()["source"]) == {"path", "meta", "frames", "topics"}
    assert set(static.effective()["reference"]) == {"path", "meta", "frames", "topics"}


def test_every_prelabel_parameter_is_in_the_schema() -> None:
    # a parameter missing from the schema could not be set in a config (additionalProperties: false)
    table = config_schema()["$defs"]["params"]["properties"]["prelabel"]["properties"]
    assert {field.name for field in fields(PrelabelParams)} == set(table)


def test_map_coherence_window_is_read_as_a_pair(tmp_path: Path) -> None:
    text = ISSUE_EXAMPLE.replace(
        "prelabel = { zeta_m = 0.3, delta = 2 }",
        "prelabel = { zeta_m = 0.3, delta = 2, map_coherence_window = [2, 3], map_coherence_min_points = 5 }",
    )
    moving = load_config(write(tmp_path, text)).recordings[1].params.prelabel
    assert moving.map_coherence_window == (2, 3)
    assert moving.map_coherence_min_points == 5
