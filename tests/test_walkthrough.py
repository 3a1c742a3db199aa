"""docs/walkthrough.md: every command on the page runs, in order, and does what the page says."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

WALKTHROUGH = Path(__file__).resolve().parents[1] / "docs" / "walkthrough.md"


def commands() -> list[list[str]]:
    """The page's ``sh`` blocks, one argv per line, in page order."""
    blocks = re.findall(r"```sh\n(.*?)```", WALKTHROUGH.read_text(encoding="utf-8"), flags=re.DOTALL)
    return [shlex.split(line) for block in blocks for line in block.splitlines() if line.strip()]


def correct_one_point(project: Path) -> None:
    """What an annotator does in labelCloud: one point's class flipped in its segmentation file."""
    first = min((project / "segmentation").glob("*.bin"))
    labels = np.fromfile(first, dtype=np.int8)
    labels[0] = 1 - labels[0]
    labels.tofile(first)


def test_every_walkthrough_command_runs_in_order(tmp_path: Path) -> None:
    argvs = commands()
    assert all(argv[0] == "dustdata" for argv in argvs), "the walkthrough runs dustdata commands only"
    outputs: dict[str, str] = {}
    for argv in argvs:
        result = subprocess.run(
            [sys.executable, "-m", "dustdata", *argv[1:]], cwd=tmp_path, capture_output=True, text=True, check=False
        )
        assert result.returncode == 0, f"{shlex.join(argv)}: {result.stderr}"
        outputs[shlex.join(argv[1:3])] = result.stdout
        if argv[1:3] == ["labelcloud", "export"]:
            correct_one_point(tmp_path / "project")
    assert (tmp_path / "build" / "manifest.json").is_file()
    imported = outputs["labelcloud import"]
    changes = re.findall(
        r"^\S+: \d+ points, (\d+) dust -> nondust, (\d+) nondust -> dust$", imported, flags=re.MULTILINE
    )
    assert len(changes) == 3  # the three frames --review 3 exported
    assert sum(int(a) + int(b) for a, b in changes) == 1  # exactly the one correction
    assert "wrote manual label set" in imported
    assert "walkthrough" in outputs["labels log"]
    assert (tmp_path / "qa.rrd").stat().st_size > 0
    assert {path.name.split("-")[0] for path in (tmp_path / "hf" / "data").glob("*.parquet")} <= {
        "train",
        "validation",
        "test",
    }
    assert list((tmp_path / "hf" / "data").glob("train-*.parquet"))
    assert (tmp_path / "s3dis" / "Area_1").is_dir()
    assert (tmp_path / "kitti" / "sequences").is_dir()
    assert "lidror" in outputs["evaluate build"].lower()
    assert (tmp_path / "release" / "SHA256SUMS").is_file()
    assert (tmp_path / "release" / "croissant.json").is_file()
