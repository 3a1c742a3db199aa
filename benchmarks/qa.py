"""``dustdata qa`` figures: frames/s of logging 35k-point frames to an .rrd, .rrd bytes per frame.

A synthetic store (OS0-32 x 1024 sized: 32 768 first returns and about 2 300 second returns per
frame, a dust blob, pre-label scores, a few manual overrides) with a static and a moving
recording, written straight through the store's writer. Per recording:

1. In-process: ``write_rrd(select(...))`` after a warm-up, best of ``--runs``: frames/s of
   logging (reading the store, logging, finishing the .rrd), the .rrd bytes per frame, and the
   CPU per frame of the main thread and of all threads (less sensitive to a shared machine's
   load than frames/s).
2. Cold: the whole command ``python -m dustdata qa STORE --recording R --out X.rrd`` in a fresh
   interpreter (imports, Rerun start-up included), best of ``--runs``, with its frames/s.
3. Peak RSS of the cold command for a quarter of the frames and for all of them: it must not
   grow with the recording (the frames stream; only a few scalars per frame are kept). The
   store is read a row group (about 30 such frames) at a time, so the first ~75 frames are the
   warm-up to the steady state: keep ``--frames`` at 300 or more.

With ``--cue-cost`` only the in-process figures, of the store as written (with the deciding
cue of every point, ``prelabel_cue``) and of a copy without that column (what an older build
shows), alternating the two, best and median.

Prints figures; asserts nothing. Target (issue 12): at least 200 frames/s in-process.

Usage: .venv/bin/python benchmarks/qa.py [--frames 400] [--runs 3] [--cue-cost]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dustdata.dataset.store import PART_NAME, POINTS_DIR, RecordingWriter, write_frames  # noqa: E402
from dustdata.frame import LABEL_DUST, LABEL_NONDUST, SOURCE_MANUAL, SOURCE_PRELABEL, Frame, make_points  # noqa: E402
from dustdata.steps.prelabel import Cue  # noqa: E402

RINGS, COLUMNS = 32, 1024
SECOND_RETURN_SHARE = 0.07


def synthetic_frame(recording: str, index: int, moving: bool) -> Frame:
    """One sweep of a cylindrical room with a dust blob; the moving sensor drives to and fro along x."""
    rng = np.random.default_rng([index, moving])
    ring, column = (axis.ravel() for axis in np.meshgrid(np.arange(RINGS), np.arange(COLUMNS), indexing="ij"))
    elevation = np.deg2rad(np.linspace(45.0, -45.0, RINGS))[ring]
    azimuth = 2 * np.pi * column / COLUMNS
    wall_m = 8.0 + 2.0 * np.sin(3 * azimuth) + rng.normal(0.0, 0.01, len(ring))
    dust = (np.abs(azimuth - 1.0) < 0.3) & (np.abs(elevation) < 0.2) & (rng.random(len(ring)) < 0.3)
    range_m = np.where(dust, 2.5 + rng.random(len(ring)), wall_m)
    second = rng.random(len(ring)) < SECOND_RETURN_SHARE
    echo = np.concatenate([np.zeros(len(ring)), np.ones(int(second.sum()))])
    ring, column, elevation, azimuth = (np.concatenate([v, v[second]]) for v in (ring, column, elevation, azimuth))
    range_m = np.concatenate([range_m, wall_m[second] + 0.3])
    label = np.concatenate([np.where(dust, LABEL_DUST, LABEL_NONDUST), np.full(int(second.sum()), LABEL_NONDUST)])
    score = np.where(label == LABEL_DUST, 0.8, 0.1) + rng.normal(0.0, 0.02, len(label))
    source = np.full(len(label), SOURCE_PRELABEL)
    # the surface decides most points; second returns, coherence and unseen pixels a few
    cue = rng.choice(
        np.array([Cue.SURFACE, Cue.SECOND_RETURN, Cue.COHERENCE, Cue.UNSEEN], dtype=np.uint8),
        len(label),
        p=[0.9, 0.04, 0.04, 0.02],
    )
    manual = rng.random(len(label)) < 0.002
    label[manual], source[manual] = 1 - label[manual], SOURCE_MANUAL
    n_points = len(label)
    points = make_points(
        n_points,
        ring=ring,
        column=column,
        echo=echo,
        t_ns=np.full(n_points, index * 100_000_000),
        x=range_m * np.cos(elevation) * np.cos(azimuth),
        y=range_m * np.cos(elevation) * np.sin(azimuth),
        z=range_m * np.sin(elevation),
        range_mm=range_m * 1000,
        intensity=rng.gamma(2.0, 150.0, n_points),
        reflectivity=rng.integers(0, 255, n_points),
        ambient=rng.integers(0, 100, n_points),
        label=label,
        label_source=source,
        prelabel_score=np.clip(score, 0, 1),
        prelabel_cue=cue,
    )
    pose = np.eye(4)
    pose[0, 3] = 2.0 * np.sin(index / 20.0) if moving else 0.0  # back and forth over 4 m: a bounded map
    t_ns = index * 100_000_000
    return Frame(recording, index, index, t_ns, t_ns + 99_000_000, points, pose=pose)


def make_store(store: Path, frames: int) -> dict[str, int]:
    """Write a static and a moving recording; return their points per frame (mean)."""
    (store / "points").mkdir(parents=True)
    rows, sizes = [], {}
    for name, moving in (("static", False), ("moving", True)):
        with RecordingWriter(store, name) as writer:
            for index in range(frames):
                writer.add(synthetic_frame(name, index, moving))
            rows.extend(writer.close())
        sizes[name] = int(np.mean([row["n_points"] for row in rows if row["recording"] == name]))
    write_frames(store, rows)
    return sizes


def in_process(store: Path, recording: str, runs: int, out: Path) -> dict[str, float]:
    """Best frames/s of write_rrd, the CPU it took per frame (main thread, all threads), bytes per frame."""
    from dustdata.views.rerun.qa import write_rrd  # noqa: PLC0415
    from dustdata.views.rerun.selection import select  # noqa: PLC0415

    write_rrd(select(store, [recording], slice(0, 10)), out)  # warm-up: imports, first stream
    best: dict[str, float] = {}
    for _ in range(runs):
        selection = select(store, [recording])
        wall, main_cpu, all_cpu = time.perf_counter(), time.thread_time(), time.process_time()
        summary = write_rrd(selection, out)
        fps = selection.n_frames / (time.perf_counter() - wall)
        if fps > best.get("fps", 0.0):
            best = {
                "fps": fps,
                "main_ms": 1000 * (time.thread_time() - main_cpu) / selection.n_frames,
                "all_ms": 1000 * (time.process_time() - all_cpu) / selection.n_frames,
                "bytes_per_frame": summary.rrd_bytes / summary.frames,
                "frames": summary.frames,
            }
    return best


#: Runs the command and reports its own peak RSS (kB, VmHWM: unlike ru_maxrss it is not carried
#: over from the parent across exec) as the last line of stderr.
_MEASURED = """import sys
from pathlib import Path
from dustdata.cli import main
try:
    main(sys.argv[1:])
