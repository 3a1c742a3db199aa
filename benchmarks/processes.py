"""Whole-process timing for the benchmarks: wall time and peak RSS of one command, as a user meets it.

A command is timed from before its interpreter starts to after it exits, so
imports, compiled-kernel loading and writing all count. Its peak RSS comes
from the kernel (``wait4``), not from sampling.
"""

from __future__ import annotations

import compileall
import ctypes
import os
import subprocess
import tempfile
import time
from contextlib import suppress
from dataclasses import dataclass
from statistics import median
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence
    from pathlib import Path


@dataclass(frozen=True)
class ProcessRun:
    """One finished command: wall seconds, peak RSS of the process itself (MiB), its stdout.

    ``cpu_s`` (user + system, with the children it waited for) shows what a loaded machine's
    wall time hides.
    """

    wall_s: float
    peak_rss_mib: float
    stdout: str
    cpu_s: float


def run_process(argv: Sequence[str], *, env: dict[str, str] | None = None) -> ProcessRun:
    """Run ``argv`` to completion (fail loudly with its stderr); its peak RSS comes from ``wait4``."""
    with tempfile.TemporaryFile("w+") as errors:  # a file, not a pipe: a chatty stderr cannot block the child
        started = time.perf_counter()
        child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=errors, text=True, env=env)
        assert child.stdout is not None
        stdout = child.stdout.read()
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - started
        child.returncode = os.waitstatus_to_exitcode(status)
        child.stdout.close()
        if child.returncode != 0:
            errors.seek(0)
            message = f"{' '.join(argv[:4])} ... failed ({child.returncode}):\n{errors.read()[-2000:]}"
            raise SystemExit(message)
    return ProcessRun(wall, usage.ru_maxrss / 1024, stdout, usage.ru_utime + usage.ru_stime)


#: ``prctl`` option: orphaned descendants are re-parented to this process (Linux).
PR_SET_CHILD_SUBREAPER = 36


def adopt_orphans() -> None:
    """Make this process the reaper of its orphaned descendants (Linux), so their CPU time is counted.

    The local executor's workers are children of multiprocessing's fork server, which the
    build never waits for: without this, ``wait4`` would report the build process alone.
    """
    with suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)


def run_tree(argv: list[str], env: dict[str, str] | None = None) -> ProcessRun:
    """:func:`run_process` plus the CPU time of descendants left running when it exited (the fork server)."""
    run = run_process(argv, env=env)
    cpu = run.cpu_s
    while True:
        try:
            _, _, usage = os.wait4(-1, 0)
        except ChildProcessError:
            break
        cpu += usage.ru_utime + usage.ru_stime
    return ProcessRun(run.wall_s, run.peak_rss_mib, run.stdout, cpu)


def compile_bytecode(checkout: Path) -> None:
    """Write ``checkout``'s bytecode, as ``pip install`` does, so no timed command compiles dustdata.

    A command run with ``PYTHONDONTWRITEBYTECODE`` (set on some machines, this one included)
    otherwise compiles every module it imports from source, each run; the installed
    packages it is compared with have theirs.
    """
    if not compileall.compile_dir(checkout / "dustdata", quiet=1):
        raise SystemExit(f"{checkout}: dustdata does not compile")
    print(f"bytecode of {checkout}/dustdata written (as pip install does)")


def alternate(commands: dict[str, Callable[[], ProcessRun]], runs: int) -> dict[str, list[ProcessRun]]:
    """Run each command ``runs`` times, alternating, so that the machine's drifts hit them all alike."""
    results: dict[str, list[ProcessRun]] = {name: [] for name in commands}
    for _ in range(runs):
        for name, command in commands.items():
            results[name].append(command())
    return results


def best(runs: Sequence[ProcessRun]) -> float:
    """The fastest wall time of ``runs`` (the machine is shared: the others include someone else's work)."""
    return min(run.wall_s for run in runs)


def least_cpu(runs: Sequence[ProcessRun]) -> float:
    """The smallest CPU time of ``runs``."""
    return min(run.cpu_s for run in runs)


def middle(runs: Sequence[ProcessRun]) -> float:
    """The median wall time of ``runs``."""
    return median(run.wall_s for run in runs)
