"""Where a pool build's wall time goes: start-up, each worker's recordings, idle cores, the tail.

``benchmarks/build.py`` says how long ``dustdata build`` takes; this says why a two-job
build is not half a one-job one. Each run is the whole command, cold, in a fresh process,
with a ``sitecustomize`` module on ``PYTHONPATH`` that logs (wall time since the command
started, process) when each recording's task begins and ends in its worker, and how long a
worker spends in the shared reference map's lock (building the map, or waiting for another
worker to build it). From the log:

- start-up: from the command's start to the first recording's start (imports, config, plan,
  the pool's fork server);
- workers: per worker process, the recordings it ran and its busy seconds;
- idle: core-seconds between the first recording's start and the last one's end that no
  worker used, and the part of it spent waiting for a map;
- tail: from the last recording's end to the command's exit (splits, manifest, exports), that
  is until its output closes: a process it leaves running with its stdout (the fork server)
  counts, as it does for a pipe or ``subprocess.run(capture_output=True)``;
- CPU: user + system seconds of every process of the command (this process adopts the fork
  server's workers as a sub-reaper), what the machine's other load does not stretch.

``--against CHECKOUT`` alternates another commit's work tree. Outputs are not compared here
(``benchmarks/build.py`` does that).

Usage: .venv/bin/python benchmarks/timeline.py CONFIG [--jobs 2] [--runs 3] [--against DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from statistics import median

sys.path.insert(0, str(Path(__file__).resolve().parent))
from processes import adopt_orphans, compile_bytecode, run_tree

ROOT = Path(__file__).resolve().parents[1]

#: Written as ``sitecustomize.py``: every process of the build (the command, the fork server, its
#: workers) imports it at start-up; it wraps two functions when their modules are first imported.
PROBE = r"""
import importlib.abc, importlib.util, os, sys, time

_T0 = float(os.environ["TIMELINE_T0"])
_LOG = os.environ["TIMELINE_LOG"]
_WRAP = {"dustdata.build.worker": "build_recording", "dustdata.build.references": "shared_model"}


def _log(event, name, started):
    with open(_LOG, "a") as log:
        log.write(f"{os.getpid()} {event} {name} {started - _T0:.4f} {time.time() - _T0:.4f}\n")


def _wrapped(module, attribute):
    function = getattr(module, attribute)

    def wrapped(*args, **kwargs):
        started = time.time()
        try:
            return function(*args, **kwargs)
        finally:
            name = args[0].recording.name if attribute == "build_recording" else "map"
            _log(attribute, name, started)

    wrapped.__module__, wrapped.__qualname__ = module.__name__, attribute  # pickled by name, as the original
    return wrapped


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in _WRAP:
            return None
        sys.meta_path.remove(self)
        try:
            spec = importlib.util.find_spec(name)
        finally:
            sys.meta_path.insert(0, self)
        execute = spec.loader.exec_module

        def exec_module(module):
            execute(module)
            setattr(module, _WRAP[name], _wrapped(module, _WRAP[name]))

        spec.loader.exec_module = exec_module
        return spec


sys.meta_path.insert(0, _Finder())
"""


@dataclass(frozen=True)
class Span:
    """One logged call: the process, what ran, and its start and end (s since the command started)."""

    pid: int
    kind: str
    name: str
    start: float
    end: float


@dataclass(frozen=True)
class Timeline:
    """One whole build command, read from its log; ``cpu_s``: user + system of all its processes."""

    wall_s: float
    spans: list[Span]
    cpu_s: float

    @property
    def recordings(self) -> list[Span]:
        return [span for span in self.spans if span.kind == "build_recording"]

    def startup_s(self) -> float:
        return min(span.start for span in self.recordings)

    def tail_s(self) -> float:
        return self.wall_s - max(span.end for span in self.recordings)

    def idle_core_s(self, jobs: int) -> float:
        first, last = self.startup_s(), max(span.end for span in self.recordings)
        return jobs * (last - first) - sum(span.end - span.start for span in self.recordings)

    def map_lock_s(self) -> dict[int, float]:
        """Seconds per worker in the shared map's lock (the builder builds, the others wait)."""
        held: dict[int, float] = {}
        for span in self.spans:
            if span.kind == "shared_model":
                held[span.pid] = held.get(span.pid, 0.0) + span.end - span.start
        return held