finally:
    status = Path("/proc/self/status").read_text().splitlines()
    print(next(line.split()[1] for line in status if line.startswith("VmHWM:")), file=sys.stderr)
"""


def without_cue(store: Path, copy: Path) -> Path:
    """A copy of ``store`` whose point files lack ``prelabel_cue`` (an older build)."""
    import pyarrow.parquet as pq  # noqa: PLC0415

    shutil.copytree(store, copy)
    for part in sorted((copy / POINTS_DIR).glob(f"recording=*/{PART_NAME}")):
        parquet = pq.ParquetFile(part)
        schema = parquet.schema_arrow.remove(parquet.schema_arrow.get_field_index("prelabel_cue"))
        with pq.ParquetWriter(part.with_suffix(".tmp"), schema, compression="zstd") as writer:
            for group in range(parquet.num_row_groups):
                writer.write_table(parquet.read_row_group(group).drop_columns(["prelabel_cue"]))
        part.with_suffix(".tmp").replace(part)
    return copy


def cue_cost(store: Path, tmp: Path, runs: int, sizes: dict[str, int]) -> None:
    """In-process figures with and without the cue column, runs alternating, best and median."""
    older = without_cue(store, tmp / "older")
    for recording in ("static", "moving"):
        figures: dict[str, list[dict[str, float]]] = {"with prelabel_cue": [], "without (older build)": []}
        for _ in range(runs):
            for runs_of, path in zip(figures.values(), (store, older), strict=True):
                runs_of.append(in_process(path, recording, 1, tmp / f"{recording}.rrd"))
        for name, measured in figures.items():
            fps = sorted(run["fps"] for run in measured)
            cpu = sorted(run["all_ms"] for run in measured)
            main_cpu = sorted(run["main_ms"] for run in measured)
            per_point = measured[0]["bytes_per_frame"] / sizes[recording]
            print(
                f"{recording:>7} {name:<22}: {fps[-1]:5.0f} frames/s best, {statistics.median(fps):5.0f} median; "
                f"CPU main thread {main_cpu[0]:.2f} ms/frame best, {statistics.median(main_cpu):.2f} median, "
                f"all threads {cpu[0]:.2f} best, {statistics.median(cpu):.2f} median; "
                f".rrd {measured[0]['bytes_per_frame'] / 1e3:.0f} kB per frame ({per_point:.1f} B per point)"
            )


def command(store: Path, recording: str, out: Path, frames: str | None = None, *, measured: bool = False) -> float:
    """Wall seconds of one cold ``dustdata qa`` command, or its peak RSS in MB when ``measured``."""
    entry = ["-c", _MEASURED] if measured else ["-m", "dustdata"]
    argv = [sys.executable, *entry, "qa", str(store), "--recording", recording, "--out", str(out)]
    if frames is not None:
        argv += ["--frames", frames]
    started = time.perf_counter()
    done = subprocess.run(argv, check=True, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    if measured:
        return int(done.stderr.strip().splitlines()[-1]) / 1024
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=400, help="frames per recording")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--cue-cost", action="store_true", help="only: in-process, with and without prelabel_cue")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="dustdata-qa-bench-") as tmp:
        store = Path(tmp) / "store"
        sizes = make_store(store, args.frames)
        out = Path(tmp) / "qa.rrd"
        print(f"store: {args.frames} frames per recording, points per frame: {sizes}")
        if args.cue_cost:
            cue_cost(store, Path(tmp), args.runs, sizes)
            return
        for recording in ("static", "moving"):
            best = in_process(store, recording, args.runs, out)
            fps, per_frame, frames = best["fps"], best["bytes_per_frame"], int(best["frames"])
            print(
                f"{recording:>7} in-process: {fps:7.0f} frames/s of logging "
                f"({fps * sizes[recording] / 1e6:.1f} M points/s), "
                f".rrd {per_frame / 1e3:.0f} kB per frame ({per_frame / sizes[recording]:.1f} B per point)"
            )
            print(
                f"{recording:>7} CPU per frame: main thread {best['main_ms']:.2f} ms, all threads "
                f"{best['all_ms']:.2f} ms (reading thread and Rerun's encoder included)"
            )
            cold = min(command(store, recording, out) for _ in range(args.runs))
            print(
                f"{recording:>7} cold command `dustdata qa`: {cold:.2f} s for {frames} frames "
                f"({frames / cold:.0f} frames/s, imports and start-up included)"
            )
        for recording in ("static", "moving"):
            quarter = command(store, recording, out, f":{args.frames // 4}", measured=True)
            whole = command(store, recording, out, measured=True)
            print(
                f"{recording:>7} peak RSS of the command: {args.frames // 4} frames {quarter:.0f} MB, "
                f"{args.frames} frames {whole:.0f} MB"
            )


if __name__ == "__main__":
    main()
