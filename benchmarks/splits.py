"""What splitting a finished build costs: ``compute_splits`` in process and ``dustdata split`` whole.

1. Scratch copies of BUILD (its small files copied, ``points/`` linked): nothing is written into BUILD.
2. In process (warm: one untimed call first): this checkout's ``compute_splits`` and, with
   ``--against CHECKOUT``, that checkout's split modules (``split_search``, ``split_frames``,
   ``splits``, loaded by path as ``against_*``), alternated repeat by repeat, with the dust
   per frame counted in the point files (no cache: the end of a build that rebuilt every
   recording) and taken from the cache (a split again). Thread CPU, process CPU (pyarrow
   decodes the point files on threads of its own) and wall, best / median; and the digest of
   what each would write (``splits.json`` and the lists).
3. The end of a build, cold: ``split_build`` (what ``dustdata build`` runs after the last
   recording) in a fresh process per run that has imported ``dustdata.build.pipeline`` (as the
   build process has), into a scratch copy without ``splits/`` (so the dust is counted), each
   checkout on ``PYTHONPATH``, alternated: thread CPU, process CPU and wall, best / median.
4. The whole command, cold, a fresh process each: ``python -P -m dustdata split SCRATCH``
   (``--config CONFIG`` when given) with each checkout on ``PYTHONPATH``, alternated, each into
   its own scratch copy: wall and CPU (user + sys), best / median, and the digest of each
   copy's ``splits/``.

Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/splits.py BUILD [--config CONFIG] [--against CHECKOUT] [--repeats 7]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from replay_timing import foreign

if TYPE_CHECKING:
    from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
#: The modules loaded from ``--against``, in import order (each imports only earlier ones of them).
SPLIT_MODULES = ("split_search", "split_frames", "splits")
#: What a scratch copy copies of a build (``points/`` is linked, ``splits/`` left out).
BUILD_FILES = (".dustdata", "frames.parquet", "manifest.json")
#: The end of a build in a fresh process: argv BUILD CONFIG-or-"" PLAN-BUILD; prints its times as JSON.
END_OF_BUILD = r"""
import json, sys, time
from pathlib import Path
import dustdata.build.pipeline  # what the build process has imported when it splits
from dustdata.dataset.config import load_config
from dustdata.dataset.splits import SplitPlan, split_build
build, config, planned = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
plan = SplitPlan.from_config(load_config(Path(config))) if config else SplitPlan.from_splits_file(planned)
thread, process, wall = time.thread_time(), time.process_time(), time.perf_counter()
split_build(build, plan)
times = {"thread": time.thread_time() - thread, "process": time.process_time() - process}
print(json.dumps({**times, "wall": time.perf_counter() - wall}))
"""


def arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("build", type=Path, help="a finished dustdata build (read only)")
    parser.add_argument("--config", type=Path, help="the split targets and [splits] (default: BUILD's splits.json)")
    parser.add_argument("--against", type=Path, help="another checkout, alternated with this one")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    if not (args.build / "frames.parquet").is_file() or not (args.build / ".state").is_dir():
        parser.error(f"{args.build}: not a finished dustdata build (no frames.parquet or .state/)")
    if args.config is None and not (args.build / "splits" / "splits.json").is_file():
        parser.error(f"{args.build}: no splits/splits.json to take the plan from; give --config")
    if args.against is not None and not (args.against / "dustdata" / "dataset" / "split_search.py").is_file():
        parser.error(f"{args.against}: not a dustdata checkout (no dustdata/dataset/split_search.py)")
    return args


def scratch_copy(build: Path, folder: Path) -> Path:
    """A build folder ``dustdata split`` can write into, no ``splits/``: small files copied, ``points/`` linked."""
    folder.mkdir()
    for name in BUILD_FILES:
        shutil.copy2(build / name, folder / name)
    shutil.copytree(build / ".state", folder / ".state")
    (folder / "points").symlink_to((build / "points").resolve())
    return folder


def plan_of(splits: ModuleType, build: Path, config: Path | None) -> Any:
    """The split plan: from ``config``, else from ``build``'s ``splits.json``."""
    from dustdata.dataset.config import load_config  # noqa: PLC0415

    return splits.SplitPlan.from_config(load_config(config)) if config else splits.SplitPlan.from_splits_file(build)


def digest(splits: ModuleType, result: Any) -> str:
    """sha256 of what ``write_splits`` would write: the manifest and every list."""
    hashed = hashlib.sha256(json.dumps(splits.splits_document(result), sort_keys=True).encode())
    for subset in result.subsets:
        for split in range(3):
            hashed.update(splits.split_lines(result, subset, split).encode())
    return hashed.hexdigest()[:16]


def in_process(runs: dict[str, ModuleType], builds: dict[str, Path], args: argparse.Namespace) -> None:
    """``compute_splits`` of each checkout, alternated, on each build (dust counted, dust cached)."""
    for case, build in builds.items():
        plans = {name: plan_of(module, args.build, args.config) for name, module in runs.items()}
        times: dict[str, dict[str, list[float]]] = {name: {"thread": [], "process": [], "wall": []} for name in runs}
        digests: dict[str, set[str]] = {name: set() for name in runs}
        for name, module in runs.items():
            module.compute_splits(build, plans[name])  # warm: first calls, numpy's lazy imports
        for repeat in range(args.repeats):
            for name in list(runs) if repeat % 2 == 0 else list(reversed(runs)):
                thread, process, wall = time.thread_time(), time.process_time(), time.perf_counter()
                result = runs[name].compute_splits(build, plans[name])
                times[name]["thread"].append(time.thread_time() - thread)
                times[name]["process"].append(time.process_time() - process)
                times[name]["wall"].append(time.perf_counter() - wall)
                digests[name].add(digest(runs[name], result))
        print(f"\ncompute_splits in process, warm, {case}; s, best / median of {args.repeats}")
        print_rows(times, digests)


