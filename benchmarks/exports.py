"""What the training Parquet export costs, and how fast a loader gets one point cloud back.

1. A build: the simulator's ``uchile-mini`` preset at ``--scale``, built with
   ``granularity = "segment"`` (so that every split has point clouds), or ``--build BUILD``.
2. ``write_parquet`` in this process into a new folder, one thread and the default, median of
   ``--repeat``: points/s and MB/s written; then the cold whole command
   (``dustdata export parquet`` in a fresh process, a new folder: imports, reading the store,
   writing) and a no-op re-export (nothing changed, nothing written).
3. Random access to one point cloud (x, y, z, intensity, label as numpy arrays), median over
   random frames: our per-cloud rows (one row group each); the same points one row per point
   with a row group per point cloud (read by row group, given the frame's index); one row per
   point in the store's 1 M-point row groups (filtered on ``frame``).
4. With ``$DATASETS_PYTHON`` (``.ci/datasets-venv.sh``): ``datasets.load_dataset`` of our
   export, and a random sample in numpy format: ``ds[i]`` of per-cloud rows next to the slice
   ``ds[start:stop]`` of a per-point copy (which needs an offsets index of its own).

Prints figures; asserts nothing.

Usage: .venv/bin/python benchmarks/exports.py [--scale 0.25] [--repeat 3] [--build BUILD]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = ["x", "y", "z", "intensity", "label"]
SAMPLES = 60

DATASETS_SCRIPT = r"""
import json, sys, time
import numpy as np
import datasets
datasets.disable_progress_bars()
cloud_dir, point_dir, cache, samples = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
started = time.perf_counter()
clouds = datasets.load_dataset("parquet", data_dir=cloud_dir, cache_dir=cache)["train"].with_format("numpy")
loaded = time.perf_counter() - started
points = datasets.load_dataset("parquet", data_files=point_dir + "/*.parquet", cache_dir=cache)["train"]
points = points.with_format("numpy")
offsets = np.load(point_dir + "/offsets.npy")
rng = np.random.default_rng(0)
picks = rng.integers(0, len(clouds), samples)
columns = ["x", "y", "z", "intensity", "label"]
def timed(get):
    times = []
    for index in picks.tolist():
        started = time.perf_counter()
        row = get(index)
        arrays = [np.asarray(row[name]) for name in columns]
        times.append(time.perf_counter() - started)
        assert len(arrays[0]) > 0
    return float(np.median(times))
