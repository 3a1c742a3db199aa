"""What ``dustdata evaluate`` costs: the filters per frame, and the whole command.

1. A dataset: the simulator's ``uchile-mini`` preset (``--scale``) built into a temporary
   folder, with split lists written by hand (every frame's index mod 10: 0 val, 1 test), or an
   existing build (``--out``; ``--config`` for the truth; its own split lists, if any, for ``--grid``).
2. LIDROR on a 40,000-point frame (the first 40,000 points of the build's largest frame, so
   the density is a real sweep's): k-d tree, query and decision, median of ``--repeat`` runs;
   and the paper's whole 54-candidate grid on the same frame (one shared query); the temporal
   features (``steps/temporal.py``, k = 3) of that frame, what ``temporal = true`` adds to a build.
3. Every method with its default parameters on frames spread over the build: ms per frame.
4. ``dustdata evaluate`` as a whole command, a fresh process with the store's pages dropped from
   the page cache (cold): LIDROR against the labels, the pre-labels against the truth, and the
   LIDROR grid when there are split lists.

Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/evaluate.py [--scale 0.25] [--repeat 7] [--config CONFIG --out BUILD]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dustdata.frame import Frame

ROOT = Path(__file__).resolve().parents[1]
TARGET_POINTS = 40_000


def run(argv: list[str]) -> tuple[float, float]:
    """Wall and CPU time of one fresh ``dustdata`` process (CPU time says more on a loaded machine); fails loudly."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    completed = subprocess.run(
        [sys.executable, "-m", "dustdata", *argv], capture_output=True, text=True, check=False, cwd=ROOT
    )
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if completed.returncode != 0:
        raise SystemExit(f"dustdata {' '.join(argv)} failed ({completed.returncode}):\n{completed.stderr}")
    return wall, (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)


def write_splits(out: Path) -> None:
    """Split lists by hand, as ``dustdata split`` would write them: index mod 10, 0 val, 1 test."""
    from dustdata.dataset.store import read_frames  # noqa: PLC0415
    from dustdata.evaluate.frames import read_build  # noqa: PLC0415

    contents = read_build(out)
    subset_of = {recording.name: recording.subset for recording in contents.recordings}
    lists: dict[str, dict[str, list[str]]] = {
        subset: {"train": [], "val": [], "test": []} for subset in contents.subsets
    }
    for row in read_frames(out).select(["recording", "frame", "attrs"]).to_pylist():
        index = int(json.loads(row["attrs"]).get("source_frame", row["frame"]))
        split = {0: "val", 1: "test"}.get(index % 10, "train")
        lists[subset_of[row["recording"]]][split].append(f"{row['recording']}/{index}")
    for subset, splits in lists.items():
        for split, lines in splits.items():
            path = out / "splits" / subset / f"{split}.txt"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("".join(f"{line}\n" for line in lines), encoding="utf-8")


def prepare(args: argparse.Namespace, tmp: Path) -> tuple[Path | None, Path]:
    if args.out is not None:
        return args.config, args.out
    started = time.perf_counter()
    sim = tmp / "sim"
    run(["simulate", str(sim), "--preset", "uchile-mini", "--scale", str(args.scale)])
    out = tmp / "built"
    run(["build", str(sim / "dataset.toml"), "--out", str(out)])
    write_splits(out)
    print(f"simulated uchile-mini --scale {args.scale} and built it in {time.perf_counter() - started:.1f} s")
    return sim / "dataset.toml", out


