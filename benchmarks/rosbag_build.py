"""CPU of the ROS bag reading of a build of CONFIG, in fresh processes, next to another checkout: run as a script.

A build opens each bag recording's source and its reference's (a reference shared by
several recordings is opened once per recording), reads every data source's frames
and a shared reference's frames once (its map is then reused). This does the same,
in that order, with ``BagSource`` alone (no labeling, no writing), in a fresh
process per run with ``PYTHONPATH`` set to this checkout or to ``--against``'s,
the two alternating run by run so that both meet the same load. Per run it prints
the process CPU (user + sys) of the opens ("open sources") and of reading the
frames ("decode"), the wall time of both, and a SHA-256 of every frame's points and
pose (equal digests, the same frames). Best and median of ``--repeats``. The page
cache is warm (one untimed run first); imports are not counted.

Usage: python benchmarks/rosbag_build.py CONFIG [--repeats N] [--against CHECKOUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

#: Recording keys that are BagSource options.
TOPIC_KEYS = ("points_topic", "second_return_topic", "odometry_topic", "time_source", "deskew", "strict")

CHILD = """
import hashlib, json, resource, sys, time
from pathlib import Path
from dustdata.sources.rosbag.source import BagSource

plan = json.loads(sys.argv[1])
digest = hashlib.sha256()
opened, to_read = [], []
cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
for path, options, read in plan:
    source = BagSource(Path(path), **options)
    if read:
        to_read.append(source)
cpu1, wall1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
frames = 0
for source in to_read:
    for frame in source.frames("r"):
        frames += 1
        for name in sorted(frame.points):
            digest.update(name.encode())
            digest.update(frame.points[name].tobytes())
        digest.update(frame.pose.tobytes())
cpu2, wall2 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
cpu = lambda a, b: (b.ru_utime - a.ru_utime) + (b.ru_stime - a.ru_stime)
print(json.dumps({"open_cpu": cpu(cpu0, cpu1), "decode_cpu": cpu(cpu1, cpu2), "wall": wall2 - wall0,
                  "frames": frames, "sha256": digest.hexdigest()}))
"""


def bag_plan(config: Path) -> list[tuple[str, dict[str, Any], bool]]:
    """(path, options, frames read) of every bag source a build of ``config`` opens, in the build's order."""
    dataset = tomllib.loads(config.read_text(encoding="utf-8"))
    root = config.parent
    plan: list[tuple[str, dict[str, Any], bool]] = []
    read_references: set[str] = set()
    for recording in dataset.get("recordings", []):
        path = root / recording["path"]
        if not (path.is_dir() or path.suffix in {".bag", ".mcap", ".db3"}):
            continue
        options = {key: recording[key] for key in TOPIC_KEYS if key in recording}
        plan.append((str(path), options, True))
        reference = recording.get("reference", {})
        if "path" in reference:
            reference_path = str(root / reference["path"])
            plan.append((reference_path, options, reference_path not in read_references))
            read_references.add(reference_path)
    return plan


def run(checkout: Path, plan: list[tuple[str, dict[str, Any], bool]]) -> dict[str, Any]:
    """One fresh process reading ``plan`` with ``checkout``'s dustdata."""
    environment = {**os.environ, "PYTHONPATH": str(checkout)}
    command = [sys.executable, "-P", "-c", CHILD, json.dumps(plan)]
    done = subprocess.run(command, env=environment, capture_output=True, text=True, check=True)
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    """Alternate fresh-process runs of this checkout and ``--against``, print best and median."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", type=Path)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--against", type=Path, default=None)
    args = parser.parse_args()
    plan = bag_plan(args.config.resolve())
    if not plan:
        sys.exit(f"{args.config}: no bag recordings")
    checkouts = {"this": Path(__file__).resolve().parents[1]}
    if args.against is not None:
        checkouts["against"] = args.against.resolve()
    run(checkouts["this"], plan)  # page cache
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in checkouts}
    for _ in range(args.repeats):
        for name, checkout in checkouts.items():
            results[name].append(run(checkout, plan))
    print(f"{len(plan)} bag opens, {results['this'][0]['frames']} frames; CPU s (user+sys), fresh process each")
    for name, runs in results.items():
        line = [f"{name:8s} {checkouts[name]}"]
        for key in ("open_cpu", "decode_cpu", "wall"):
            values = [item[key] for item in runs]
            line.append(f"{key} best {min(values):.3f} median {statistics.median(values):.3f}")
        line.append(f"sha256 {runs[0]['sha256'][:16]}")
        print("  ".join(line))


if __name__ == "__main__":
    main()