def run(checkout: Path, config: Path, out: Path, jobs: int, probe: Path) -> Timeline:
    """One cold ``dustdata build`` of ``config`` from ``checkout``, its calls logged."""
    shutil.rmtree(out, ignore_errors=True)
    log = probe / "log.txt"
    log.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": f"{probe}:{checkout}", "TIMELINE_LOG": str(log), "TIMELINE_T0": f"{time.time()}"}
    finished = run_tree(
        # -P: dustdata from PYTHONPATH (the checkout), never from the working directory, which -m puts first
        [sys.executable, "-P", "-m", "dustdata", "build", str(config), "--out", str(out), "--jobs", str(jobs)],
        env=env,
    )
    spans = []
    for line in log.read_text().splitlines():
        pid, kind, name, start, end = line.split()
        spans.append(Span(int(pid), kind, name, float(start), float(end)))
    return Timeline(finished.wall_s, spans, finished.cpu_s)


def describe(label: str, timeline: Timeline, jobs: int) -> str:
    """One run in a few lines: start-up, each worker's recordings, idle core-seconds, tail."""
    head = (
        f"{label}: {timeline.wall_s:.2f} s wall, {timeline.cpu_s:.2f} CPU s; start-up {timeline.startup_s():.2f} s, "
        f"idle {timeline.idle_core_s(jobs):.2f} core-s while recordings ran, tail {timeline.tail_s():.2f} s"
    )
    lines = [head]
    workers: dict[int, list[Span]] = {}
    for span in sorted(timeline.recordings, key=lambda span: span.start):
        workers.setdefault(span.pid, []).append(span)
    locks = timeline.map_lock_s()
    for number, (pid, spans) in enumerate(workers.items(), start=1):
        busy = sum(span.end - span.start for span in spans)
        names = ", ".join(f"{span.name} {span.start:.2f}-{span.end:.2f}" for span in spans)
        lines.append(f"  worker {number}: busy {busy:.2f} s, in the map's lock {locks.get(pid, 0.0):.2f} s: {names}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("config", type=Path, help="a dataset.toml (e.g. an uchile-mini simulation's)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3, help="alternated whole-command runs per checkout")
    parser.add_argument("--against", type=Path, help="another commit's work tree, alternated with this one")
    args = parser.parse_args()
    adopt_orphans()  # the fork server's workers: their CPU time counts
    if not args.config.is_file():
        parser.error(f"{args.config}: no such config")
    checkouts = {"this": ROOT} | ({"against": args.against.resolve()} if args.against else {})
    for checkout in checkouts.values():
        if not (checkout / "dustdata" / "__init__.py").is_file():
            parser.error(f"{checkout}: not a dustdata checkout (no dustdata/__init__.py)")
        compile_bytecode(checkout)
    with tempfile.TemporaryDirectory(prefix="dustdata-timeline-") as folder:
        probe = Path(folder) / "probe"
        probe.mkdir()
        (probe / "sitecustomize.py").write_text(PROBE)
        results: dict[str, list[Timeline]] = {name: [] for name in checkouts}
        for _ in range(args.runs):
            for name, checkout in checkouts.items():
                results[name].append(run(checkout, args.config.resolve(), Path(folder) / "out", args.jobs, probe))
    for name, timelines in results.items():
        fastest = min(timelines, key=lambda timeline: timeline.wall_s)
        print(
            describe(f"{name} ({checkouts[name]}), --jobs {args.jobs}, fastest of {len(timelines)}", fastest, args.jobs)
        )
        for what, values in (
            ("wall", [timeline.wall_s for timeline in timelines]),
            ("CPU s (every process)", [timeline.cpu_s for timeline in timelines]),
            ("start-up", [timeline.startup_s() for timeline in timelines]),
            ("idle core-s", [timeline.idle_core_s(args.jobs) for timeline in timelines]),
            ("tail", [timeline.tail_s() for timeline in timelines]),
        ):
            print(f"  {what}: best {min(values):.2f}, median {median(values):.2f}")


if __name__ == "__main__":
    main()
