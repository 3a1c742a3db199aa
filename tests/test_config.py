from __future__ import annotations

import json
from pathlib import Path

import pytest

from dustdata.dataset.config import config_schema, key_path, load_config
from dustdata.errors import ConfigError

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
