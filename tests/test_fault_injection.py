"""Fault injection: ``kill -9`` at chosen points of a command, then a re-run gives the same bytes and loses nothing.

The command runs in a child interpreter that SIGKILLs itself at the chosen point (the Nth
call of a function on the write path), so the points are hit deterministically, not by timing.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import DUAL_STEM, OUSTER_DATA

CAPTURE = OUSTER_DATA / f"{DUAL_STEM}.pcap"

#: Child script: patch ``target`` (module:attribute, on a class when dotted) to SIGKILL on call ``nth``, then run the CLI.
CHILD = """
import importlib, os, signal, sys
target, nth = sys.argv[1], int(sys.argv[2])
module_name, attribute = target.split(":")
owner = importlib.import_module(module_name)
*path, name = attribute.split(".")
for part in path:
    owner = getattr(owner, part)
real = getattr(owner, name)
calls = [0]
def killing(*args, **kwargs):
    calls[0] += 1
    if calls[0] == nth:
        os.kill(os.getpid(), signal.SIGKILL)
    return real(*args, **kwargs)
setattr(owner, name, killing)
from dustdata.cli import main
main(sys.argv[3:])
"""

#: (function patched, which call kills): inside decoding, while the store is written, and at each step of the swap.
INGEST_POINTS = [
    ("dustdata.dataset.store:RecordingWriter.add", 1),  # decoding, nothing complete yet
    ("dustdata.dataset.store:write_frames", 1),  # partition written, frames.parquet not yet
    ("pathlib:Path.rename", 1),  # the swap: before the old store is moved aside
    ("pathlib:Path.rename", 2),  # the swap: old store aside, new one not yet in place
    ("dustdata.files:shutil.rmtree", 1),  # the swap done, the old store not yet removed
]


def snapshot(root: Path) -> dict[str, bytes]:
    return {path.relative_to(root).as_posix(): path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}


def dustdata(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "dustdata", *argv], capture_output=True, text=True, check=False)


def killed(target: str, nth: int, *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", CHILD, target, str(nth), *argv], capture_output=True, text=True, check=False
    )


@pytest.fixture(scope="module")
def reference_store(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    out = tmp_path_factory.mktemp("reference") / "store"
    assert dustdata("ingest", str(CAPTURE), "--out", str(out)).returncode == 0
    return snapshot(out)


@pytest.mark.parametrize(("target", "nth"), INGEST_POINTS)
@pytest.mark.parametrize("existing", [False, True], ids=["new", "replacing"])
def test_ingest_killed_anywhere_reruns_to_the_same_bytes(
    tmp_path: Path, reference_store: dict[str, bytes], target: str, nth: int, existing: bool
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    (work / "keep.txt").write_text("the user's file beside the store")
    out = work / "store"
    if existing:
        assert dustdata("ingest", str(CAPTURE), "--out", str(out)).returncode == 0
    result = killed(target, nth, "ingest", str(CAPTURE), "--out", str(out))
    if result.returncode != -signal.SIGKILL:
        # a first ingest has one rename and nothing to remove: those points are never reached
        assert not existing, result.stderr
        assert target != "dustdata.dataset.store:RecordingWriter.add", result.stderr
        assert result.returncode == 0, result.stderr
    if existing and out.exists():
        # whatever the kill left at `out` is a whole store, old or new, never a mix
        assert snapshot(out) == reference_store
    rerun = dustdata("ingest", str(CAPTURE), "--out", str(out))
    assert rerun.returncode == 0, rerun.stderr
    assert snapshot(out) == reference_store
    assert sorted(entry.name for entry in work.iterdir()) == ["keep.txt", "store"]
    assert (work / "keep.txt").read_text() == "the user's file beside the store"


#: Kill points of an export: the n-th file renamed into place (atomic writes), and each step of a folder swap.
EXPORT_POINTS = [("pathlib:Path.replace", 1), ("pathlib:Path.replace", 3), ("pathlib:Path.rename", 1)]
EXPORT_POINTS += [("pathlib:Path.rename", 2), ("dustdata.files:shutil.rmtree", 1)]


@pytest.fixture(scope="module")
def small_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("export-faults")
    assert dustdata("simulate", str(root / "sim"), "--scale", "0.05").returncode == 0
    built = dustdata("build", str(root / "sim" / "dataset.toml"), "--out", str(root / "build"))
    assert built.returncode == 0, built.stderr
    return root / "build"


@pytest.mark.parametrize("export", ["parquet", "s3dis", "kitti"])
def test_exports_killed_anywhere_rerun_to_the_same_bytes(tmp_path: Path, small_build: Path, export: str) -> None:
    reference = tmp_path / "reference"
    assert dustdata("export", export, str(small_build), "--out", str(reference)).returncode == 0
    expected = snapshot(reference)
    kills = 0
    for existing in (False, True):
        for target, nth in EXPORT_POINTS:
            work = tmp_path / f"work-{existing}-{target.rsplit('.', 1)[-1]}-{nth}"
            work.mkdir()
            (work / "keep.txt").write_text("the user's")
            out = work / "out"
            if existing:
                assert dustdata("export", export, str(small_build), "--out", str(out)).returncode == 0
            result = killed(target, nth, "export", export, str(small_build), "--out", str(out))
            kills += result.returncode == -signal.SIGKILL
            assert result.returncode in (0, -signal.SIGKILL), result.stderr
            rerun = dustdata("export", export, str(small_build), "--out", str(out))
            assert rerun.returncode == 0, rerun.stderr
            assert snapshot(out) == expected, (target, nth, existing)
            assert sorted(entry.name for entry in work.iterdir()) == ["keep.txt", "out"]
    assert kills >= 2  # the points an export reaches (a new and a replaced export): the kills really happened
