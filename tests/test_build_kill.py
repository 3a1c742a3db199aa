"""A killed build: no process of it survives, nothing changes in --out after it died, the re-run is identical."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import psutil
import pytest
from build_faults import start_build, visible_files
from test_build import build, make_dataset, tree_bytes


@pytest.fixture(scope="module")
def slow(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A dataset whose frames take 0.1 s each, and its uninterrupted build."""
    root = tmp_path_factory.mktemp("slow")
    config = make_dataset(root / "data", delay_s=0.1)
    twin = root / "twin"
    assert build(config, twin, jobs=1).ok  # type: ignore[attr-defined]
    return config, twin


def wait_for_workers(process: psutil.Process, count: int) -> list[psutil.Process]:
    """The build's descendants once ``count`` pool workers (children of its fork server) run."""
    deadline = time.monotonic() + 60
    while True:
        assert process.is_running(), "the build ended before it could be killed"
        assert time.monotonic() < deadline, "the build's pool did not start"
        descendants = process.children(recursive=True)
        if sum(1 for child in descendants if child.ppid() != process.pid) >= count:
            return descendants
        time.sleep(0.02)


@pytest.mark.parametrize("number", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_killed_build_leaves_no_process_and_renames_nothing_after(
    slow: tuple[Path, Path], tmp_path: Path, number: signal.Signals
) -> None:
    config, twin = slow
    out = tmp_path / "out"
    process = start_build(config, out, jobs=2, stderr=tmp_path / "stderr.txt")
    descendants = wait_for_workers(psutil.Process(process.pid), 2)
    time.sleep(0.4)  # into the recordings' frames
    os.kill(process.pid, number)
    code = process.wait(timeout=30)
    after_kill = visible_files(out)
    _, alive = psutil.wait_procs(descendants, timeout=5)
    assert not alive, f"left running after the build ended: {[child.cmdline() for child in alive]}"
    time.sleep(1.5)  # a worker that lived on would finish its recording (about 1 s) and rename it now
    assert visible_files(out) == after_kill
    assert not (out / "manifest.json").exists()
    expected = {
        signal.SIGKILL: {-signal.SIGKILL},
        signal.SIGTERM: {128 + signal.SIGTERM},
        signal.SIGINT: {-signal.SIGINT, 130},
    }
    assert code in expected[number], (code, (tmp_path / "stderr.txt").read_text())
    result = build(config, out, jobs=2)
    assert result.ok  # type: ignore[attr-defined]
    assert tree_bytes(out) == tree_bytes(twin)
