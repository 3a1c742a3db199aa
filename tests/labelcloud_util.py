"""Helpers of the labelCloud tests: a built synthetic dataset, the CLI, reading a project back."""

from __future__ import annotations

import json
import shutil
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from dustdata.cli import main
from dustdata.dataset.store import iter_frames

if TYPE_CHECKING:
    from pathlib import Path

    from dustdata.frame import Frame


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """Run the CLI; its exit code, stdout and stderr."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    captured = capsys.readouterr()
    return int(exit_info.value.code or 0), captured.out, captured.err


def ok(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run the CLI, expect success, return stdout."""
    code, stdout, stderr = run(argv, capsys)
    assert code == 0, stderr
    return stdout


def one_error_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("dustdata: error: ")
    return lines[0]


def copy_build(source: Path, target: Path) -> Path:
    shutil.copytree(source, target)
    return target


def manifest(project: Path) -> dict[str, Any]:
    document: dict[str, Any] = json.loads((project / "manifest.json").read_text(encoding="utf-8"))
    return document


def segmentation(project: Path, stem: str) -> np.ndarray:
    return np.fromfile(project / "segmentation" / f"{stem}.bin", dtype=np.int8)


def store_frames(build: Path, recording: str) -> dict[int, Frame]:
    """The recording's stored frames by source frame index."""
    return {int(frame.attrs["source_frame"]): frame for frame in iter_frames(build, recording)}


def point_labels(build: Path, recording: str) -> dict[tuple[int, int, int, int], tuple[int, int]]:
    """(source frame, ring, column, echo) -> (label, label_source) of every stored point."""
    table: dict[tuple[int, int, int, int], tuple[int, int]] = {}
    for source, frame in store_frames(build, recording).items():
        points = frame.points
        for ring, column, echo, label, origin in zip(
            points["ring"].tolist(),
            points["column"].tolist(),
            points["echo"].tolist(),
            points["label"].tolist(),
            points["label_source"].tolist(),
            strict=True,
        ):
            table[(source, ring, column, echo)] = (label, origin)
    return table


def tree(root: Path) -> dict[str, bytes]:
    return {
        path.relative_to(root).as_posix(): path.read_bytes()
        for path in sorted(root.rglob("*"))
        if path.is_file() and path.name != ".lock"
    }