print(json.dumps({
    "load_s": loaded,
    "rows": len(clouds),
    "cloud_ms": 1e3 * timed(lambda index: clouds[index]),
    "point_slice_ms": 1e3 * timed(lambda index: points[int(offsets[index]) : int(offsets[index + 1])]),
}))
"""


def run(argv: list[str]) -> tuple[float, str]:
    started = time.perf_counter()
    completed = subprocess.run(argv, capture_output=True, text=True, check=False, cwd=ROOT)
    if completed.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({completed.returncode}):\n{completed.stdout}{completed.stderr}")
    return time.perf_counter() - started, completed.stdout


def dustdata(*argv: str) -> list[str]:
    return [sys.executable, "-m", "dustdata", *argv]


def prepare(args: argparse.Namespace, tmp: Path) -> Path:
    if args.build is not None:
        return args.build
    sim = tmp / "sim"
    run(dustdata("simulate", str(sim), "--preset", "uchile-mini", "--scale", str(args.scale)))
    config = sim / "dataset.toml"
    config.write_text(config.read_text() + '\n[splits]\ngranularity = "segment"\nsegment_s = 1.0\nguard_s = 0.2\n')
    out = tmp / "built"
    wall, _ = run(dustdata("build", str(config), "--out", str(out)))
    print(f"simulated uchile-mini --scale {args.scale} and built it in {wall:.1f} s (build)")
    return out


def folder_bytes(folder: Path) -> int:
    return sum(path.stat().st_size for path in folder.rglob("*.parquet"))


def in_process(build: Path, tmp: Path, repeat: int) -> None:
    from dustdata.views.parquet import write_parquet  # noqa: PLC0415

    for threads in (1, None):
        walls = []
        for turn in range(repeat):
            out = tmp / f"export-{threads}-{turn}"
            started = time.perf_counter()
            summary = write_parquet(build, out, threads=threads)
            walls.append(time.perf_counter() - started)
        wall = statistics.median(walls)
        size = folder_bytes(out)
        label = "1 thread" if threads == 1 else "default threads"
        print(
            f"write_parquet in process, {label:15}: {summary.points:,} points in {wall:.2f} s = "
            f"{summary.points / wall / 1e6:.2f} M points/s, {size / wall / 1e6:.0f} MB/s written "
            f"({size / 1e6:.0f} MB, {size / summary.points:.1f} B/point; median of {repeat})"
        )
    started = time.perf_counter()
    again = write_parquet(build, out)
    print(f"no-op re-export: {time.perf_counter() - started:.3f} s ({again.written} files written)")


def cold_command(build: Path, tmp: Path) -> None:
    out = tmp / "export-cold"
    wall, stdout = run(dustdata("export", "parquet", str(build), "--out", str(out)))
    match = re.search(r"([0-9,]+) points$", stdout.strip())
    if match is None:
        raise SystemExit(f"unexpected export output:\n{stdout}")
    points = int(match.group(1).replace(",", ""))
    size = folder_bytes(out)
    print(
        f"dustdata export parquet, cold whole command: {wall:.2f} s = {points / wall / 1e6:.2f} M points/s, "
        f"{size / wall / 1e6:.0f} MB/s"
    )


def per_point_copies(export: Path, tmp: Path) -> tuple[Path, Path, list[int]]:
    """The train split one row per point: row group per point cloud, and in 1 M-point row groups."""
    tables = [pq.read_table(path) for path in sorted((export / "data").glob("train-*.parquet"))]
    clouds = pa.concat_tables(tables)
    counts = clouds.column("n_points").to_numpy()
    frames = np.repeat(np.arange(clouds.num_rows, dtype=np.uint32), counts)
    flat = {name: pc.list_flatten(clouds.column(name)) for name in COLUMNS}
    table = pa.table({"sample": frames, **flat})
    grouped = tmp / "per-point-grouped"
    grouped.mkdir()
    with pq.ParquetWriter(grouped / "train.parquet", table.schema, compression="zstd", compression_level=1) as writer:
        start = 0
        for count in counts.tolist():
            writer.write_table(table.slice(start, count))
            start += count
    np.save(grouped / "offsets.npy", np.concatenate([[0], np.cumsum(counts)]))
    big = tmp / "per-point-big.parquet"
    pq.write_table(table, big, compression="zstd", compression_level=1, row_group_size=1 << 20)
    return grouped, big, counts.tolist()


def random_access(export: Path, tmp: Path) -> Path:
    grouped, big, counts = per_point_copies(export, tmp)
    files = sorted((export / "data").glob("train-*.parquet"))
    where = [(path, group) for path in files for group in range(pq.ParquetFile(path).num_row_groups)]
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(where), SAMPLES).tolist()
    opened = {path: pq.ParquetFile(path) for path in files}
    grouped_file = pq.ParquetFile(grouped / "train.parquet")

    def per_cloud(index: int) -> list[np.ndarray]:
        path, group = where[index]
        row = opened[path].read_row_group(group, columns=COLUMNS)
        return [pc.list_flatten(row.column(name)).to_numpy() for name in COLUMNS]

    def per_point_grouped(index: int) -> list[np.ndarray]:
        rows = grouped_file.read_row_group(index, columns=COLUMNS)
        return [rows.column(name).to_numpy() for name in COLUMNS]

    def per_point_filtered(index: int) -> list[np.ndarray]:
        rows = pq.read_table(big, columns=COLUMNS, filters=pc.field("sample") == index)
        return [rows.column(name).to_numpy() for name in COLUMNS]

    for label, get in (
        ("per-cloud rows, row group per cloud", per_cloud),
        ("per-point rows, row group per cloud", per_point_grouped),
        ("per-point rows, 1 M-point row groups", per_point_filtered),
    ):
        times = []
        for index in picks:
            started = time.perf_counter()
            arrays = get(index)
            times.append(time.perf_counter() - started)
            assert len(arrays[0]) == counts[index]
        print(f"random point cloud ({label:37}): median {1e3 * statistics.median(times):.2f} ms")
    return grouped


def with_datasets(export: Path, grouped: Path, tmp: Path) -> None:
    python = os.environ.get("DATASETS_PYTHON", str(ROOT / ".venv-datasets" / "bin" / "python"))
    if not Path(python).exists():
        print(f"datasets not measured: {python} missing (run .ci/datasets-venv.sh)")
        return
    _, stdout = run([python, "-c", DATASETS_SCRIPT, str(export), str(grouped), str(tmp / "hf-cache"), str(SAMPLES)])
    figures = json.loads(stdout)
    print(
        f"datasets.load_dataset of the export (to its Arrow cache): {figures['load_s']:.2f} s; random sample, numpy: "
        f"per-cloud ds[i] {figures['cloud_ms']:.2f} ms, per-point ds[start:stop] {figures['point_slice_ms']:.2f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=0.25)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--build", type=Path, help="an existing build (default: simulate and build one)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="dustdata-exports-"))
    try:
        build = prepare(args, tmp)
        in_process(build, tmp, args.repeat)
        cold_command(build, tmp)
        grouped = random_access(tmp / "export-cold", tmp)
        with_datasets(tmp / "export-cold", grouped, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