def end_of_build(checkouts: dict[str, Path], args: argparse.Namespace, scratch: Path) -> None:
    """``split_build`` in a fresh process per run, as the build process runs it, dust counted."""
    times: dict[str, dict[str, list[float]]] = {name: {"thread": [], "process": [], "wall": []} for name in checkouts}
    digests: dict[str, set[str]] = {name: set() for name in checkouts}
    folders = {name: scratch_copy(args.build, scratch / f"end-{name}") for name in checkouts}
    for repeat in range(args.repeats):
        for name in list(checkouts) if repeat % 2 == 0 else list(reversed(checkouts)):
            shutil.rmtree(folders[name] / "splits", ignore_errors=True)
            for measure, value in fresh_split_build(checkouts[name], folders[name], args).items():
                times[name][measure].append(value)
            digests[name].add(folder_digest(folders[name] / "splits"))
    heading = "split_build at the end of a build, cold (a fresh process each, dust counted)"
    print(f"\n{heading}; s, best / median of {args.repeats}")
    print_rows(times, digests)


def fresh_split_build(checkout: Path, folder: Path, args: argparse.Namespace) -> dict[str, float]:
    """The times :data:`END_OF_BUILD` prints for ``folder`` with ``checkout`` imported; fails loudly."""
    argv = [sys.executable, "-P", "-c", END_OF_BUILD, str(folder), str(args.config or ""), str(args.build)]
    environment = {**os.environ, "PYTHONPATH": str(checkout)}
    completed = subprocess.run(argv, capture_output=True, text=True, check=False, env=environment)
    if completed.returncode != 0:
        raise SystemExit(f"split_build of {checkout} failed ({completed.returncode}):\n{completed.stderr}")
    times: dict[str, float] = json.loads(completed.stdout.splitlines()[-1])
    return times


def whole_command(checkouts: dict[str, Path], args: argparse.Namespace, scratch: Path) -> None:
    """``dustdata split`` in a fresh process per run, each checkout into its own copy, alternated."""
    folders = {name: scratch_copy(args.build, scratch / f"command-{name}") for name in checkouts}
    times: dict[str, dict[str, list[float]]] = {name: {"cpu": [], "wall": []} for name in checkouts}
    digests: dict[str, set[str]] = {name: set() for name in checkouts}
    for name, checkout in checkouts.items():
        command(checkout, folders[name], args.config)  # lists and dust cache in place: later runs rewrite nothing
    for repeat in range(args.repeats):
        for name in list(checkouts) if repeat % 2 == 0 else list(reversed(checkouts)):
            wall, cpu = command(checkouts[name], folders[name], args.config)
            times[name]["cpu"].append(cpu)
            times[name]["wall"].append(wall)
            digests[name].add(folder_digest(folders[name] / "splits"))
    print(f"\ndustdata split BUILD, whole command, cold (a fresh process each); s, best / median of {args.repeats}")
    print_rows(times, digests)


def command(checkout: Path, build: Path, config: Path | None) -> tuple[float, float]:
    """Wall and CPU (user + sys) of one ``dustdata split`` with ``checkout`` imported; fails loudly."""
    argv = [sys.executable, "-P", "-m", "dustdata", "split", str(build)]
    argv += ["--config", str(config)] if config else []
    environment = {**os.environ, "PYTHONPATH": str(checkout)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    completed = subprocess.run(argv, capture_output=True, text=True, check=False, env=environment)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if completed.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({completed.returncode}):\n{completed.stderr}")
    return wall, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def folder_digest(folder: Path) -> str:
    """sha256 over every file's relative path and bytes, in path order."""
    hashed = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            hashed.update(str(path.relative_to(folder)).encode() + b"\0" + path.read_bytes())
    return hashed.hexdigest()[:16]


def print_rows(times: dict[str, dict[str, list[float]]], digests: dict[str, set[str]]) -> None:
    """One line per checkout: each measure's best / median, then its digests."""
    for name, measures in times.items():
        cells = "  ".join(
            f"{measure} {min(values):.3f} / {statistics.median(values):.3f}" for measure, values in measures.items()
        )
        found = " / ".join(sorted(digests[name]))
        print(f"  {name:8s} {cells}   sha256 {found}{' (differs between repeats!)' if len(digests[name]) > 1 else ''}")


def main() -> None:
    args = arguments()
    from dustdata.errors import DustdataError  # noqa: PLC0415

    try:
        run(args)
    except DustdataError as error:  # a bad config or build: one line, not a traceback
        raise SystemExit(str(error)) from None


def run(args: argparse.Namespace) -> None:
    """Every measurement, on scratch copies of ``args.build`` removed afterwards."""
    import dustdata.dataset.splits as ours  # noqa: PLC0415

    runs = {"this": ours}
    checkouts = {"this": ROOT}
    if args.against is not None:
        runs["against"] = foreign(args.against, SPLIT_MODULES, package="dustdata.dataset")["splits"]
        checkouts["against"] = args.against.resolve()
    with tempfile.TemporaryDirectory(prefix="dustdata-splits-bench-") as folder:
        scratch = Path(folder)
        cached = scratch_copy(args.build, scratch / "cached")
        ours.write_splits(cached, ours.compute_splits(cached, plan_of(ours, args.build, args.config)))
        builds = {"dust counted (no cache)": scratch_copy(args.build, scratch / "counted"), "dust cached": cached}
        in_process(runs, builds, args)
        end_of_build(checkouts, args, scratch)
        whole_command(checkouts, args, scratch)


if __name__ == "__main__":
    main()
