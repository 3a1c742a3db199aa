"""Fault injection for build tests: a scene whose worker process dies, a build run as a process.

A scene spec with ``"die_at": N`` ends its worker process abruptly (``os._exit``) at
frame N, as the kernel's OOM killer would; in the test process itself it raises
instead, so a mistake cannot end the test run.
"""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import build_scene

TESTS = Path(__file__).resolve().parent
DIED = 77


class DyingSceneSource(build_scene.SceneSource):
    """A scene source that ends its process at frame ``die_at`` of the spec."""

    def frames(self, recording: str, *, keep_partial: bool = False) -> Any:
        for frame in super().frames(recording, keep_partial=keep_partial):
            if frame.frame == self.spec.get("die_at"):
                if multiprocessing.parent_process() is None:
                    raise RuntimeError("die_at reached in the test process itself (not in a pool worker)")
                os._exit(DIED)
            yield frame


def open_dying_scene(path: Path, *, meta: Path | None = None, **options: Any) -> DyingSceneSource:
    """The opener that honours ``die_at``."""
    return DyingSceneSource(path, meta=meta, **options)


def start_build(config: Path, out: Path, *, jobs: int, stderr: Path) -> subprocess.Popen[bytes]:
    """``build_dataset`` of a scene dataset in a process of its own (to be killed); stderr to a file."""
    script = (
        f"import sys; sys.path.insert(0, {str(TESTS)!r}); import build_scene; "
        "from dustdata.build.pipeline import build_dataset; "
        f"build_dataset({str(config)!r}, {str(out)!r}, jobs={jobs}, opener=build_scene.open_scene)"
    )
    with stderr.open("wb") as errors:
        return subprocess.Popen([sys.executable, "-c", script], stderr=errors)


def visible_files(root: Path) -> dict[str, tuple[int, int, int]]:
    """(inode, size, mtime) of every file in ``root`` but temporary ones and the lock."""
    files = {}
    for path in sorted(root.rglob("*")):
        if path.is_file() and ".tmp-" not in path.name and path.name != ".lock":
            status = path.stat()
            files[path.relative_to(root).as_posix()] = (status.st_ino, status.st_size, status.st_mtime_ns)
    return files