def sample_frames(out: Path, per_recording: int) -> list[Frame]:
    """Up to ``per_recording`` frames of every recording, spread over it."""
    from dustdata.dataset.store import iter_frames  # noqa: PLC0415
    from dustdata.evaluate.frames import read_build  # noqa: PLC0415

    frames = []
    for recording in read_build(out).recordings:
        every = list(iter_frames(out, recording.name))
        step = max(1, len(every) // per_recording)
        frames += every[::step][:per_recording]
    return frames


def median_ms(action: object, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        action()  # type: ignore[operator]
        times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times)


def frame_figures(frames: list[Frame], repeat: int) -> None:
    from dustdata.evaluate.filters import METHODS, Lidror, PointCloud, reserve_for  # noqa: PLC0415
    from dustdata.evaluate.grid import candidates  # noqa: PLC0415
    from dustdata.steps.temporal import TemporalParams, temporal_columns  # noqa: PLC0415

    largest = max(frames, key=lambda frame: frame.n_points)
    frame = largest.select(np.arange(min(TARGET_POINTS, largest.n_points)))
    lidror = median_ms(lambda: Lidror().dust(PointCloud(frame)), repeat)
    print(
        f"LIDROR (paper's parameters) on {frame.n_points:,} points ({largest.recording} frame {largest.frame}, "
        f"{largest.n_points:,} points): {lidror:.1f} ms (target < 50 ms)"
    )
    grid = candidates("lidror", {})

    def whole_grid() -> None:
        cloud = PointCloud(frame)
        reserve_for(cloud, grid)
        for candidate in grid:
            candidate.dust(cloud)

    grid_ms = median_ms(whole_grid, repeat)
    print(f"LIDROR's {len(grid)}-candidate grid on the same frame, one shared query: {grid_ms:.1f} ms")
    others = [item for item in frames if item.recording == largest.recording and item is not largest]
    if others:
        other = min(others, key=lambda item: abs(item.frame - largest.frame))
        previous = other.select(np.arange(min(TARGET_POINTS, other.n_points)))
        temporal = median_ms(lambda: temporal_columns(frame, previous, TemporalParams()), repeat)
        print(f"temporal features (k = 3) of the same frame against another of its recording: {temporal:.1f} ms")
    points = sum(item.n_points for item in frames) / len(frames)
    figures = []
    for name, method in METHODS.items():
        started = time.perf_counter()
        for item in frames:
            method().dust(PointCloud(item))
        figures.append(f"{name} {(time.perf_counter() - started) * 1e3 / len(frames):.1f}")
    print(f"ms per frame over {len(frames)} frames (mean {points:,.0f} points): " + ", ".join(figures))


def drop_cache(out: Path) -> None:
    """Drop the store's pages from the page cache (clean pages only; nothing else is touched)."""
    for path in out.rglob("*.parquet"):
        descriptor = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(descriptor, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(descriptor)


def command_figures(config: Path | None, out: Path, points: int, frames: int) -> None:
    commands = {"lidror": ["--method", "lidror"]}
    if config is not None:
        commands["prelabel vs truth"] = ["--method", "prelabel", "--against", "truth", "--config", str(config)]
    if (out / "splits").is_dir():
        commands["lidror --grid"] = ["--method", "lidror", "--grid"]
    for name, options in commands.items():
        drop_cache(out)
        wall, cpu = run(["evaluate", str(out), *options])
        scored = (
            "val + test frames" if "--grid" in options else f"{frames:,} frames, {points / wall / 1e6:.2f} M points/s"
        )
        print(f"dustdata evaluate {name}: {wall:.1f} s cold, {cpu:.1f} s CPU ({scored})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=0.25, help="share of each uchile-mini recording to simulate")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--per-recording", type=int, default=4, help="frames per recording for the ms/frame figures")
    parser.add_argument("--config", type=Path, help="the dataset.toml of --out (for the truth)")
    parser.add_argument("--out", type=Path, help="an existing build (default: simulate and build one)")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    with tempfile.TemporaryDirectory(prefix="dustdata-bench-evaluate-") as tmp_text:
        config, out = prepare(args, Path(tmp_text))
        from dustdata.dataset.store import read_frames  # noqa: PLC0415

        table = read_frames(out)
        points = sum(table.column("n_points").to_pylist())
        print(f"build: {table.num_rows:,} frames, {points:,} points")
        frame_figures(sample_frames(out, args.per_recording), args.repeat)
        command_figures(config, out, points, table.num_rows)


if __name__ == "__main__":
    main()
